//! Small dense helpers over faer: a Cholesky with adaptive jitter, and the reverse-mode
//! rule through it.

use faer::linalg::triangular_solve as ts;
use faer::{Accum, Mat, MatRef, Par};

use crate::ModelError;

/// Result of [`cholesky_jittered`]: the lower factor and the jitter that was needed.
pub struct Cholesky {
    /// Lower-triangular `L` with `A + jitter·I = L Lᵀ` (upper part is zero).
    pub l: Mat<f64>,
    /// The diagonal jitter actually added (≥ the requested base).
    pub jitter: f64,
}

/// Factor `A + jitter·I`, starting at `base_jitter` and multiplying it by 10 up to
/// `max_jitter` until the factorization succeeds (GPyTorch's `psd_safe_cholesky` policy;
/// the jitter used is reported so a fit report can show it).
pub fn cholesky_jittered(a: MatRef<'_, f64>, base_jitter: f64, max_jitter: f64) -> Result<Cholesky, ModelError> {
    let n = a.nrows();
    let mut jitter = base_jitter;
    let mut last_index = 0;
    loop {
        let mut m = a.to_owned();
        for i in 0..n {
            m[(i, i)] += jitter;
        }
        match cholesky_seq(&mut m) {
            Ok(()) => {
                if m.col_iter().all(|c| c.iter().all(|v| v.is_finite())) {
                    return Ok(Cholesky { l: m, jitter });
                }
            }
            Err(index) => last_index = index,
        }
        if jitter >= max_jitter {
            return Err(ModelError::NotPositiveDefinite {
                index: last_index,
                jitter_tried: jitter,
            });
        }
        jitter = if jitter <= 0.0 { 1e-10 } else { jitter * 10.0 };
    }
}

/// In-place sequential Cholesky (lower factor; upper part zeroed). Sequential on purpose:
/// faer's default global parallelism would split these ~100×100 factorizations across
/// rayon tasks, which costs far more than it saves and fights our per-latent threads.
fn cholesky_seq(m: &mut Mat<f64>) -> Result<(), usize> {
    use faer::dyn_stack::{MemBuffer, MemStack};
    use faer::linalg::cholesky::llt::factor as llt;
    let n = m.nrows();
    let mut mem = MemBuffer::new(llt::cholesky_in_place_scratch::<f64>(n, Par::Seq, Default::default()));
    let result = llt::cholesky_in_place(
        m.as_mut(),
        Default::default(),
        Par::Seq,
        MemStack::new(&mut mem),
        Default::default(),
    )
    .map_err(|llt::LltError::NonPositivePivot { index }| index);
    clear_upper_registers();
    result?;
    for j in 0..n {
        for i in 0..j {
            m[(i, j)] = 0.0;
        }
    }
    Ok(())
}

/// Clears the upper halves of the vector registers (`vzeroupper`) on x86-64 with AVX.
///
/// The AVX-512 GEMM kernels (faer's and the `gemm` crate's) return with the upper
/// register state dirty; on this machine every later SSE-encoded instruction of the same
/// thread then pays a transition penalty, which made glibc's scalar `exp` (candle's
/// `exp`, `silu`, …) about 50× slower (630 ns instead of 12 ns per value). Call it after
/// a GEMM on the thread that ran it.
#[inline]
pub fn clear_upper_registers() {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx") {
        // SAFETY: the AVX feature, the only requirement of `vzeroupper`, was detected.
        unsafe { std::arch::x86_64::_mm256_zeroupper() }
    }
}

/// Solve `L X = B` in place (`L` lower triangular).
pub fn solve_lower(l: MatRef<'_, f64>, b: &mut Mat<f64>) {
    ts::solve_lower_triangular_in_place(l, b.as_mut(), Par::Seq);
    clear_upper_registers();
}

/// Solve `Lᵀ X = B` in place (`L` lower triangular).
pub fn solve_lower_transpose(l: MatRef<'_, f64>, b: &mut Mat<f64>) {
    ts::solve_upper_triangular_in_place(l.transpose(), b.as_mut(), Par::Seq);
    clear_upper_registers();
}

/// `dst = alpha·a·b` (or `dst += ...` with `add`), sequential: callers parallelize over
/// latents instead, which suits these ~100×100 blocks better than splitting one GEMM.
pub fn gemm(dst: &mut Mat<f64>, add: bool, a: MatRef<'_, f64>, b: MatRef<'_, f64>, alpha: f64) {
    let acc = if add { Accum::Add } else { Accum::Replace };
    faer::linalg::matmul::matmul(dst.as_mut(), acc, a, b, alpha, Par::Seq);
    clear_upper_registers();
}

/// `dst = alpha · a · b` for a product the caller knows to be symmetric (`W D Wᵀ`): only
/// the lower triangle is computed (faer's triangular-output matmul, ~25% faster than the
/// full GEMM at 100 × 256 × 100), then mirrored to the upper, so `dst` is exactly
/// symmetric.
pub fn gemm_symmetric(dst: &mut Mat<f64>, a: MatRef<'_, f64>, b: MatRef<'_, f64>, alpha: f64) {
    use faer::linalg::matmul::triangular::{matmul, BlockStructure};
    matmul(
        dst.as_mut(),
        BlockStructure::TriangularLower,
        Accum::Replace,
        a,
        BlockStructure::Rectangular,
        b,
        BlockStructure::Rectangular,
        alpha,
        Par::Seq,
    );
    clear_upper_registers();
    for j in 0..dst.ncols() {
        for i in j + 1..dst.nrows() {
            dst[(j, i)] = dst[(i, j)];
        }
    }
}

/// `Σ aᵢ bᵢ` with eight independent partial sums: a plain fold is one serial chain of
/// dependent adds (the compiler may not reorder float sums), ~4 cycles per element; this
/// vectorizes and pipelines. (Per-column dot products of `W` were a fifth of a latent's
/// forward pass.)
#[inline]
pub fn dot(a: &[f64], b: &[f64]) -> f64 {
    debug_assert_eq!(a.len(), b.len());
    let mut acc = [0.0f64; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f64 = ca.remainder().iter().zip(cb.remainder()).map(|(x, y)| x * y).sum();
    for (x, y) in ca.zip(cb) {
        for k in 0..8 {
            acc[k] += x[k] * y[k];
        }
    }
    acc.iter().sum::<f64>() + tail
}

/// `Σ aᵢ` with eight independent partial sums (see [`dot`]).
#[inline]
pub fn sum(a: &[f64]) -> f64 {
    let mut acc = [0.0f64; 8];
    let ca = a.chunks_exact(8);
    let tail: f64 = ca.remainder().iter().sum();
    for x in ca {
        for k in 0..8 {
            acc[k] += x[k];
        }
    }
    acc.iter().sum::<f64>() + tail
}

/// Reverse mode through `L = chol(A)`.
///
/// Given $\bar L$ (only its lower triangle is read), returns the symmetric $\bar A$ with
/// $\bar A = \tfrac12 (S + S^\top)$, $S = L^{-\top}\, \Phi(L^\top \bar L)\, L^{-1}$, where
/// $\Phi$ keeps the lower triangle and halves the diagonal (Murray, 2016, "Differentiation
/// of the Cholesky decomposition", eq. 10). Cost: two triangular solves and one
/// triangular product, $O(n^3)$.
pub fn cholesky_backward(l: MatRef<'_, f64>, l_bar: MatRef<'_, f64>) -> Mat<f64> {
    let n = l.nrows();
    let mut lbar = Mat::<f64>::zeros(n, n);
    for j in 0..n {
        for i in j..n {
            lbar[(i, j)] = l_bar[(i, j)];
        }
    }
    let mut p = Mat::<f64>::zeros(n, n);
    gemm(&mut p, false, l.transpose(), lbar.as_ref(), 1.0);
    cholesky_backward_from_product(l, &mut p);
    p
}

/// [`cholesky_backward`] given $P = L^\top \bar L$ instead of $\bar L$ (only the lower
/// triangle of `p` is read); $\bar A$ replaces `p`.
///
/// $\bar L$ may be given whole, upper part included: $L^\top$ is upper triangular, so the
/// strictly upper part of $\bar L$ contributes nothing to the lower triangle of
/// $L^\top \bar L$. A caller that knows $L^\top \bar L$ in closed form skips the product.
pub fn cholesky_backward_from_product(l: MatRef<'_, f64>, p: &mut Mat<f64>) {
    let n = l.nrows();
    for j in 0..n {
        p[(j, j)] *= 0.5;
        for i in 0..j {
            p[(i, j)] = 0.0;
        }
    }
    // S = L^{-T} P L^{-1}: solve Lᵀ X = P, then S = X L^{-1} ⇔ Sᵀ = L^{-T} Xᵀ.
    solve_lower_transpose(l, p);
    for j in 0..n {
        for i in j + 1..n {
            let (a, b) = (p[(i, j)], p[(j, i)]);
            p[(i, j)] = b;
            p[(j, i)] = a;
        }
    }
    solve_lower_transpose(l, p);
    for j in 0..n {
        for i in j + 1..n {
            let v = 0.5 * (p[(i, j)] + p[(j, i)]);
            p[(i, j)] = v;
            p[(j, i)] = v;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// The lower-triangle product mirrored matches the full GEMM (entries summed in
    /// the same order up to blocking) and is exactly symmetric.
    #[test]
    fn gemm_symmetric_matches_the_full_product() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let (m, b) = (37, 90);
        let w = Mat::<f64>::from_fn(m, b, |_, _| rng.random::<f64>() - 0.5);
        let wd = Mat::<f64>::from_fn(m, b, |i, j| w[(i, j)] * (1.0 + j as f64 / b as f64));
        let mut full = Mat::<f64>::zeros(m, m);
        gemm(&mut full, false, wd.as_ref(), w.transpose(), 0.7);
        let mut sym = Mat::<f64>::from_fn(m, m, |_, _| f64::NAN);
        gemm_symmetric(&mut sym, wd.as_ref(), w.transpose(), 0.7);
        for j in 0..m {
            for i in 0..m {
                assert!((sym[(i, j)] - full[(i, j)]).abs() < 1e-12, "({i},{j})");
                assert_eq!(sym[(i, j)], sym[(j, i)]);
            }
        }
    }

    fn random_spd(n: usize, rng: &mut ChaCha8Rng) -> Mat<f64> {
        let b = Mat::<f64>::from_fn(n, n, |_, _| rng.random::<f64>() - 0.5);
        let mut a = Mat::<f64>::zeros(n, n);
        gemm(&mut a, false, b.as_ref(), b.transpose(), 1.0);
        for i in 0..n {
            a[(i, i)] += 0.5;
        }
        a
    }

    #[test]
    fn cholesky_backward_matches_finite_differences() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let n = 6;
        let a = random_spd(n, &mut rng);
        // f(A) = Σ W ∘ chol(A) for a random lower W.
        let w = Mat::<f64>::from_fn(n, n, |i, j| if i >= j { rng.random::<f64>() - 0.5 } else { 0.0 });
        let f = |a: &Mat<f64>| -> f64 {
            let l = cholesky_jittered(a.as_ref(), 0.0, 0.0).unwrap().l;
            (0..n)
                .flat_map(|i| (0..n).map(move |j| (i, j)))
                .map(|(i, j)| w[(i, j)] * l[(i, j)])
                .sum()
        };
        let l = cholesky_jittered(a.as_ref(), 0.0, 0.0).unwrap().l;
        let g = cholesky_backward(l.as_ref(), w.as_ref());
        let h = 1e-6;
        for i in 0..n {
            for j in 0..=i {
                // Perturb the symmetric pair together: d f / d a_ij (i≠j) = 2 Ā_ij.
                let mut ap = a.clone();
                let mut am = a.clone();
                ap[(i, j)] += h;
                am[(i, j)] -= h;
                if i != j {
                    ap[(j, i)] += h;
                    am[(j, i)] -= h;
                }
                let fd = (f(&ap) - f(&am)) / (2.0 * h);
                let an = if i == j { g[(i, i)] } else { 2.0 * g[(i, j)] };
                assert!((fd - an).abs() < 1e-7 * (1.0 + fd.abs()), "({i},{j}) fd {fd} an {an}");
            }
        }
    }

    /// The ELBO passes `Lᵀ L̄` for a full `L̄` (upper part nonzero); the result must
    /// equal the backward pass of the lower part alone (checked by finite differences
    /// above).
    #[test]
    fn cholesky_backward_from_product_ignores_the_upper_part_of_l_bar() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let n = 7;
        let a = random_spd(n, &mut rng);
        let l = cholesky_jittered(a.as_ref(), 0.0, 0.0).unwrap().l;
        let full = Mat::<f64>::from_fn(n, n, |_, _| rng.random::<f64>() - 0.5);
        let expect = cholesky_backward(l.as_ref(), full.as_ref());
        let mut p = Mat::<f64>::zeros(n, n);
        gemm(&mut p, false, l.transpose(), full.as_ref(), 1.0);
        cholesky_backward_from_product(l.as_ref(), &mut p);
        let scale = expect
            .col_iter()
            .flat_map(|c| c.iter().map(|v| v.abs()).collect::<Vec<_>>())
            .fold(0.0, f64::max);
        for j in 0..n {
            for i in 0..n {
                assert!((p[(i, j)] - expect[(i, j)]).abs() <= 1e-12 * scale, "({i},{j})");
            }
        }
    }

    #[test]
    fn jitter_rescues_a_singular_matrix_and_is_reported() {
        let n = 4;
        let a = Mat::<f64>::from_fn(n, n, |_, _| 1.0); // rank one
        let c = cholesky_jittered(a.as_ref(), 1e-10, 1e-2).unwrap();
        assert!(c.jitter >= 1e-10);
        let neg = Mat::<f64>::from_fn(n, n, |i, j| if i == j { -1.0 } else { 0.0 });
        let err = cholesky_jittered(neg.as_ref(), 1e-8, 1e-4).err();
        assert!(matches!(err, Some(ModelError::NotPositiveDefinite { .. })));
    }
}
