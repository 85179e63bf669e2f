//! The evidence lower bound and its exact gradient.
//!
//! For a batch of `B` inputs and a data set of size `N` (GPyTorch's `num_data`):
//! $$\mathcal L = \frac1B\sum_{b} \mathbb E_{q}\ln \mathcal N(y_b \mid f(x_b), \Sigma_n) - \frac1N\sum_q \mathrm{KL}(q(v_q)\,\Vert\,\mathcal N(0, I)),$$
//! which equals GPyTorch's `VariationalELBO` for diagonal noise. With
//! $\Lambda = \Sigma_n^{-1}$, residuals $E = Y - M_g A$ ($M_g$: `B × Q` latent means) and
//! latent variances $V$ (`B × Q`), the gradient of the loss $-\mathcal L$ is
//! $\partial/\partial M_g = -\tfrac1B E\Lambda A^\top$,
//! $\partial/\partial V_{bq} = \tfrac1{2B}(A\Lambda A^\top)_{qq}$,
//! $\partial/\partial A = -\tfrac1B(M_g^\top E\Lambda - \operatorname{diag}(\textstyle\sum_b V_{bq})A\Lambda)$,
//! $\partial/\partial\Sigma_n = -\tfrac1{2B}[\Lambda(E^\top E + \sum_b\Sigma_f(x_b))\Lambda - B\Lambda]$,
//! and each latent's part is finished by [`crate::variational::Latent::backward`].

use faer::{Mat, MatRef};
use rayon::prelude::*;

use super::{GpParams, KERNEL_POSITIVE};
use crate::linalg::{cholesky_jittered, gemm};
use crate::variational::LatentForward;
use crate::ModelError;

const LN_2PI: f64 = 1.837_877_066_409_345_3;

/// The ELBO and its parts, per datum.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ElboValue {
    /// $\mathcal L$.
    pub elbo: f64,
    /// Batch average of the expected log-likelihood.
    pub expected_log_lik: f64,
    /// $\sum_q \mathrm{KL}_q$ (not divided by N).
    pub kl: f64,
    /// Largest `K_ZZ` jitter any latent needed.
    pub jitter: f64,
}

/// Jitter settings used by the ELBO and the predictor.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Jitter {
    /// Base jitter on `K_ZZ`.
    pub kzz: f64,
    /// Largest jitter to try on `K_ZZ`.
    pub max: f64,
    /// Jitter added to every latent's marginal variance (GPyTorch's
    /// `VariationalStrategy` adds one to its data–data covariance).
    pub latent: f64,
    /// Jitter on each point's `Σ_f`.
    pub output: f64,
}

/// Buffers an optimizer loop keeps across ELBO evaluations ([`elbo_in`]): each latent's
/// forward-pass matrices, reused while the batch shape repeats.
#[derive(Default)]
pub struct ElboWorkspace {
    fwd: Vec<LatentForward>,
}

/// Evaluate the ELBO at the rows of `x` (`B × D`) with targets `y` (`B × T`).
///
/// If `grad` is given (length = `params.layout.len()`), it receives the gradient of the
/// **loss** $-\mathcal L$ with respect to the flat (raw) parameters.
pub fn elbo(
    params: &GpParams,
    x: MatRef<'_, f64>,
    y: MatRef<'_, f64>,
    num_data: f64,
    jitter: Jitter,
    grad: Option<&mut [f64]>,
) -> Result<ElboValue, ModelError> {
    elbo_in(&mut ElboWorkspace::default(), params, x, y, num_data, jitter, grad)
}

/// [`elbo`] with buffers kept in `ws` between calls.
pub fn elbo_in(
    ws: &mut ElboWorkspace,
    params: &GpParams,
    x: MatRef<'_, f64>,
    y: MatRef<'_, f64>,
    num_data: f64,
    jitter: Jitter,
    grad: Option<&mut [f64]>,
) -> Result<ElboValue, ModelError> {
    let l = params.layout;
    let (bsz, t, qn) = (x.nrows(), l.t, l.q);
    assert_eq!(y.nrows(), bsz, "targets rows");
    assert_eq!(y.ncols(), t, "targets columns");
    assert_eq!(x.ncols(), l.d, "input columns");
    ws.fwd.resize_with(qn, LatentForward::default);
    let fwd = &mut ws.fwd;
    // Each latent's parameters are unpacked on the thread that runs its forward pass
    // (serially, the unpacking was ~3% of a step).
    let latents: Vec<_> = fwd
        .par_iter_mut()
        .enumerate()
        .map(|(q, out)| {
            let lat = params.latent(q);
            lat.forward_into(x, jitter.kzz, jitter.max, jitter.latent, out)
                .map(|()| lat)
        })
        .collect::<Result<_, _>>()?;
    let mu = Mat::<f64>::from_fn(bsz, qn, |b, q| fwd[q].mean[b]);
    let a = params.mix();
    let noise = params.noise();
    let sn = noise.covariance();
    let chol = cholesky_jittered(sn.as_ref(), 0.0, 0.0)?;
    let logdet: f64 = (0..t).map(|i| 2.0 * chol.l[(i, i)].ln()).sum();
    let mut lam = Mat::<f64>::identity(t, t);
    crate::linalg::solve_lower(chol.l.as_ref(), &mut lam);
    crate::linalg::solve_lower_transpose(chol.l.as_ref(), &mut lam);
    // E = Y − M_g A, EΛ
    let mut e = y.to_owned();
    gemm(&mut e, true, mu.as_ref(), a.as_ref(), -1.0);
    let mut el = Mat::<f64>::zeros(bsz, t);
    gemm(&mut el, false, e.as_ref(), lam.as_ref(), 1.0);
    // c_q = a_qᵀ Λ a_q
    let mut al = Mat::<f64>::zeros(qn, t);
    gemm(&mut al, false, a.as_ref(), lam.as_ref(), 1.0);
    let cq: Vec<f64> = (0..qn).map(|q| (0..t).map(|k| al[(q, k)] * a[(q, k)]).sum()).collect();
    let tr_lam: f64 = (0..t).map(|i| lam[(i, i)]).sum();
    let mut ell_sum = 0.0;
    for b in 0..bsz {
        let quad: f64 = (0..t).map(|k| e[(b, k)] * el[(b, k)]).sum();
        let tr: f64 = (0..qn).map(|q| fwd[q].var[b] * cq[q]).sum::<f64>() + jitter.output * tr_lam;
        ell_sum += -0.5 * (t as f64 * LN_2PI + logdet + quad + tr);
    }
    let kl: f64 = fwd.iter().map(|f| f.kl).sum();
    let max_jitter = fwd.iter().map(|f| f.jitter).fold(0.0, f64::max);
    let ell = ell_sum / bsz as f64;
    let value = ElboValue {
        elbo: ell - kl / num_data,
        expected_log_lik: ell,
        kl,
        jitter: max_jitter,
    };
    let Some(grad) = grad else { return Ok(value) };
    assert_eq!(grad.len(), l.len(), "gradient buffer length");
    let inv_b = 1.0 / bsz as f64;
    // ∂/∂M_g = −(1/B) EΛ Aᵀ
    let mut mu_bar = Mat::<f64>::zeros(bsz, qn);
    gemm(&mut mu_bar, false, el.as_ref(), a.transpose(), -inv_b);
    let sv: Vec<f64> = (0..qn).map(|q| fwd[q].var.iter().sum()).collect();
    // ∂/∂A = −(1/B)(M_gᵀ EΛ − diag(sv) A Λ)
    let mut a_bar = Mat::<f64>::from_fn(qn, t, |q, k| inv_b * sv[q] * al[(q, k)]);
    gemm(&mut a_bar, true, mu.transpose(), el.as_ref(), -inv_b);
    // ∂/∂Σn = −(1/2B)[Λ (EᵀE + Aᵀ diag(sv) A + B j I) Λ − B Λ]
    let mut inner = Mat::<f64>::zeros(t, t);
    gemm(&mut inner, false, e.transpose(), e.as_ref(), 1.0);
    let asv = Mat::<f64>::from_fn(qn, t, |q, k| sv[q] * a[(q, k)]);
    gemm(&mut inner, true, a.transpose(), asv.as_ref(), 1.0);
    for i in 0..t {
        inner[(i, i)] += bsz as f64 * jitter.output;
    }
    let mut tmp = Mat::<f64>::zeros(t, t);
    gemm(&mut tmp, false, lam.as_ref(), inner.as_ref(), 1.0);
    let mut sn_bar = Mat::<f64>::zeros(t, t);
    gemm(&mut sn_bar, false, tmp.as_ref(), lam.as_ref(), -0.5 * inv_b);
    for j in 0..t {
        for i in 0..t {
            sn_bar[(i, j)] += 0.5 * lam[(i, j)];
        }
    }
    // Symmetrize against round-off so the chain rule sees a symmetric Σ̄n.
    let sn_bar = Mat::<f64>::from_fn(t, t, |i, j| 0.5 * (sn_bar[(i, j)] + sn_bar[(j, i)]));
    let ng = noise.backward(&sn_bar);
    // Latent backward passes, in parallel; each writes its own block of the gradient.
    let kl_bar = 1.0 / num_data;
    let (os, ls, zo, mo, co) = l.latent_fields();
    let len = l.latent_len();
    grad[..qn * len]
        .par_chunks_mut(len)
        .zip(fwd.par_iter_mut())
        .enumerate()
        .for_each(|(q, (out, fw))| {
            let mb: Vec<f64> = (0..bsz).map(|b| mu_bar[(b, q)]).collect();
            let vb = vec![0.5 * inv_b * cq[q]; bsz];
            let g = latents[q].backward(x, fw, &mb, &vb, kl_bar);
            let raw = &params.flat[l.latent(q)..l.latent(q) + len];
            out[os] = g.scale * KERNEL_POSITIVE.grad(raw[os]);
            for k in 0..l.d {
                out[ls + k] = g.lengthscale[k] * KERNEL_POSITIVE.grad(raw[ls + k]);
                for i in 0..l.m {
                    out[zo + i + k * l.m] = g.z[(i, k)];
                }
            }
            out[mo..mo + l.m].copy_from_slice(&g.m);
            for j in 0..l.m {
                for i in 0..l.m {
                    out[co + i + j * l.m] = g.c[(i, j)];
                }
            }
        });
    for q in 0..qn {
        for k in 0..t {
            grad[l.mix() + q * t + k] = a_bar[(q, k)];
        }
    }
    let pos = params.noise_positive();
    for k in 0..t {
        grad[l.task_noise() + k] = ng.task[k] * pos.grad(params.flat[l.task_noise() + k]);
    }
    grad[l.global_noise()] = ng.global * pos.grad(params.flat[l.global_noise()]);
    for k in 0..t {
        for r in 0..l.r {
            grad[l.noise_factor() + k * l.r + r] = ng.factor[(k, r)];
        }
    }
    Ok(value)
}
