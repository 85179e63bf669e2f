//! Fast batch prediction from quantities precomputed once per fit.
//!
//! Per latent: $w = L^{-\top} m$ and $Q = L^{-\top}(CC^\top - I)L^{-1}$, so at a batch
//! with $K = k(Z, X)$ (`M × B`) the marginal mean is $K^\top w$ and the variance is
//! $s + \operatorname{colsum}(K \circ QK)$: one kernel evaluation and one `M × M × B`
//! GEMM per latent, no per-point Cholesky. Mixing is two more GEMMs for the whole batch:
//! means $A^\top M_g$ and covariances $\operatorname{vec}(a_q a_q^\top)$ weighted by the
//! latent variances.

use faer::{Mat, MatRef};
use rayon::prelude::*;

use super::{GpParams, Jitter};
use crate::kernel::Matern52;
use crate::linalg::{cholesky_jittered, gemm, solve_lower_transpose};
use crate::{ModelError, PartialPrediction, Prediction};

/// Rows predicted per block: bounds the `M × B` kernel buffers at large batches.
const CHUNK: usize = 2048;

struct LatentPredictor {
    kernel: Matern52,
    z: Mat<f64>,
    w: Vec<f64>,
    qm: Mat<f64>,
}

/// Everything a prediction needs, immutable after construction (safe to share across
/// threads and to swap atomically in a server).
pub struct GpPredictor {
    latents: Vec<LatentPredictor>,
    /// `T × Q` transposed mixing matrix.
    at: Mat<f64>,
    /// `T² × Q`: column q is vec(a_q a_qᵀ).
    aa: Mat<f64>,
    /// `T × Q`: row j is `a_qj²` (the diagonal of `a_q a_qᵀ`).
    a_diag: Mat<f64>,
    /// `T × Q`: row j is `a_qj a_q,T−1` (the last column of `a_q a_qᵀ`).
    a_last: Mat<f64>,
    /// vec(Σn + ε_o I), length T².
    noise: Vec<f64>,
    latent_jitter: f64,
    t: usize,
    d: usize,
}

impl GpPredictor {
    /// Precompute from fitted parameters.
    pub fn new(params: &GpParams, jitter: Jitter) -> Result<Self, ModelError> {
        let l = params.layout;
        let latents = (0..l.q)
            .into_par_iter()
            .map(|q| {
                let lat = params.latent(q);
                let kzz = lat.kernel.matrix(lat.z.as_ref(), lat.z.as_ref(), true).k;
                let chol = cholesky_jittered(kzz.as_ref(), jitter.kzz, jitter.max)?;
                let mut w = Mat::<f64>::from_fn(l.m, 1, |i, _| lat.m[i]);
                solve_lower_transpose(chol.l.as_ref(), &mut w);
                let mut u = lat.c.clone();
                solve_lower_transpose(chol.l.as_ref(), &mut u);
                let mut v = Mat::<f64>::identity(l.m, l.m);
                solve_lower_transpose(chol.l.as_ref(), &mut v);
                let mut qm = Mat::<f64>::zeros(l.m, l.m);
                gemm(&mut qm, false, u.as_ref(), u.transpose(), 1.0);
                gemm(&mut qm, true, v.as_ref(), v.transpose(), -1.0);
                Ok(LatentPredictor {
                    kernel: lat.kernel,
                    z: lat.z,
                    w: (0..l.m).map(|i| w[(i, 0)]).collect(),
                    qm,
                })
            })
            .collect::<Result<Vec<_>, ModelError>>()?;
        let a = params.mix();
        let t = l.t;
        let at = a.transpose().to_owned();
        let aa = Mat::<f64>::from_fn(t * t, l.q, |ij, q| a[(q, ij / t)] * a[(q, ij % t)]);
        let a_diag = Mat::<f64>::from_fn(t, l.q, |j, q| a[(q, j)] * a[(q, j)]);
        let a_last = Mat::<f64>::from_fn(t, l.q, |j, q| a[(q, j)] * a[(q, t - 1)]);
        let sn = params.noise().covariance();
        let noise = (0..t * t)
            .map(|ij| sn[(ij / t, ij % t)] + if ij / t == ij % t { jitter.output } else { 0.0 })
            .collect();
        Ok(Self {
            latents,
            at,
            aa,
            a_diag,
            a_last,
            noise,
            latent_jitter: jitter.latent,
            t,
            d: l.d,
        })
    }

    /// Number of outputs.
    pub fn num_outputs(&self) -> usize {
        self.t
    }

    /// Input dimension.
    pub fn input_dim(&self) -> usize {
        self.d
    }

    /// Predictive mean and full covariance (noise included) at the rows of `x`.
    pub fn predict(&self, x: MatRef<'_, f64>) -> Prediction {
        assert_eq!(x.ncols(), self.d, "input columns");
        let n = x.nrows();
        let mut out = Prediction::zeros(n, self.t);
        let mut start = 0;
        while start < n {
            let end = (start + CHUNK).min(n);
            self.predict_block(x.subrows(start, end - start), start, &mut out);
            start = end;
        }
        out
    }

    /// The mean and, if `with_var`, the marginal variance of every latent at the rows of
    /// `x` (`Q × B` each; the variance is empty without `with_var`, which skips the
    /// `M × M × B` GEMM per latent).
    fn latent_moments(&self, x: MatRef<'_, f64>, with_var: bool) -> (Mat<f64>, Mat<f64>) {
        let b = x.nrows();
        let q = self.latents.len();
        let latent_jitter = self.latent_jitter;
        let per: Vec<(Vec<f64>, Vec<f64>)> = self
            .latents
            .par_iter()
            .map(|lp| {
                let k = lp.kernel.matrix_only(lp.z.as_ref(), x);
                let mut mean = vec![0.0; b];
                for j in 0..b {
                    mean[j] = k.col_as_slice(j).iter().zip(&lp.w).map(|(a, c)| a * c).sum();
                }
                if !with_var {
                    return (mean, Vec::new());
                }
                let mut qk = Mat::<f64>::zeros(k.nrows(), b);
                gemm(&mut qk, false, lp.qm.as_ref(), k.as_ref(), 1.0);
                let mut var = vec![0.0; b];
                for j in 0..b {
                    let kc = k.col_as_slice(j);
                    let qc = qk.col_as_slice(j);
                    let quad: f64 = kc.iter().zip(qc).map(|(a, c)| a * c).sum();
                    // Variance floor: round-off can push a tiny variance below zero.
                    var[j] = (lp.kernel.scale + quad).max(0.0) + latent_jitter;
                }
                (mean, var)
            })
            .collect();
        let mg = Mat::<f64>::from_fn(q, b, |qi, j| per[qi].0[j]);
        let vg = if with_var {
            Mat::<f64>::from_fn(q, b, |qi, j| per[qi].1[j])
        } else {
            Mat::<f64>::zeros(0, 0)
        };
        (mg, vg)
    }

    /// The mean, the variances and the covariances with the reward (the last output) at
    /// the rows of `x`; with `with_cov` false, the mean only (no latent variance at all).
    /// Never forms a `T × T` block: `O(T·Q)` per point instead of `O(T²·Q)`.
    pub fn predict_partial(&self, x: MatRef<'_, f64>, with_cov: bool) -> PartialPrediction {
        assert_eq!(x.ncols(), self.d, "input columns");
        let (n, t) = (x.nrows(), self.t);
        let mut out = PartialPrediction::zeros(n, t, with_cov);
        let mut start = 0;
        while start < n {
            let end = (start + CHUNK).min(n);
            let (mg, vg) = self.latent_moments(x.subrows(start, end - start), with_cov);
            let b = end - start;
            let mut mean = Mat::<f64>::zeros(t, b);
            gemm(&mut mean, false, self.at.as_ref(), mg.as_ref(), 1.0);
            for j in 0..b {
                let i = start + j;
                out.mean[i * t..(i + 1) * t].copy_from_slice(mean.col_as_slice(j));
            }
            if with_cov {
                let mut var = Mat::<f64>::zeros(t, b);
                gemm(&mut var, false, self.a_diag.as_ref(), vg.as_ref(), 1.0);
                let mut last = Mat::<f64>::zeros(t, b);
                gemm(&mut last, false, self.a_last.as_ref(), vg.as_ref(), 1.0);
                for j in 0..b {
                    let i = start + j;
                    for k in 0..t {
                        out.var[i * t + k] = var[(k, j)] + self.noise[k * t + k];
                        out.reward_cov[i * t + k] = last[(k, j)] + self.noise[k * t + t - 1];
                    }
                }
            }
            start = end;
        }
        out
    }

    fn predict_block(&self, x: MatRef<'_, f64>, start: usize, out: &mut Prediction) {
        let b = x.nrows();
        let t = self.t;
        let (mg, vg) = self.latent_moments(x, true);
        let mut mean = Mat::<f64>::zeros(t, b);
        gemm(&mut mean, false, self.at.as_ref(), mg.as_ref(), 1.0);
        let mut cov = Mat::<f64>::zeros(t * t, b);
        gemm(&mut cov, false, self.aa.as_ref(), vg.as_ref(), 1.0);
        for j in 0..b {
            let i = start + j;
            out.mean[i * t..(i + 1) * t].copy_from_slice(mean.col_as_slice(j));
            let dst = &mut out.cov[i * t * t..(i + 1) * t * t];
            for ((d, c), nz) in dst.iter_mut().zip(cov.col_as_slice(j)).zip(&self.noise) {
                *d = c + nz;
            }
        }
    }
}
