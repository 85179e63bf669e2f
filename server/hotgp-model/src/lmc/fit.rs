//! Fitting the residual GP: data-driven initialization, closed-form updates of `q(v)`,
//! Adam on the rest, and a convergence test on the full-data ELBO.

use std::time::Instant;

use faer::{Mat, MatRef};
use rand::seq::SliceRandom;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::{
    elbo, elbo_in, ElboWorkspace, GpConfig, GpOptimizer, GpParams, GpPredictor, Jitter, Layout, Mixer,
    VariationalUpdate,
};
use crate::kernel::Matern52;
use crate::likelihood::Noise;
use crate::linalg::{cholesky_jittered, gemm, solve_lower, solve_lower_transpose};
use crate::optim::{dot, Adam, Lbfgs};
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
    /// Objective evaluations (L-BFGS: line-search trials included; Adam: minibatch steps).
    #[serde(default)]
    pub evaluations: usize,
    /// Conjugate-gradient iterations spent solving for the optimal variational means
    /// (L-BFGS with closed-form `q(v)`), summed over evaluations.
    #[serde(default)]
    pub cg_iterations: usize,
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
        let epochs = match cfg.optimizer {
            GpOptimizer::Lbfgs => 0,
            GpOptimizer::Adam => cfg.max_epochs.max(1),
        };
        if cfg.optimizer == GpOptimizer::Lbfgs {
            fit_lbfgs(cfg, params, x, y, jitter, &mask, &mut report)?;
        }
        let lr0 = cfg.lr;
        let mut ws = ElboWorkspace::default();
        for epoch in 0..epochs {
            adam.lr = lr_at(lr0, cfg.lr_final_fraction, epoch, epochs);
            if cfg.variational_update == VariationalUpdate::ClosedForm {
                closed_form_sweep(params, x, y, num_data, jitter)?;
            }
            // The epoch's ELBO is the average of its minibatch ELBOs (each point once),
            // which the gradient steps compute anyway: a separate full-data pass per
            // epoch cost about a fifth of the fit.
            order.shuffle(rng);
            let (mut sum, mut kl) = (0.0, 0.0);
            for chunk in order.chunks(bs) {
                let xb = Mat::<f64>::from_fn(chunk.len(), d, |i, k| x[(chunk[i], k)]);
                let yb = Mat::<f64>::from_fn(chunk.len(), t, |i, k| y[(chunk[i], k)]);
                let v = elbo_in(
                    &mut ws,
                    params,
                    xb.as_ref(),
                    yb.as_ref(),
                    num_data,
                    jitter,
                    Some(&mut grad),
                )?;
                report.jitter = report.jitter.max(v.jitter);
                sum += v.expected_log_lik * chunk.len() as f64;
                kl = v.kl;
                for (g, &keep) in grad.iter_mut().zip(&mask) {
                    if !keep || !g.is_finite() {
                        *g = 0.0;
                    }
                }
                adam.step(&mut params.flat, &grad);
                report.evaluations += 1;
            }
            report.elbo_history.push(sum / n as f64 - kl / num_data);
            report.epochs = epoch + 1;
            if window_converged(&report.elbo_history, cfg.window, cfg.tol) && report.epochs >= cfg.min_epochs {
                report.converged = true;
                break;
            }
        }
        // The L-BFGS path leaves q(v) at its joint optimum already; a Gauss–Seidel sweep
        // there could only move it off (the sweep is one step of the same ascent).
        if cfg.variational_update == VariationalUpdate::ClosedForm && cfg.optimizer == GpOptimizer::Adam {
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

/// Full-batch L-BFGS on the hyperparameters (kernel, inducing inputs, mixing, noise).
///
/// With closed-form `q(v)` the objective is the profile ELBO
/// $F(\theta) = \max_v \mathcal L(\theta, v)$, evaluated by solving for the optimal `q(v)`
/// ([`variational_optimum`]) before each ELBO; by the envelope theorem its gradient is
/// the partial gradient $\partial\mathcal L/\partial\theta$ at that optimum, which
/// [`elbo`] gives. Being deterministic and smooth, $F$ suits a quasi-Newton method: it
/// converges in a few hundred evaluations where minibatch Adam needed thousands of steps
/// and was still climbing (Reacher-v5, 1000 epochs). Without closed-form `q(v)` every
/// parameter is optimized jointly.
///
/// Line search: backtracking with quadratic interpolation to the Armijo condition; a
/// failed evaluation (non-PD matrix at a wild trial point) counts as an infinite loss and
/// shortens the step. Stops when the ELBO per datum improved by less than `tol` over the
/// last `window` iterations, when no step decreases the loss, or after `max_iters`.
fn fit_lbfgs(
    cfg: &GpConfig,
    params: &mut GpParams,
    x: MatRef<'_, f64>,
    y: MatRef<'_, f64>,
    jitter: Jitter,
    mask: &[bool],
    report: &mut GpFitReport,
) -> Result<(), ModelError> {
    let num_data = x.nrows() as f64;
    let profile = cfg.variational_update == VariationalUpdate::ClosedForm;
    let free: Vec<usize> = (0..mask.len()).filter(|&i| mask[i]).collect();
    let mut full_grad = vec![0.0; params.flat.len()];
    let mut cg_total = 0usize;
    let mut ws = ElboWorkspace::default();
    let mut eval = |params: &mut GpParams, theta: &[f64]| -> Result<(f64, Vec<f64>, f64), ModelError> {
        for (&k, &v) in free.iter().zip(theta) {
            params.flat[k] = v;
        }
        if profile {
            cg_total += variational_optimum(params, x, y, num_data, jitter, cfg.cg_tol)?;
        }
        let value = elbo_in(&mut ws, params, x, y, num_data, jitter, Some(&mut full_grad))?;
        let g: Vec<f64> = free.iter().map(|&k| full_grad[k]).collect();
        if !value.elbo.is_finite() || g.iter().any(|v| !v.is_finite()) {
            return Err(ModelError::NonFinite { what: "ELBO" });
        }
        Ok((-value.elbo, g, value.jitter))
    };
    let mut theta: Vec<f64> = free.iter().map(|&k| params.flat[k]).collect();
    let (mut loss, mut grad, jit) = eval(params, &theta)?;
    report.evaluations += 1;
    report.jitter = report.jitter.max(jit);
    report.elbo_history.push(-loss);
    let mut accepted = params.flat.clone();
    let mut opt = Lbfgs::new(cfg.lbfgs_memory);
    for iter in 0..cfg.max_iters.max(1) {
        let mut dir = opt.direction(&grad);
        let mut slope = dot(&dir, &grad);
        if slope.is_nan() || slope >= 0.0 {
            opt.reset();
            dir = grad.iter().map(|g| -g).collect();
            slope = dot(&dir, &grad);
        }
        if slope == 0.0 {
            report.converged = true;
            break;
        }
        // Without curvature information the step's scale is unknown: move the largest
        // coordinate by at most 0.1 (raw units: log-ish scales, z-scored inputs). Any
        // step is capped so that no coordinate moves by more than `max_step`.
        let dmax = dir.iter().fold(0.0f64, |a, v| a.max(v.abs()));
        let mut step: f64 = if opt.is_empty() { 0.1 / dmax } else { 1.0 };
        step = step.min(cfg.lbfgs_max_step / dmax);
        let mut found = None;
        for _ in 0..30 {
            let trial: Vec<f64> = theta.iter().zip(&dir).map(|(t, d)| t + step * d).collect();
            let res = eval(params, &trial);
            report.evaluations += 1;
            match res {
                Ok((f, g, jit)) if f <= loss + 1e-4 * step * slope => {
                    report.jitter = report.jitter.max(jit);
                    found = Some((trial, f, g));
                    break;
                }
                Ok((f, _, _)) if f.is_finite() => {
                    // Minimizer of the quadratic through (0, loss, slope) and (step, f),
                    // kept within [0.1, 0.5]·step.
                    let q = -slope * step * step / (2.0 * (f - loss - slope * step));
                    step = q.clamp(0.1 * step, 0.5 * step);
                }
                _ => step *= 0.2,
            }
        }
        let Some((trial, f, g)) = found else {
            if opt.is_empty() {
                // Even a tiny steepest-descent step does not decrease the loss: converged
                // to the precision of the objective.
                report.converged = true;
                break;
            }
            opt.reset();
            continue;
        };
        let s: Vec<f64> = trial.iter().zip(&theta).map(|(a, b)| a - b).collect();
        let yv: Vec<f64> = g.iter().zip(&grad).map(|(a, b)| a - b).collect();
        opt.push(s, yv);
        (theta, loss, grad) = (trial, f, g);
        accepted.copy_from_slice(&params.flat);
        report.elbo_history.push(-loss);
        report.epochs = iter + 1;
        if window_converged(&report.elbo_history, cfg.window, cfg.tol) && report.epochs >= cfg.min_epochs {
            report.converged = true;
            break;
        }
    }
    // The last evaluation may have been a rejected trial: restore the accepted point
    // (with its optimal q(v)).
    params.flat.copy_from_slice(&accepted);
    report.cg_iterations = cg_total;
    Ok(())
}

/// Set every `q(v_q)` to the joint maximizer of the ELBO given the hyperparameters.
///
/// Latents are independent under `q`, so the ELBO separates in the covariances:
/// $S_q = (I + \kappa_q W_q W_q^\top)^{-1}$ exactly, $\kappa_q = \tfrac Nn G_{qq}$,
/// $G = A\Lambda A^\top$, $W_q = L_q^{-1}K_{Z_qX}$. The means couple through $G$: they
/// solve $H m = b$ with $H_{qq'} = \delta_{qq'}I + \tfrac Nn G_{qq'} W_q W_{q'}^\top$ and
/// $b_q = \tfrac Nn W_q Y\Lambda a_q$ (a `QM × QM` SPD system). It is solved by conjugate
/// gradients, never forming `H` (a product costs two GEMVs per latent), preconditioned
/// by its diagonal blocks (whose Cholesky factors give the `S_q` anyway) and started from
/// the current means, which after a small hyperparameter step are nearly right.
/// Returns the CG iterations used.
fn variational_optimum(
    params: &mut GpParams,
    x: MatRef<'_, f64>,
    y: MatRef<'_, f64>,
    num_data: f64,
    jitter: Jitter,
    cg_tol: f64,
) -> Result<usize, ModelError> {
    use rayon::prelude::*;
    let l = params.layout;
    let (n, t, nq, m) = (x.nrows(), l.t, l.q, l.m);
    let scale = num_data / n as f64;
    let mut latents: Vec<Latent> = (0..nq).map(|q| params.latent(q)).collect();
    let a = params.mix();
    let sn = params.noise().covariance();
    let chol = cholesky_jittered(sn.as_ref(), 0.0, 0.0)?;
    let mut lam = Mat::<f64>::identity(t, t);
    solve_lower(chol.l.as_ref(), &mut lam);
    solve_lower_transpose(chol.l.as_ref(), &mut lam);
    let mut al = Mat::<f64>::zeros(nq, t);
    gemm(&mut al, false, a.as_ref(), lam.as_ref(), 1.0);
    let mut g = Mat::<f64>::zeros(nq, nq);
    gemm(&mut g, false, al.as_ref(), a.transpose(), 1.0);
    let mut yla = Mat::<f64>::zeros(n, nq);
    gemm(&mut yla, false, y, al.transpose(), 1.0);
    // Per latent: W, the Cholesky of the diagonal block P_q, the factor of S_q = P_q⁻¹
    // and b_q.
    struct Block {
        w: Mat<f64>,
        p: Mat<f64>,
        c: Mat<f64>,
        b: Mat<f64>,
    }
    let blocks: Vec<Block> = latents
        .par_iter()
        .enumerate()
        .map(|(q, lat)| -> Result<Block, ModelError> {
            let (w, _) = lat.whiten(x, jitter.kzz, jitter.max)?;
            let mut p = Mat::<f64>::identity(m, m);
            gemm(&mut p, true, w.as_ref(), w.transpose(), scale * g[(q, q)]);
            let pc = cholesky_jittered(p.as_ref(), 0.0, 0.0)?;
            let mut s = Mat::<f64>::identity(m, m);
            solve_lower(pc.l.as_ref(), &mut s);
            solve_lower_transpose(pc.l.as_ref(), &mut s);
            let c = cholesky_jittered(s.as_ref(), 0.0, 1e-10)?.l;
            let mut b = Mat::<f64>::zeros(m, 1);
            gemm(&mut b, false, w.as_ref(), yla.as_ref().subcols(q, 1), scale);
            Ok(Block { w, p: pc.l, c, b })
        })
        .collect::<Result<_, _>>()?;
    // H·v for v stored as M × Q (column q = latent q's block).
    let apply_h = |v: &Mat<f64>| -> Mat<f64> {
        let mut u = Mat::<f64>::zeros(n, nq);
        for (q, blk) in blocks.iter().enumerate() {
            let mut col = Mat::<f64>::zeros(n, 1);
            gemm(&mut col, false, blk.w.transpose(), v.as_ref().subcols(q, 1), 1.0);
            for i in 0..n {
                u[(i, q)] = col[(i, 0)];
            }
        }
        let mut ug = Mat::<f64>::zeros(n, nq);
        gemm(&mut ug, false, u.as_ref(), g.as_ref(), scale);
        let mut out = v.clone();
        for (q, blk) in blocks.iter().enumerate() {
            let mut col = Mat::<f64>::zeros(m, 1);
            gemm(&mut col, false, blk.w.as_ref(), ug.as_ref().subcols(q, 1), 1.0);
            for i in 0..m {
                out[(i, q)] += col[(i, 0)];
            }
        }
        out
    };
    let precondition = |r: &Mat<f64>| -> Mat<f64> {
        let mut z = Mat::<f64>::zeros(m, nq);
        for (q, blk) in blocks.iter().enumerate() {
            let mut col = Mat::<f64>::from_fn(m, 1, |i, _| r[(i, q)]);
            solve_lower(blk.p.as_ref(), &mut col);
            solve_lower_transpose(blk.p.as_ref(), &mut col);
            for i in 0..m {
                z[(i, q)] = col[(i, 0)];
            }
        }
        z
    };
    let inner = |a: &Mat<f64>, b: &Mat<f64>| -> f64 {
        (0..nq)
            .map(|q| (0..m).map(|i| a[(i, q)] * b[(i, q)]).sum::<f64>())
            .sum()
    };
    let rhs = Mat::<f64>::from_fn(m, nq, |i, q| blocks[q].b[(i, 0)]);
    let mut sol = Mat::<f64>::from_fn(m, nq, |i, q| latents[q].m[i]);
    let hx = apply_h(&sol);
    let mut r = Mat::<f64>::from_fn(m, nq, |i, q| rhs[(i, q)] - hx[(i, q)]);
    let bnorm = inner(&rhs, &rhs).sqrt().max(f64::MIN_POSITIVE);
    let mut z = precondition(&r);
    let mut dirn = z.clone();
    let mut rz = inner(&r, &z);
    let mut iters = 0;
    // QM iterations solve it exactly in exact arithmetic; the preconditioner makes a few
    // dozen enough in practice.
    for _ in 0..(nq * m).min(500) {
        if inner(&r, &r).sqrt() <= cg_tol * bnorm {
            break;
        }
        iters += 1;
        let hp = apply_h(&dirn);
        let alpha = rz / inner(&dirn, &hp);
        for q in 0..nq {
            for i in 0..m {
                sol[(i, q)] += alpha * dirn[(i, q)];
                r[(i, q)] -= alpha * hp[(i, q)];
            }
        }
        z = precondition(&r);
        let rz_new = inner(&r, &z);
        let beta = rz_new / rz;
        rz = rz_new;
        for q in 0..nq {
            for i in 0..m {
                dirn[(i, q)] = z[(i, q)] + beta * dirn[(i, q)];
            }
        }
    }
    for (q, (lat, blk)) in latents.iter_mut().zip(blocks).enumerate() {
        lat.m = (0..m).map(|i| sol[(i, q)]).collect();
        lat.c = blk.c;
        params.set_latent(q, lat);
    }
    Ok(iters)
}

/// Cosine decay from `lr` at epoch 0 to `lr·final_fraction` at the last epoch: a fixed
/// budget of epochs then ends with small steps (Adam's noise floor scales with its step),
/// so the ELBO settles instead of oscillating at the level a large constant rate allows.
fn lr_at(lr: f64, final_fraction: f64, epoch: usize, epochs: usize) -> f64 {
    if epochs <= 1 {
        return lr;
    }
    let progress = epoch as f64 / (epochs - 1) as f64;
    let f = final_fraction + (1.0 - final_fraction) * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos());
    lr * f
}

/// Whether the mean ELBO of the last `window` entries exceeds that of the `window` before
/// by less than `tol`. Means over windows, not two single values, so that minibatch noise
/// in per-epoch ELBOs neither stops a fit early nor keeps a converged one running.
fn window_converged(h: &[f64], window: usize, tol: f64) -> bool {
    let w = window.max(1);
    if h.len() < 2 * w {
        return false;
    }
    let mean = |s: &[f64]| s.iter().sum::<f64>() / s.len() as f64;
    let k = h.len();
    mean(&h[k - w..]) - mean(&h[k - 2 * w..k - w]) < tol
}

/// Which flat entries the optimizer may move (q(v) is solved in closed form).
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
    let (n, t, mm) = (x.nrows(), l.t, l.m);
    let a = params.mix();
    let sn = params.noise().covariance();
    let chol = cholesky_jittered(sn.as_ref(), 0.0, 0.0)?;
    let mut lam = Mat::<f64>::identity(t, t);
    solve_lower(chol.l.as_ref(), &mut lam);
    solve_lower_transpose(chol.l.as_ref(), &mut lam);
    let scale = num_data / n as f64;
    // Everything but m_q is independent of the sweep order (S_q depends on A, Λ and W_q
    // only), so it is computed for all latents in parallel; the Gauss–Seidel loop below
    // is left with O(M n) work per latent. (Serially it was a third of the sweep.)
    struct Prep {
        w: Mat<f64>,
        la: Vec<f64>,
        cq: f64,
        p_chol: Mat<f64>,
        c: Mat<f64>,
        mu: Vec<f64>,
    }
    let preps: Vec<Prep> = (0..l.q)
        .into_par_iter()
        .map(|q| {
            let lat = params.latent(q);
            let w = lat.whiten(x, jitter.kzz, jitter.max)?.0;
            let la: Vec<f64> = (0..t).map(|i| (0..t).map(|j| lam[(i, j)] * a[(q, j)]).sum()).collect();
            let cq: f64 = (0..t).map(|i| a[(q, i)] * la[i]).sum();
            // P = I + κ W Wᵀ, S = P⁻¹ = C Cᵀ.
            let mut p = Mat::<f64>::zeros(mm, mm);
            gemm(&mut p, false, w.as_ref(), w.transpose(), scale * cq);
            for i in 0..mm {
                p[(i, i)] += 1.0;
            }
            let p_chol = cholesky_jittered(p.as_ref(), 0.0, 0.0)?.l;
            let mut s = Mat::<f64>::identity(mm, mm);
            solve_lower(p_chol.as_ref(), &mut s);
            solve_lower_transpose(p_chol.as_ref(), &mut s);
            let c = cholesky_jittered(s.as_ref(), 0.0, 1e-10)?.l;
            let mu: Vec<f64> = (0..n).map(|b| dot(w.col_as_slice(b), &lat.m)).collect();
            Ok(Prep {
                w,
                la,
                cq,
                p_chol,
                c,
                mu,
            })
        })
        .collect::<Result<_, ModelError>>()?;
    // R = Y − M_g A, kept current as each latent's mean changes.
    let mut r = y.to_owned();
    let mg = Mat::<f64>::from_fn(n, l.q, |b, q| preps[q].mu[b]);
    gemm(&mut r, true, mg.as_ref(), a.as_ref(), -1.0);
    let (_, _, _, mo, co) = l.latent_fields();
    let mut beta = vec![0.0; n];
    let mut rhs = Mat::<f64>::zeros(mm, 1);
    for (q, prep) in preps.iter().enumerate() {
        // β_b = a_qᵀ Λ (R_b + μ_q(x_b) a_q) = (R Λ a_q)_b + μ_q(x_b) c_q
        for (bv, &m) in beta.iter_mut().zip(&prep.mu) {
            *bv = m * prep.cq;
        }
        for k in 0..t {
            let lk = prep.la[k];
            for (bv, &rv) in beta.iter_mut().zip(r.col_as_slice(k)) {
                *bv += lk * rv;
            }
        }
        // m_q = S (N/n) W β
        gemm(
            &mut rhs,
            false,
            prep.w.as_ref(),
            MatRef::from_column_major_slice(&beta, n, 1),
            scale,
        );
        solve_lower(prep.p_chol.as_ref(), &mut rhs);
        solve_lower_transpose(prep.p_chol.as_ref(), &mut rhs);
        let m_new: Vec<f64> = (0..mm).map(|i| rhs[(i, 0)]).collect();
        // R += (μ_old − μ_new) a_qᵀ
        let delta: Vec<f64> = (0..n)
            .map(|b| prep.mu[b] - dot(prep.w.col_as_slice(b), &m_new))
            .collect();
        for k in 0..t {
            let aqk = a[(q, k)];
            for (rv, &dv) in r.col_as_slice_mut(k).iter_mut().zip(&delta) {
                *rv += dv * aqk;
            }
        }
        // Only q(v_q) changes: write m and C (lower; upper stays 0) into the flat block.
        let base = l.latent(q);
        params.flat[base + mo..base + mo + mm].copy_from_slice(&m_new);
        for j in 0..mm {
            for i in 0..mm {
                params.flat[base + co + i + j * mm] = if i >= j { prep.c[(i, j)] } else { 0.0 };
            }
        }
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

/// Test hook: the joint variational optimum (panics on numerical failure).
#[cfg(test)]
pub(crate) fn variational_optimum_for_tests(
    p: &mut GpParams,
    x: MatRef<'_, f64>,
    y: MatRef<'_, f64>,
    num_data: f64,
    jitter: Jitter,
) -> usize {
    variational_optimum(p, x, y, num_data, jitter, 1e-12).expect("variational optimum")
}
