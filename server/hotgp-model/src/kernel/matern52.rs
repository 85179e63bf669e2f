//! The scaled Matérn-5/2 kernel with ARD lengthscales.
//!
//! $k(a, b) = s\,\varphi(\rho)$, $\rho = \lVert (a - b) / \ell \rVert$,
//! $\varphi(\rho) = (1 + \sqrt5\rho + \tfrac53\rho^2)\,e^{-\sqrt5\rho}$.
//!
//! Derivatives use $\psi(\rho) = \tfrac53 (1 + \sqrt5\rho)\,e^{-\sqrt5\rho}$, for which
//! $\varphi'(\rho) = -\rho\,\psi(\rho)$, so
//! $\partial k/\partial a_d = -s\,\psi\,(a_d - b_d)/\ell_d^2$ and
//! $\partial k/\partial \ell_d = s\,\psi\,(a_d - b_d)^2/\ell_d^3$: no division by $\rho$,
//! hence no singularity at $a = b$.

use faer::{Mat, MatRef};

use crate::linalg::{dot, gemm, sum};

const SQRT5: f64 = 2.236_067_977_499_79;

/// Scaled Matérn-5/2 ARD kernel: `scale` is the output scale $s$ (a variance).
#[derive(Clone, Debug, PartialEq)]
pub struct Matern52 {
    /// Output scale $s$ (the prior variance of the latent).
    pub scale: f64,
    /// One lengthscale per input dimension.
    pub lengthscale: Vec<f64>,
}

/// A kernel matrix and the intermediate the backward pass needs.
pub struct KernelEval {
    /// $s\,\varphi(\rho_{ij})$.
    pub k: Mat<f64>,
    /// $\psi(\rho_{ij})$ (unscaled).
    pub psi: Mat<f64>,
}

/// Gradients of a scalar objective through a kernel matrix.
pub struct KernelGrad {
    /// With respect to the rows of the first input (`n × D`).
    pub a: Mat<f64>,
    /// With respect to the rows of the second input (`m × D`).
    pub b: Mat<f64>,
    /// With respect to the lengthscales.
    pub lengthscale: Vec<f64>,
    /// With respect to the scale.
    pub scale: f64,
}

impl Matern52 {
    /// Input dimension.
    pub fn dim(&self) -> usize {
        self.lengthscale.len()
    }

    /// Squared scaled distances $\rho^2_{ij}$ between rows of `a` (n × D) and `b` (m × D),
    /// by $|a|^2 + |b|^2 - 2ab^\top$ (one GEMM), clamped at 0. With `same`, `a` and `b`
    /// are the same points and the diagonal is set to exactly 0.
    pub fn sq_dist(&self, a: MatRef<'_, f64>, b: MatRef<'_, f64>, same: bool) -> Mat<f64> {
        let mut r2 = Mat::new();
        self.sq_dist_into(a, b, same, &mut r2);
        r2
    }

    /// [`Self::sq_dist`] into `out`, whose storage is reused when it already has the
    /// shape (training steps repeat the same shapes; fresh zeroed matrices were ~10% of
    /// an ELBO step in `memset` and page faults).
    pub fn sq_dist_into(&self, a: MatRef<'_, f64>, b: MatRef<'_, f64>, same: bool, out: &mut Mat<f64>) {
        self.sq_dist_impl(a, b, same, same, out);
    }

    /// With `same` but not `mirror`, only the lower triangle (and the zero diagonal) is
    /// set; the upper is left as the GEMM wrote it.
    fn sq_dist_impl(&self, a: MatRef<'_, f64>, b: MatRef<'_, f64>, same: bool, mirror: bool, out: &mut Mat<f64>) {
        let d = self.dim();
        assert_eq!(a.ncols(), d, "kernel input dimension");
        assert_eq!(b.ncols(), d, "kernel input dimension");
        let inv: Vec<f64> = self.lengthscale.iter().map(|l| 1.0 / l).collect();
        let as_ = Mat::<f64>::from_fn(a.nrows(), d, |i, k| a[(i, k)] * inv[k]);
        let bs = Mat::<f64>::from_fn(b.nrows(), d, |j, k| b[(j, k)] * inv[k]);
        let na: Vec<f64> = (0..a.nrows())
            .map(|i| (0..d).map(|k| as_[(i, k)].powi(2)).sum())
            .collect();
        let nb: Vec<f64> = (0..b.nrows())
            .map(|j| (0..d).map(|k| bs[(j, k)].powi(2)).sum())
            .collect();
        ensure_shape(out, a.nrows(), b.nrows());
        let r2 = out;
        // Replace, so the buffer's old contents are never read.
        gemm(r2, false, as_.as_ref(), bs.transpose(), -2.0);
        for j in 0..b.nrows() {
            let col = r2.col_as_slice_mut(j);
            for (i, v) in col.iter_mut().enumerate() {
                *v = (*v + na[i] + nb[j]).max(0.0);
            }
        }
        if same {
            // Exact symmetry (the GEMM is not bit-symmetric) and exact zeros on the diagonal.
            for j in 0..b.nrows() {
                r2[(j, j)] = 0.0;
                if mirror {
                    for i in j + 1..a.nrows() {
                        r2[(j, i)] = r2[(i, j)];
                    }
                }
            }
        }
    }

    /// The kernel matrix `k(a, b)` and $\psi$ for the backward pass.
    pub fn matrix(&self, a: MatRef<'_, f64>, b: MatRef<'_, f64>, same: bool) -> KernelEval {
        let mut ev = KernelEval {
            k: Mat::new(),
            psi: Mat::new(),
        };
        self.matrix_into(a, b, same, &mut ev.k, &mut ev.psi);
        ev
    }

    /// [`Self::matrix`] into reused buffers (see [`Self::sq_dist_into`]).
    pub fn matrix_into(
        &self,
        a: MatRef<'_, f64>,
        b: MatRef<'_, f64>,
        same: bool,
        k: &mut Mat<f64>,
        psi: &mut Mat<f64>,
    ) {
        self.sq_dist_into(a, b, same, k);
        ensure_shape(psi, k.nrows(), k.ncols());
        for j in 0..k.ncols() {
            let op = Fill {
                r2: k.col_as_slice_mut(j),
                psi: Some(psi.col_as_slice_mut(j)),
                scale: self.scale,
            };
            pulp::Arch::new().dispatch(op);
        }
    }

    /// The kernel matrix alone (prediction path: skips $\psi$).
    pub fn matrix_only(&self, a: MatRef<'_, f64>, b: MatRef<'_, f64>) -> Mat<f64> {
        let mut k = self.sq_dist(a, b, false);
        for j in 0..k.ncols() {
            pulp::Arch::new().dispatch(Fill {
                r2: k.col_as_slice_mut(j),
                psi: None,
                scale: self.scale,
            });
        }
        k
    }

    /// Diagonal `k(a_i, a_i)`: the scale, for a stationary kernel.
    pub fn diag(&self, a: MatRef<'_, f64>) -> Vec<f64> {
        vec![self.scale; a.nrows()]
    }

    /// Reverse mode: given $\bar K$ (same shape as `eval.k`), the gradients to `a`, `b`,
    /// the lengthscales and the scale. With $G = \bar K \circ s\psi$ and row/column sums
    /// $g^r, g^c$, everything is a GEMM:
    /// $\bar a = -(\operatorname{diag}(g^r) a - G b) / \ell^2$,
    /// $\bar b = (G^\top a - \operatorname{diag}(g^c) b) / \ell^2$,
    /// $\bar\ell_d = (\sum_i g^r_i a_{id}^2 - 2\sum_i a_{id}(Gb)_{id} + \sum_j g^c_j b_{jd}^2) / \ell_d^3$.
    pub fn backward(
        &self,
        a: MatRef<'_, f64>,
        b: MatRef<'_, f64>,
        eval: &KernelEval,
        k_bar: MatRef<'_, f64>,
    ) -> KernelGrad {
        let mut g = Mat::new();
        self.backward_impl(a, b, Some(&eval.k), &eval.psi, k_bar, &mut g)
    }

    /// [`Self::backward`] without the gradient to `b` (left `0 × D`) and without the
    /// scale's (left 0: it is $\sum ar K \circ K / s$, which a caller holding
    /// $K = L W$ gets as $\sum ar W \circ W / s$ without keeping `K`). For `K_ZX`,
    /// whose `b` is the data; that GEMM was a tenth of the kernel's backward. `scratch`
    /// is overwritten (its storage is reused when it has the shape of `k_bar`).
    pub fn backward_first(
        &self,
        a: MatRef<'_, f64>,
        b: MatRef<'_, f64>,
        psi: &Mat<f64>,
        k_bar: MatRef<'_, f64>,
        scratch: &mut Mat<f64>,
    ) -> KernelGrad {
        self.backward_impl(a, b, None, psi, k_bar, scratch)
    }

    fn backward_impl(
        &self,
        a: MatRef<'_, f64>,
        b: MatRef<'_, f64>,
        k: Option<&Mat<f64>>,
        psi: &Mat<f64>,
        k_bar: MatRef<'_, f64>,
        g: &mut Mat<f64>,
    ) -> KernelGrad {
        let (n, m, d) = (a.nrows(), b.nrows(), self.dim());
        let s = self.scale;
        // With `k` given: the full backward pass (also to `b` and the scale).
        let want_b = k.is_some();
        // Every entry of G is written below before it is read.
        ensure_shape(g, n, m);
        let mut scale_bar = 0.0;
        let mut gr = vec![0.0; n];
        let mut gc = vec![0.0; m];
        let mut kb_buf = vec![0.0; n];
        for j in 0..m {
            let kb: &[f64] = match k_bar.col(j).try_as_col_major() {
                Some(c) => c.as_slice(),
                None => {
                    kb_buf.iter_mut().enumerate().for_each(|(i, v)| *v = k_bar[(i, j)]);
                    &kb_buf
                }
            };
            let pc = psi.col_as_slice(j);
            let gcol = g.col_as_slice_mut(j);
            for ((gi, &kbi), &pi) in gcol.iter_mut().zip(kb).zip(pc) {
                *gi = kbi * s * pi;
            }
            for (r, &gi) in gr.iter_mut().zip(gcol.iter()) {
                *r += gi;
            }
            gc[j] = sum(gcol);
            if let Some(k) = k {
                scale_bar += dot(kb, k.col_as_slice(j));
            }
        }
        let scale_bar = if s != 0.0 { scale_bar / s } else { 0.0 };
        let mut gb = Mat::<f64>::zeros(n, d);
        gemm(&mut gb, false, g.as_ref(), b, 1.0);
        let mut gta = Mat::<f64>::zeros(if want_b { m } else { 0 }, d);
        if want_b {
            gemm(&mut gta, false, g.transpose(), a, 1.0);
        }
        let mut a_bar = Mat::<f64>::zeros(n, d);
        let mut b_bar = Mat::<f64>::zeros(if want_b { m } else { 0 }, d);
        let mut ls_bar = vec![0.0; d];
        for k in 0..d {
            let l = self.lengthscale[k];
            let il2 = 1.0 / (l * l);
            let mut acc = 0.0;
            for i in 0..n {
                let aik = a[(i, k)];
                a_bar[(i, k)] = -(gr[i] * aik - gb[(i, k)]) * il2;
                acc += gr[i] * aik * aik - 2.0 * aik * gb[(i, k)];
            }
            for j in 0..m {
                let bjk = b[(j, k)];
                if want_b {
                    b_bar[(j, k)] = (gta[(j, k)] - gc[j] * bjk) * il2;
                }
                acc += gc[j] * bjk * bjk;
            }
            ls_bar[k] = acc * il2 / l;
        }
        KernelGrad {
            a: a_bar,
            b: b_bar,
            lengthscale: ls_bar,
            scale: scale_bar,
        }
    }
}

/// Give `m` the shape `nrows × ncols`, keeping its storage (and stale contents) when it
/// already has it; callers overwrite every entry.
pub(crate) fn ensure_shape(m: &mut Mat<f64>, nrows: usize, ncols: usize) {
    if m.nrows() != nrows || m.ncols() != ncols {
        *m = Mat::zeros(nrows, ncols);
    }
}

/// Turns squared distances into kernel values (and optionally $\psi$) in place. Runs
/// under pulp's runtime ISA dispatch so the loop, with the crate's branch-free `exp`, is
/// vectorized for the CPU at hand (AVX-512/AVX2, both with FMA) instead of calling libm
/// per element. (On a CPU without FMA pulp runs the scalar path, where `mul_add` is a
/// correct but slow libm call.)
struct Fill<'a> {
    r2: &'a mut [f64],
    psi: Option<&'a mut [f64]>,
    scale: f64,
}

impl pulp::WithSimd for Fill<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _simd: S) {
        let s = self.scale;
        match self.psi {
            Some(psi) => {
                for (kv, pv) in self.r2.iter_mut().zip(psi.iter_mut()) {
                    let r = kv.sqrt();
                    let e = crate::vexp::exp_fused(-SQRT5 * r);
                    let t = SQRT5.mul_add(r, 1.0);
                    *pv = (5.0 / 3.0) * t * e;
                    *kv = s * ((5.0 / 3.0) * r).mul_add(r, t) * e;
                }
            }
            None => {
                for kv in self.r2.iter_mut() {
                    let r = kv.sqrt();
                    let t = SQRT5.mul_add(r, 1.0);
                    *kv = s * ((5.0 / 3.0) * r).mul_add(r, t) * crate::vexp::exp_fused(-SQRT5 * r);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn setup(seed: u64) -> (Matern52, Mat<f64>, Mat<f64>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let d = 4;
        let k = Matern52 {
            scale: 1.3,
            lengthscale: (0..d).map(|_| 0.5 + rng.random::<f64>()).collect(),
        };
        let a = Mat::<f64>::from_fn(7, d, |_, _| rng.random::<f64>() * 2.0 - 1.0);
        let b = Mat::<f64>::from_fn(5, d, |_, _| rng.random::<f64>() * 2.0 - 1.0);
        (k, a, b)
    }

    fn direct(k: &Matern52, x: &[f64], y: &[f64]) -> f64 {
        let r = x
            .iter()
            .zip(y)
            .zip(&k.lengthscale)
            .map(|((a, b), l)| ((a - b) / l).powi(2))
            .sum::<f64>()
            .sqrt();
        k.scale * (1.0 + SQRT5 * r + 5.0 / 3.0 * r * r) * (-SQRT5 * r).exp()
    }

    #[test]
    fn matrix_matches_the_pointwise_formula_and_is_symmetric_psd() {
        let (k, a, b) = setup(1);
        let kab = k.matrix(a.as_ref(), b.as_ref(), false).k;
        for i in 0..a.nrows() {
            for j in 0..b.nrows() {
                let x: Vec<f64> = (0..4).map(|c| a[(i, c)]).collect();
                let y: Vec<f64> = (0..4).map(|c| b[(j, c)]).collect();
                assert!((kab[(i, j)] - direct(&k, &x, &y)).abs() < 1e-13);
            }
        }
        // `same`: only the lower triangle is evaluated, then mirrored (k and ψ).
        let ev = k.matrix(a.as_ref(), a.as_ref(), true);
        let psi_full = k.matrix(a.as_ref(), a.as_ref().to_owned().as_ref(), false).psi;
        let kaa = ev.k;
        let diag = k.diag(a.as_ref());
        for i in 0..a.nrows() {
            assert_eq!(kaa[(i, i)], diag[i]);
            for j in 0..a.nrows() {
                assert_eq!(kaa[(i, j)], kaa[(j, i)]);
                assert_eq!(ev.psi[(i, j)], ev.psi[(j, i)]);
                let x: Vec<f64> = (0..4).map(|c| a[(i, c)]).collect();
                let y: Vec<f64> = (0..4).map(|c| a[(j, c)]).collect();
                assert!((kaa[(i, j)] - direct(&k, &x, &y)).abs() < 1e-13);
                assert!((ev.psi[(i, j)] - psi_full[(i, j)]).abs() < 1e-12);
            }
        }
        assert!(crate::linalg::cholesky_jittered(kaa.as_ref(), 0.0, 0.0).is_ok());
    }

    #[test]
    fn backward_matches_finite_differences() {
        let (k, a, b) = setup(2);
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let w = Mat::<f64>::from_fn(a.nrows(), b.nrows(), |_, _| rng.random::<f64>() - 0.5);
        let f = |k: &Matern52, a: &Mat<f64>, b: &Mat<f64>| -> f64 {
            let m = k.matrix(a.as_ref(), b.as_ref(), false).k;
            (0..a.nrows())
                .map(|i| (0..b.nrows()).map(|j| w[(i, j)] * m[(i, j)]).sum::<f64>())
                .sum()
        };
        let ev = k.matrix(a.as_ref(), b.as_ref(), false);
        let g = k.backward(a.as_ref(), b.as_ref(), &ev, w.as_ref());
        let h = 1e-6;
        let close = |fd: f64, an: f64| (fd - an).abs() < 1e-7 * (1.0 + fd.abs());
        for i in 0..a.nrows() {
            for c in 0..4 {
                let (mut ap, mut am) = (a.clone(), a.clone());
                ap[(i, c)] += h;
                am[(i, c)] -= h;
                assert!(close((f(&k, &ap, &b) - f(&k, &am, &b)) / (2.0 * h), g.a[(i, c)]));
            }
        }
        for j in 0..b.nrows() {
            for c in 0..4 {
                let (mut bp, mut bm) = (b.clone(), b.clone());
                bp[(j, c)] += h;
                bm[(j, c)] -= h;
                assert!(close((f(&k, &a, &bp) - f(&k, &a, &bm)) / (2.0 * h), g.b[(j, c)]));
            }
        }
        for c in 0..4 {
            let (mut kp, mut km) = (k.clone(), k.clone());
            kp.lengthscale[c] += h;
            km.lengthscale[c] -= h;
            assert!(close((f(&kp, &a, &b) - f(&km, &a, &b)) / (2.0 * h), g.lengthscale[c]));
        }
        let (mut kp, mut km) = (k.clone(), k.clone());
        kp.scale += h;
        km.scale -= h;
        assert!(close((f(&kp, &a, &b) - f(&km, &a, &b)) / (2.0 * h), g.scale));
    }
}
