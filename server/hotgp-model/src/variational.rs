//! One latent GP with a whitened sparse variational posterior.
//!
//! Inducing values $u = L v$ with $K_{ZZ} + \epsilon I = L L^\top$, and
//! $q(v) = \mathcal N(m, C C^\top)$ with $C$ lower triangular. At inputs $X$, with
//! $W = L^{-1} K_{ZX}$ (one triangular solve for the whole batch):
//!
//! * mean $\mu = W^\top m$,
//! * variance $\sigma^2_b = k(x_b, x_b) - \lVert w_b\rVert^2 + \lVert C^\top w_b \rVert^2$,
//! * $\mathrm{KL}(q(v)\,\Vert\,\mathcal N(0, I)) =
//!   \tfrac12(\lVert C\rVert_F^2 + m^\top m - M - 2\sum_i \ln|C_{ii}|)$.
//!
//! The backward pass is written by hand: with upstream $\bar\mu, \bar\sigma^2$ and
//! $P = C^\top W$,
//! $\bar m = W\bar\mu$, $\bar W = m\bar\mu^\top - 2W\operatorname{diag}(\bar\sigma^2) +
//! 2CP\operatorname{diag}(\bar\sigma^2)$, $\bar C = 2W\operatorname{diag}(\bar\sigma^2)P^\top$
//! (lower part), $\bar K_{ZX} = L^{-\top}\bar W$, $\bar L = -\bar K_{ZX} W^\top$, then
//! through the Cholesky ([`crate::linalg::cholesky_backward`]) and the kernel.
//! Cost per latent and batch of B: $O(M^2 B + M^3 + MBD)$.

use faer::{Mat, MatRef};

use crate::kernel::{KernelEval, Matern52};
use crate::linalg::{cholesky_backward, cholesky_jittered, dot, gemm, solve_lower, solve_lower_transpose};
use crate::ModelError;

/// Parameters of one latent, in constrained form.
#[derive(Clone, Debug)]
pub struct Latent {
    /// Its kernel.
    pub kernel: Matern52,
    /// Inducing inputs, `M × D`.
    pub z: Mat<f64>,
    /// Whitened variational mean, length `M`.
    pub m: Vec<f64>,
    /// Lower-triangular factor of the whitened variational covariance, `M × M`.
    pub c: Mat<f64>,
}

/// What the forward pass keeps for the backward pass.
pub struct LatentForward {
    /// Marginal means at the batch.
    pub mean: Vec<f64>,
    /// Marginal variances at the batch (not clamped: the objective stays smooth).
    pub var: Vec<f64>,
    /// KL divergence of `q(v)` from the whitened prior.
    pub kl: f64,
    /// Jitter used in the Cholesky of `K_ZZ`.
    pub jitter: f64,
    kzz: KernelEval,
    /// ψ of `K_ZX` (its values live on as `w`, solved in place).
    kzx_psi: Mat<f64>,
    l: Mat<f64>,
    w: Mat<f64>,
    p: Mat<f64>,
}

/// Gradients with respect to one latent's constrained parameters.
pub struct LatentGrad {
    /// d/d scale.
    pub scale: f64,
    /// d/d lengthscales.
    pub lengthscale: Vec<f64>,
    /// d/d inducing inputs (`M × D`).
    pub z: Mat<f64>,
    /// d/d variational mean.
    pub m: Vec<f64>,
    /// d/d variational factor (lower triangle; upper is zero).
    pub c: Mat<f64>,
}

impl Latent {
    /// Number of inducing points.
    pub fn num_inducing(&self) -> usize {
        self.z.nrows()
    }

    /// The whitened cross-covariance $W = L^{-1}K_{ZX}$ (`M × B`) and the jitter used.
    pub fn whiten(&self, x: MatRef<'_, f64>, jitter: f64, max_jitter: f64) -> Result<(Mat<f64>, f64), ModelError> {
        let kzz = self.kernel.matrix(self.z.as_ref(), self.z.as_ref(), true).k;
        let chol = cholesky_jittered(kzz.as_ref(), jitter, max_jitter)?;
        let mut w = self.kernel.matrix_only(self.z.as_ref(), x);
        solve_lower(chol.l.as_ref(), &mut w);
        Ok((w, chol.jitter))
    }

    /// Forward pass at the rows of `x` (`B × D`).
    pub fn forward(
        &self,
        x: MatRef<'_, f64>,
        jitter: f64,
        max_jitter: f64,
        var_jitter: f64,
    ) -> Result<LatentForward, ModelError> {
        let mm = self.num_inducing();
        let b = x.nrows();
        let kzz = self.kernel.matrix(self.z.as_ref(), self.z.as_ref(), true);
        let chol = cholesky_jittered(kzz.k.as_ref(), jitter, max_jitter)?;
        let KernelEval { k: mut w, psi: kzx_psi } = self.kernel.matrix(self.z.as_ref(), x, false);
        solve_lower(chol.l.as_ref(), &mut w);
        let mut p = Mat::<f64>::zeros(mm, b);
        gemm(&mut p, false, self.c.transpose(), w.as_ref(), 1.0);
        let mut mean = vec![0.0; b];
        let mut var = vec![0.0; b];
        for j in 0..b {
            let wc = w.col_as_slice(j);
            let pc = p.col_as_slice(j);
            mean[j] = dot(wc, &self.m);
            var[j] = self.kernel.scale + var_jitter - dot(wc, wc) + dot(pc, pc);
        }
        let kl = kl_whitened(&self.m, self.c.as_ref());
        Ok(LatentForward {
            mean,
            var,
            kl,
            jitter: chol.jitter,
            kzz,
            kzx_psi,
            l: chol.l,
            w,
            p,
        })
    }

    /// Backward pass: `mean_bar`, `var_bar` are the gradients of the objective w.r.t. the
    /// batch means and variances, `kl_bar` its derivative w.r.t. the KL term.
    pub fn backward(
        &self,
        x: MatRef<'_, f64>,
        fw: &LatentForward,
        mean_bar: &[f64],
        var_bar: &[f64],
        kl_bar: f64,
    ) -> LatentGrad {
        let mm = self.num_inducing();
        let b = x.nrows();
        // m̄ = W μ̄ (+ KL part)
        let mut m_bar: Vec<f64> = (0..mm).map(|i| kl_bar * self.m[i]).collect();
        for j in 0..b {
            let wc = fw.w.col_as_slice(j);
            for i in 0..mm {
                m_bar[i] += wc[i] * mean_bar[j];
            }
        }
        // W diag(v̄), P diag(v̄) and W̄ = m μ̄ᵀ − 2 W diag(v̄) (+ 2 C P diag(v̄) below),
        // column by column (contiguous, vectorizable).
        let mut wv = fw.w.clone();
        let mut pv = fw.p.clone();
        let mut w_bar = Mat::<f64>::zeros(mm, b);
        for j in 0..b {
            let (vb, mb) = (var_bar[j], mean_bar[j]);
            let wvc = wv.col_as_slice_mut(j);
            wvc.iter_mut().for_each(|v| *v *= vb);
            pv.col_as_slice_mut(j).iter_mut().for_each(|v| *v *= vb);
            for ((o, &wvi), &mi) in w_bar.col_as_slice_mut(j).iter_mut().zip(wvc.iter()).zip(&self.m) {
                *o = mi * mb - 2.0 * wvi;
            }
        }
        // C̄ = 2 W diag(v̄) Pᵀ, lower part, plus the KL gradient C − diag(1/C_ii). (faer's
        // triangular products, half the flops here and for C P below, ran slower at
        // M = 100 than these dense GEMMs: 22.8–24.7 vs 20.8–21.8 ms per ELBO step.)
        let mut c_bar = Mat::<f64>::zeros(mm, mm);
        gemm(&mut c_bar, false, wv.as_ref(), fw.p.transpose(), 2.0);
        for j in 0..mm {
            for i in 0..j {
                c_bar[(i, j)] = 0.0;
            }
            for i in j..mm {
                c_bar[(i, j)] += kl_bar * self.c[(i, j)];
            }
            c_bar[(j, j)] -= kl_bar / self.c[(j, j)];
        }
        gemm(&mut w_bar, true, self.c.as_ref(), pv.as_ref(), 2.0);
        // K̄_ZX = L^{-T} W̄ ;  L̄ = −K̄_ZX Wᵀ
        // The scale's gradient through K_ZX = L W: Σ K̄ ∘ K_ZX = Σ W̄ ∘ W (K̄ = L^{-T} W̄).
        let wbar_dot_w: f64 = (0..b).map(|j| dot(w_bar.col_as_slice(j), fw.w.col_as_slice(j))).sum();
        solve_lower_transpose(fw.l.as_ref(), &mut w_bar);
        let kzx_bar = w_bar;
        let mut l_bar = Mat::<f64>::zeros(mm, mm);
        gemm(&mut l_bar, false, kzx_bar.as_ref(), fw.w.transpose(), -1.0);
        let kzz_bar = cholesky_backward(fw.l.as_ref(), l_bar.as_ref());
        let gx = self
            .kernel
            .backward_first(self.z.as_ref(), x, &fw.kzx_psi, kzx_bar.as_ref());
        let gz = self
            .kernel
            .backward(self.z.as_ref(), self.z.as_ref(), &fw.kzz, kzz_bar.as_ref());
        let mut z_bar = gx.a;
        for j in 0..z_bar.ncols() {
            for i in 0..mm {
                z_bar[(i, j)] += gz.a[(i, j)] + gz.b[(i, j)];
            }
        }
        // k(x, x) = scale contributes Σ v̄ to the scale.
        let s = self.kernel.scale;
        let gx_scale = if s != 0.0 { wbar_dot_w / s } else { 0.0 };
        let scale = gx_scale + gz.scale + var_bar.iter().sum::<f64>();
        let lengthscale = gx.lengthscale.iter().zip(&gz.lengthscale).map(|(a, b)| a + b).collect();
        LatentGrad {
            scale,
            lengthscale,
            z: z_bar,
            m: m_bar,
            c: c_bar,
        }
    }
}

/// $\mathrm{KL}(\mathcal N(m, CC^\top)\,\Vert\,\mathcal N(0, I))$.
pub fn kl_whitened(m: &[f64], c: MatRef<'_, f64>) -> f64 {
    let mm = m.len();
    let mut tr = 0.0;
    let mut logdet = 0.0;
    for j in 0..mm {
        for i in j..mm {
            tr += c[(i, j)] * c[(i, j)];
        }
        logdet += c[(j, j)].abs().ln();
    }
    let mtm: f64 = m.iter().map(|v| v * v).sum();
    0.5 * (tr + mtm - mm as f64 - 2.0 * logdet)
}
