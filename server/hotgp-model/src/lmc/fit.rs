//! Fitting the residual GP: data-driven initialization, closed-form updates of `q(v)`,
//! Adam on the rest, and a convergence test on the full-data ELBO.

use std::time::Instant;

use faer::{Mat, MatRef};
use rand::seq::SliceRandom;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::{elbo, GpConfig, GpParams, GpPredictor, Jitter, Layout, Mixer, VariationalUpdate};
use crate::kernel::Matern52;
use crate::likelihood::Noise;
use crate::linalg::{cholesky_jittered, gemm, solve_lower, solve_lower_transpose};
use crate::optim::Adam;
use crate::variational::Latent;
use crate::ModelError;

/// What one fit did.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct GpFitReport {
    /// Points the GP was fit on.
    pub num_points: usize,
    /// Epochs run.
    pub epochs: usize,
    /// Whether the convergence test stopped the fit (else `max_epochs` did).
    pub converged: bool,
    /// Whether this fit started from the previous parameters.
    pub warm_start: bool,
    /// Full-data ELBO per datum after each epoch.
    pub elbo_history: Vec<f64>,
    /// Final full-data ELBO per datum.
    pub elbo: f64,
    /// Largest `K_ZZ` jitter needed.
    pub jitter: f64,
    /// Wall time in seconds.
    pub seconds: f64,
    /// Per-output noise variances (normalized units), diagonal of Σn.
    pub noise_diag: Vec<f64>,
    /// Latent output scales.
    pub outputscales: Vec<f64>,
    /// Geometric-mean lengthscale per latent.
    pub mean_lengthscales: Vec<f64>,
}

/// The residual GP with its optimizer state, persistent across refits (warm start).
#[derive(Clone, Debug)]
pub struct ResidualGp {
    /// Its configuration.
    pub config: GpConfig,
    /// Fitted parameters, if any.
    pub params: Option<GpParams>,
    /// Adam state matching `params`.
    pub adam: Option<Adam>,
}

impl ResidualGp {
    /// An unfitted GP.
    pub fn new(config: GpConfig) -> Self {
        Self {
            config,
            params: None,
            adam: None,
        }
    }

    /// Jitter settings from the config.
    pub fn jitter(&self) -> Jitter {
        Jitter {
            kzz: self.config.kzz_jitter,
            max: self.config.max_jitter,
            latent: self.config.latent_jitter,
            output: self.config.output_jitter,
        }
    }

    /// The layout a fit on `n` points of dimension `d` with `t` outputs uses.
    pub fn layout_for(&self, n: usize, d: usize, t: usize) -> Layout {
        let c = &self.config;
        let (q, r) = match c.mixer {
            Mixer::Learned => (c.num_latents.unwrap_or(t), c.noise_rank.min(t)),
            Mixer::Identity => (t, 0),
        };
        Layout {
            d,
            t,
            q,
            m: c.num_inducing.min(n),
            r,
        }
    }

    /// Precompute for prediction.
    pub fn predictor(&self) -> Result<GpPredictor, ModelError> {
        let p = self.params.as_ref().ok_or(ModelError::NotFitted)?;
        GpPredictor::new(p, self.jitter())
    }

    /// Fit to inputs `x` (`n × D`) and normalized residual targets `y` (`n × T`).
    pub fn fit(
        &mut self,
        x: MatRef<'_, f64>,
        y: MatRef<'_, f64>,
        rng: &mut ChaCha8Rng,
    ) -> Result<GpFitReport, ModelError> {
        let started = Instant::now();
        let (n, d, t) = (x.nrows(), x.ncols(), y.ncols());
        if n < 2 {
            return Err(ModelError::NotEnoughData { needed: 2, have: n });
        }
        let layout = self.layout_for(n, d, t);
        let warm = matches!(&self.params, Some(p) if p.layout == layout);
        if !warm {
            self.params = Some(initialize(&self.config, layout, x, y, rng));
            self.adam = Some(Adam::new(layout.len(), self.config.lr));
        }
        let jitter = self.jitter();
        let (Some(params), Some(adam)) = (self.params.as_mut(), self.adam.as_mut()) else {
            return Err(ModelError::NotFitted);
        };
        adam.lr = self.config.lr;
        let cfg = &self.config;
        let num_data = n as f64;
        let mask = trainable_mask(cfg, &layout);
        let mut order: Vec<usize> = (0..n).collect();
        let mut grad = vec![0.0; layout.len()];
        let mut report = GpFitReport {
            num_points: n,
            warm_start: warm,
            ..Default::default()
        };
        let bs = cfg.batch_size.max(1);
        for epoch in 0..cfg.max_epochs.max(1) {
            if cfg.variational_update == VariationalUpdate::ClosedForm {
                closed_form_sweep(params, x, y, num_data, jitter)?;
            }
            let value = elbo(params, x, y, num_data, jitter, None)?;
            report.jitter = report.jitter.max(value.jitter);
            report.elbo_history.push(value.elbo);
            report.epochs = epoch + 1;
            let h = &report.elbo_history;
            if h.len() > cfg.window
                && h.len() >= cfg.min_epochs
                && h[h.len() - 1] - h[h.len() - 1 - cfg.window] < cfg.tol
            {
                report.converged = true;
                break;
            }
            order.shuffle(rng);
            for chunk in order.chunks(bs) {
                let xb = Mat::<f64>::from_fn(chunk.len(), d, |i, k| x[(chunk[i], k)]);
                let yb = Mat::<f64>::from_fn(chunk.len(), t, |i, k| y[(chunk[i], k)]);
                elbo(params, xb.as_ref(), yb.as_ref(), num_data, jitter, Some(&mut grad))?;
                for (g, &keep) in grad.iter_mut().zip(&mask) {
                    if !keep || !g.is_finite() {
                        *g = 0.0;
                    }
                }
                adam.step(&mut params.flat, &grad);
            }
        }
        if cfg.variational_update == VariationalUpdate::ClosedForm {
            closed_form_sweep(params, x, y, num_data, jitter)?;
        }
        let value = elbo(params, x, y, num_data, jitter, None)?;
        report.elbo = value.elbo;
        report.jitter = report.jitter.max(value.jitter);
        let noise = params.noise().covariance();
        report.noise_diag = (0..t).map(|i| noise[(i, i)]).collect();
        for q in 0..layout.q {
            let lat = params.latent(q);
            report.outputscales.push(lat.kernel.scale);
            let lg: f64 = lat.kernel.lengthscale.iter().map(|l| l.ln()).sum::<f64>() / d as f64;
            report.mean_lengthscales.push(lg.exp());
        }
        report.seconds = started.elapsed().as_secs_f64();
        Ok(report)
    }
}

/// Which flat entries Adam may move.
fn trainable_mask(cfg: &GpConfig, l: &Layout) -> Vec<bool> {
    let mut mask = vec![true; l.len()];
    let (_, _, _, mo, _) = l.latent_fields();
    if cfg.variational_update == VariationalUpdate::ClosedForm {
        for q in 0..l.q {
            let b = l.latent(q);
            for v in &mut mask[b + mo..b + l.latent_len()] {
                *v = false;
            }
        }
    }
    if cfg.mixer == Mixer::Identity {
        for v in &mut mask[l.mix()..l.mix() + l.q * l.t] {
            *v = false;
        }
    }
    mask
}

/// Initialization from the data: k-means inducing inputs, lengthscales √D (inputs are
/// z-scored), and the residual covariance split between the latents (rows of `A` from
/// its eigenvectors) and the noise (diagonal plus its leading low-rank part).
fn initialize(cfg: &GpConfig, l: Layout, x: MatRef<'_, f64>, y: MatRef<'_, f64>, rng: &mut ChaCha8Rng) -> GpParams {
    let (n, t) = (x.nrows(), l.t);
    let z = kmeans(x, l.m, cfg.kmeans_iters, rng);
    let means: Vec<f64> = (0..t)
        .map(|k| (0..n).map(|i| y[(i, k)]).sum::<f64>() / n as f64)
        .collect();
    let cov = nalgebra::DMatrix::<f64>::from_fn(t, t, |a, b| {
        (0..n)
            .map(|i| (y[(i, a)] - means[a]) * (y[(i, b)] - means[b]))
            .sum::<f64>()
            / n as f64
    });
    let eig = nalgebra::SymmetricEigen::new(cov.clone());
    let mut idx: Vec<usize> = (0..t).collect();
    idx.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let rho = cfg.init_signal_fraction.clamp(0.01, 0.99);
    let mut a = Mat::<f64>::zeros(l.q, t);
    let mut scales = vec![1.0; l.q];
    match cfg.mixer {
        Mixer::Identity => {
            for q in 0..l.q {
                a[(q, q)] = 1.0;
                scales[q] = (rho * cov[(q, q)]).max(1e-3);
            }
        }
        Mixer::Learned => {
            for q in 0..l.q {
                if q < t {
                    let k = idx[q];
                    let lam = eig.eigenvalues[k].max(1e-6);
                    for j in 0..t {
                        a[(q, j)] = (rho * lam).sqrt() * eig.eigenvectors[(j, k)];
                    }
                } else {
                    for j in 0..t {
                        a[(q, j)] = 0.1 * (rng.random::<f64>() - 0.5) / (t as f64).sqrt();
                    }
                }
            }
        }
    }
    // Noise: (1 − ρ)·cov = B Bᵀ + diag(τ) + g, B from the leading eigenpairs.
    let mut factor = Mat::<f64>::zeros(t, l.r);
    for r in 0..l.r {
        let k = idx[r];
        let lam = eig.eigenvalues[k].max(0.0);
        for j in 0..t {
            factor[(j, r)] = (0.5 * (1.0 - rho) * lam).sqrt() * eig.eigenvectors[(j, k)];
        }
    }
    let global = (0.01 * (1.0 - rho)).max(cfg.noise_floor * 2.0);
    let task = (0..t)
        .map(|j| {
            let low: f64 = (0..l.r).map(|r| factor[(j, r)].powi(2)).sum();
            ((1.0 - rho) * cov[(j, j)] - low - global)
                .max(0.05 * (1.0 - rho) * cov[(j, j)])
                .max(cfg.noise_floor * 2.0)
        })
        .collect();
    let mut p = GpParams::zeros(l, cfg.noise_floor);
    let ls = (l.d as f64).sqrt();
    for q in 0..l.q {
        let lat = Latent {
            kernel: Matern52 {
                scale: scales[q],
                lengthscale: vec![ls; l.d],
            },
            z: z.clone(),
            m: vec![0.0; l.m],
            c: Mat::<f64>::identity(l.m, l.m),
        };
        p.set_latent(q, &lat);
    }
    p.set_mix(&a);
    p.set_noise(&Noise { task, global, factor });
    p
}

/// Lloyd's k-means with centers started at distinct random data points.
fn kmeans(x: MatRef<'_, f64>, k: usize, iters: usize, rng: &mut ChaCha8Rng) -> Mat<f64> {
    let (n, d) = (x.nrows(), x.ncols());
    let mut pick: Vec<usize> = (0..n).collect();
    pick.shuffle(rng);
    let mut c = Mat::<f64>::from_fn(k, d, |i, j| x[(pick[i], j)]);
    let mut assign = vec![0usize; n];
    for _ in 0..iters {
        // Distances through one GEMM: |x|² − 2 x cᵀ + |c|².
        let mut xc = Mat::<f64>::zeros(n, k);
        gemm(&mut xc, false, x, c.transpose(), -2.0);
        let cn: Vec<f64> = (0..k).map(|i| (0..d).map(|j| c[(i, j)].powi(2)).sum()).collect();
        for (i, a) in assign.iter_mut().enumerate() {
            let mut best = (f64::INFINITY, 0);
            for j in 0..k {
                let v = xc[(i, j)] + cn[j];
                if v < best.0 {
                    best = (v, j);
                }
            }
            *a = best.1;
        }
        let mut sum = Mat::<f64>::zeros(k, d);
        let mut cnt = vec![0usize; k];
        for i in 0..n {
            cnt[assign[i]] += 1;
            for j in 0..d {
                sum[(assign[i], j)] += x[(i, j)];
            }
        }
        for i in 0..k {
            if cnt[i] > 0 {
                for j in 0..d {
                    c[(i, j)] = sum[(i, j)] / cnt[i] as f64;
                }
            }
        }
    }
    c
}

/// One Gauss–Seidel sweep of exact coordinate ascent on each `q(v_q)`.
///
/// With the other latents fixed, the ELBO (times N) is quadratic in $(m_q, S_q)$ and its
/// maximizer is $S_q = (I + \kappa W W^\top)^{-1}$, $m_q = S_q \tfrac{N}{n} W\beta$, where
/// $W = L^{-1}K_{ZX}$ over all `n` points, $\kappa = \tfrac Nn a_q^\top\Lambda a_q$ and
/// $\beta_b = a_q^\top\Lambda (y_b - \sum_{q'\ne q} a_{q'}\mu_{q'}(x_b))$. Cost per latent
/// $O(M^2 n + M^3)$.
fn closed_form_sweep(
    params: &mut GpParams,
    x: MatRef<'_, f64>,
    y: MatRef<'_, f64>,
    num_data: f64,
    jitter: Jitter,
) -> Result<(), ModelError> {
    use rayon::prelude::*;
    let l = params.layout;
    let (n, t) = (x.nrows(), l.t);
    let latents: Vec<Latent> = (0..l.q).map(|q| params.latent(q)).collect();
    let ws: Vec<Mat<f64>> = latents
        .par_iter()
        .map(|lat| lat.whiten(x, jitter.kzz, jitter.max).map(|w| w.0))
        .collect::<Result<_, _>>()?;
    // W Wᵀ per latent does not depend on the sweep order: compute them in parallel.
    let wwt: Vec<Mat<f64>> = ws
        .par_iter()
        .map(|w| {
            let mut g = Mat::<f64>::zeros(l.m, l.m);
            gemm(&mut g, false, w.as_ref(), w.transpose(), 1.0);
            g
        })
        .collect();
    let a = params.mix();
    let sn = params.noise().covariance();
    let chol = cholesky_jittered(sn.as_ref(), 0.0, 0.0)?;
    let mut lam = Mat::<f64>::identity(t, t);
    solve_lower(chol.l.as_ref(), &mut lam);
    solve_lower_transpose(chol.l.as_ref(), &mut lam);
    let mut mu = Mat::<f64>::from_fn(n, l.q, |b, q| {
        let wc = ws[q].col_as_slice(b);
        wc.iter().zip(&latents[q].m).map(|(u, v)| u * v).sum()
    });
    let scale = num_data / n as f64;
    for q in 0..l.q {
        // R = Y − M_g A + μ_q a_qᵀ ; β = R Λ a_q
        let mut r = y.to_owned();
        gemm(&mut r, true, mu.as_ref(), a.as_ref(), -1.0);
        let la: Vec<f64> = (0..t).map(|i| (0..t).map(|j| lam[(i, j)] * a[(q, j)]).sum()).collect();
        let cq: f64 = (0..t).map(|i| a[(q, i)] * la[i]).sum();
        let beta: Vec<f64> = (0..n)
            .map(|b| (0..t).map(|k| (r[(b, k)] + mu[(b, q)] * a[(q, k)]) * la[k]).sum())
            .collect();
        let mut p = Mat::<f64>::from_fn(l.m, l.m, |i, j| scale * cq * wwt[q][(i, j)]);
        for i in 0..l.m {
            p[(i, i)] += 1.0;
        }
        let pc = cholesky_jittered(p.as_ref(), 0.0, 0.0)?;
        let mut rhs = Mat::<f64>::zeros(l.m, 1);
        for b in 0..n {
            let wc = ws[q].col_as_slice(b);
            for i in 0..l.m {
                rhs[(i, 0)] += scale * wc[i] * beta[b];
            }
        }
        solve_lower(pc.l.as_ref(), &mut rhs);
        solve_lower_transpose(pc.l.as_ref(), &mut rhs);
        let mut s = Mat::<f64>::identity(l.m, l.m);
        solve_lower(pc.l.as_ref(), &mut s);
        solve_lower_transpose(pc.l.as_ref(), &mut s);
        let sc = cholesky_jittered(s.as_ref(), 0.0, 1e-10)?;
        let mut lat = latents[q].clone();
        lat.m = (0..l.m).map(|i| rhs[(i, 0)]).collect();
        lat.c = sc.l;
        for b in 0..n {
            let wc = ws[q].col_as_slice(b);
            mu[(b, q)] = wc.iter().zip(&lat.m).map(|(u, v)| u * v).sum();
        }
        params.set_latent(q, &lat);
    }
    Ok(())
}

/// Test hook: one closed-form sweep (panics on numerical failure).
#[cfg(test)]
pub(crate) fn closed_form_sweep_for_tests(
    p: &mut GpParams,
    x: MatRef<'_, f64>,
    y: MatRef<'_, f64>,
    num_data: f64,
    jitter: Jitter,
) {
    closed_form_sweep(p, x, y, num_data, jitter).expect("closed-form sweep");
}
