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
//! With $U = CC^\top - I$ the variance is $\sigma^2_b = k(x_b, x_b) + w_b^\top U w_b$,
//! and the pass keeps $Y = UW$. The backward pass is written by hand: with upstream
//! $\bar\mu, \bar\sigma^2$,
//! $\bar m = W\bar\mu$, $\bar W = m\bar\mu^\top + 2Y\operatorname{diag}(\bar\sigma^2)$,
//! $\bar U = W\operatorname{diag}(\bar\sigma^2)W^\top$, $\bar C = 2\bar U C$ (lower part),
//! $\bar K_{ZX} = L^{-\top}\bar W$, and through the Cholesky with
//! $L^\top\bar L = -\bar W W^\top = -(m\,(W\bar\mu)^\top + 2U\bar U)$, an `M × M` product
//! (see [`crate::linalg::cholesky_backward_from_product`]); then through the kernel.
//! Cost per latent and batch of B: four `M × M × B` products (two of them triangular
//! solves), $O(M^3 + MBD)$ besides.

use faer::{Mat, MatRef};

use crate::kernel::{ensure_shape, KernelEval, Matern52};
use crate::linalg::{
    cholesky_backward_from_product, cholesky_jittered, dot, gemm, gemm_symmetric, solve_lower, solve_lower_transpose,
};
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

/// What the forward pass keeps for the backward pass. Its buffers are reused by
/// [`Latent::forward_into`] when the shapes repeat, as they do across training steps.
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
    /// `C Cᵀ − I`.
    u: Mat<f64>,
    w: Mat<f64>,
    /// `U W`; the backward pass turns it into W̄, then K̄_ZX, in place.
    y: Mat<f64>,
    /// `M × B` and `M × M` scratch for the backward pass.
    scratch: Mat<f64>,
    u_bar: Mat<f64>,
    wbar_wt: Mat<f64>,
    /// Set by the forward pass, cleared by the backward pass (which consumes `y`).
    fresh: bool,
}

impl Default for LatentForward {
    fn default() -> Self {
        Self {
            mean: Vec::new(),
            var: Vec::new(),
            kl: 0.0,
            jitter: 0.0,
            kzz: KernelEval {
                k: Mat::new(),
                psi: Mat::new(),
            },
            kzx_psi: Mat::new(),
            l: Mat::new(),
            u: Mat::new(),
            w: Mat::new(),
            y: Mat::new(),
            scratch: Mat::new(),
            u_bar: Mat::new(),
            wbar_wt: Mat::new(),
            fresh: false,
        }
    }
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
        let mut out = LatentForward::default();
        self.forward_into(x, jitter, max_jitter, var_jitter, &mut out)?;
        Ok(out)
    }

    /// [`Self::forward`] into `out`, reusing its buffers.
    pub fn forward_into(
        &self,
        x: MatRef<'_, f64>,
        jitter: f64,
        max_jitter: f64,
        var_jitter: f64,
        out: &mut LatentForward,
    ) -> Result<(), ModelError> {
        let mm = self.num_inducing();
        let b = x.nrows();
        out.fresh = false;
        let z = self.z.as_ref();
        self.kernel.matrix_into(z, z, true, &mut out.kzz.k, &mut out.kzz.psi);
        let chol = cholesky_jittered(out.kzz.k.as_ref(), jitter, max_jitter)?;
        out.l = chol.l;
        out.jitter = chol.jitter;
        self.kernel.matrix_into(z, x, false, &mut out.w, &mut out.kzx_psi);
        solve_lower(out.l.as_ref(), &mut out.w);
        // U = C Cᵀ − I, made exactly symmetric (the GEMM is not bit-symmetric).
        ensure_shape(&mut out.u, mm, mm);
        gemm(&mut out.u, false, self.c.as_ref(), self.c.transpose(), 1.0);
        for j in 0..mm {
            out.u[(j, j)] -= 1.0;
            for i in j + 1..mm {
                let v = 0.5 * (out.u[(i, j)] + out.u[(j, i)]);
                out.u[(i, j)] = v;
                out.u[(j, i)] = v;
            }
        }
        ensure_shape(&mut out.y, mm, b);
        gemm(&mut out.y, false, out.u.as_ref(), out.w.as_ref(), 1.0);
        out.mean.resize(b, 0.0);
        out.var.resize(b, 0.0);
        let base = self.kernel.scale + var_jitter;
        for j in 0..b {
            let wc = out.w.col_as_slice(j);
            out.mean[j] = dot(wc, &self.m);
            out.var[j] = base + dot(wc, out.y.col_as_slice(j));
        }
        out.kl = kl_whitened(&self.m, self.c.as_ref());
        out.fresh = true;
        Ok(())
    }

    /// Backward pass: `mean_bar`, `var_bar` are the gradients of the objective w.r.t. the
    /// batch means and variances, `kl_bar` its derivative w.r.t. the KL term. It consumes
    /// the forward pass's `Y` in place, so each forward pass supports one backward pass.
    ///
    /// # Panics
    /// If `fw` was not filled by a forward pass since its last backward pass.
    pub fn backward(
        &self,
        x: MatRef<'_, f64>,
        fw: &mut LatentForward,
        mean_bar: &[f64],
        var_bar: &[f64],
        kl_bar: f64,
    ) -> LatentGrad {
        assert!(fw.fresh, "Latent::backward needs a fresh forward pass");
        fw.fresh = false;
        let mm = self.num_inducing();
        let b = x.nrows();
        // W μ̄ (for m̄ = W μ̄ + KL part) and W̄ = m μ̄ᵀ + 2 Y diag(v̄) in place of Y, in one
        // pass over the columns; T = W diag(v̄) into scratch unless v̄ is constant (as in
        // the ELBO, whose noise is the same at every point), when Ū = v̄ W Wᵀ.
        let uniform = var_bar.iter().all(|&v| v == var_bar[0]);
        let mut w_mu = vec![0.0; mm];
        if !uniform {
            ensure_shape(&mut fw.scratch, mm, b);
        }
        for j in 0..b {
            let (vb, mb) = (var_bar[j], mean_bar[j]);
            let wc = fw.w.col_as_slice(j);
            if uniform {
                for (o, &wi) in w_mu.iter_mut().zip(wc) {
                    *o += wi * mb;
                }
            } else {
                for ((o, t), &wi) in w_mu.iter_mut().zip(fw.scratch.col_as_slice_mut(j)).zip(wc) {
                    *o += wi * mb;
                    *t = wi * vb;
                }
            }
            for (yi, &mi) in fw.y.col_as_slice_mut(j).iter_mut().zip(&self.m) {
                *yi = mi * mb + 2.0 * vb * *yi;
            }
        }
        let m_bar: Vec<f64> = (0..mm).map(|i| kl_bar * self.m[i] + w_mu[i]).collect();
        // Ū = W diag(v̄) Wᵀ.
        ensure_shape(&mut fw.u_bar, mm, mm);
        let u_bar = &mut fw.u_bar;
        if uniform {
            let v = var_bar.first().copied().unwrap_or(0.0);
            gemm_symmetric(u_bar, fw.w.as_ref(), fw.w.transpose(), v);
        } else {
            gemm_symmetric(u_bar, fw.scratch.as_ref(), fw.w.transpose(), 1.0);
        }
        // C̄ = 2 Ū C, lower part, plus the KL gradient C − diag(1/C_ii).
        let mut c_bar = Mat::<f64>::zeros(mm, mm);
        gemm(&mut c_bar, false, u_bar.as_ref(), self.c.as_ref(), 2.0);
        for j in 0..mm {
            for i in 0..j {
                c_bar[(i, j)] = 0.0;
            }
            for i in j..mm {
                c_bar[(i, j)] += kl_bar * self.c[(i, j)];
            }
            c_bar[(j, j)] -= kl_bar / self.c[(j, j)];
        }
        // W̄ Wᵀ = m (W μ̄)ᵀ + 2 U Ū: an M × M × M product instead of M × B × M.
        ensure_shape(&mut fw.wbar_wt, mm, mm);
        let wbar_wt = &mut fw.wbar_wt;
        gemm(wbar_wt, false, fw.u.as_ref(), u_bar.as_ref(), 2.0);
        for j in 0..mm {
            for i in 0..mm {
                wbar_wt[(i, j)] += self.m[i] * w_mu[j];
            }
        }
        // The scale's gradient through K_ZX = L W: Σ K̄ ∘ K_ZX = Σ W̄ ∘ W = tr(W̄ Wᵀ).
        let wbar_dot_w: f64 = (0..mm).map(|i| wbar_wt[(i, i)]).sum();
        // K̄_ZX = L^{-T} W̄, in place; through the Cholesky with Lᵀ L̄ = −W̄ Wᵀ.
        solve_lower_transpose(fw.l.as_ref(), &mut fw.y);
        for j in 0..mm {
            for i in j..mm {
                wbar_wt[(i, j)] = -wbar_wt[(i, j)];
            }
        }
        cholesky_backward_from_product(fw.l.as_ref(), wbar_wt);
        let kzz_bar = &fw.wbar_wt;
        let gx = self
            .kernel
            .backward_first(self.z.as_ref(), x, &fw.kzx_psi, fw.y.as_ref(), &mut fw.scratch);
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

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// `f = Σ a_b μ_b + Σ c_b σ²_b + κ KL` against central differences, for every
    /// constrained parameter, with per-point `c` (the general path) and constant `c` (the
    /// path the ELBO takes).
    #[test]
    fn latent_backward_matches_central_differences() {
        for uniform in [false, true] {
            let mut rng = ChaCha8Rng::seed_from_u64(if uniform { 11 } else { 12 });
            let (m, d, b) = (6, 3, 9);
            let lat = Latent {
                kernel: Matern52 {
                    scale: 0.8 + rng.random::<f64>(),
                    lengthscale: (0..d).map(|_| 0.7 + rng.random::<f64>()).collect(),
                },
                z: Mat::from_fn(m, d, |_, _| rng.random::<f64>() * 2.0 - 1.0),
                m: (0..m).map(|_| rng.random::<f64>() - 0.5).collect(),
                c: Mat::from_fn(m, m, |i, j| match i.cmp(&j) {
                    std::cmp::Ordering::Equal => 0.5 + rng.random::<f64>(),
                    std::cmp::Ordering::Greater => 0.3 * (rng.random::<f64>() - 0.5),
                    std::cmp::Ordering::Less => 0.0,
                }),
            };
            let x = Mat::<f64>::from_fn(b, d, |_, _| rng.random::<f64>() * 2.0 - 1.0);
            let a: Vec<f64> = (0..b).map(|_| rng.random::<f64>() - 0.5).collect();
            let c0 = rng.random::<f64>() - 0.5;
            let c: Vec<f64> = (0..b)
                .map(|_| if uniform { c0 } else { rng.random::<f64>() - 0.5 })
                .collect();
            let kappa = 0.3;
            let f = |lat: &Latent| -> f64 {
                let fw = lat.forward(x.as_ref(), 1e-10, 1e-10, 0.0).unwrap();
                let lin: f64 = (0..b).map(|i| a[i] * fw.mean[i] + c[i] * fw.var[i]).sum();
                lin + kappa * fw.kl
            };
            let mut fw = lat.forward(x.as_ref(), 1e-10, 1e-10, 0.0).unwrap();
            let g = lat.backward(x.as_ref(), &mut fw, &a, &c, kappa);
            let h = 1e-6;
            let check = |what: &str, fd: f64, an: f64| {
                assert!(
                    (fd - an).abs() < 1e-6 * (1.0 + an.abs()),
                    "{what} (uniform {uniform}): fd {fd} analytic {an}"
                );
            };
            let fd = |perturb: &dyn Fn(&mut Latent, f64)| {
                let (mut p, mut q) = (lat.clone(), lat.clone());
                perturb(&mut p, h);
                perturb(&mut q, -h);
                (f(&p) - f(&q)) / (2.0 * h)
            };
            check("scale", fd(&|l, e| l.kernel.scale += e), g.scale);
            for k in 0..d {
                check(
                    "lengthscale",
                    fd(&|l, e| l.kernel.lengthscale[k] += e),
                    g.lengthscale[k],
                );
                for i in 0..m {
                    check("z", fd(&|l, e| l.z[(i, k)] += e), g.z[(i, k)]);
                }
            }
            for i in 0..m {
                check("m", fd(&|l, e| l.m[i] += e), g.m[i]);
                for j in 0..=i {
                    check("c", fd(&|l, e| l.c[(i, j)] += e), g.c[(i, j)]);
                }
            }
        }
    }

    #[test]
    #[should_panic(expected = "fresh forward pass")]
    fn a_second_backward_without_a_forward_panics() {
        let lat = Latent {
            kernel: Matern52 {
                scale: 1.0,
                lengthscale: vec![1.0; 2],
            },
            z: Mat::from_fn(3, 2, |i, j| (i + j) as f64),
            m: vec![0.1; 3],
            c: Mat::identity(3, 3),
        };
        let x = Mat::<f64>::from_fn(4, 2, |i, j| (i * j) as f64 * 0.3);
        let mut fw = lat.forward(x.as_ref(), 1e-8, 1e-8, 0.0).unwrap();
        let (a, c) = (vec![0.1; 4], vec![0.2; 4]);
        let _ = lat.backward(x.as_ref(), &mut fw, &a, &c, 0.0);
        let _ = lat.backward(x.as_ref(), &mut fw, &a, &c, 0.0);
    }
}
