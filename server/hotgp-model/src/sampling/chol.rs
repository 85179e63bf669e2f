//! Small dense Cholesky factorizations and triangular products for per-point `T × T`
//! blocks (no allocation). Hand-written rather than nalgebra's: as fast at the main
//! tasks' sizes, and a failure names its pivot (`docs/model.md`, "Per-point algebra").

/// Relative jitters tried after a plain factorization fails (times the mean diagonal).
const JITTERS: [f64; 4] = [1e-12, 1e-10, 1e-8, 1e-6];

/// In-place lower Cholesky of the row-major `k × k` matrix in `a` (only the lower triangle
/// is read; the strict upper triangle is zeroed). On failure returns the failing pivot.
fn cholesky_in_place(a: &mut [f64], k: usize) -> Result<(), usize> {
    for j in 0..k {
        let mut d = a[j * k + j];
        for p in 0..j {
            d -= a[j * k + p] * a[j * k + p];
        }
        // `!(d > 0)` also catches NaN.
        if !(d > 0.0 && d.is_finite()) {
            return Err(j);
        }
        let d = d.sqrt();
        a[j * k + j] = d;
        for i in j + 1..k {
            let mut s = a[i * k + j];
            for p in 0..j {
                s -= a[i * k + p] * a[j * k + p];
            }
            a[i * k + j] = s / d;
        }
        for i in 0..j {
            a[i * k + j] = 0.0;
        }
    }
    Ok(())
}

/// Cholesky factor `L` (row-major `k × k`, lower) of the symmetric matrix `src` (read
/// through `get(i, j)` for `i ≥ j`), written into `out`. If the plain factorization fails,
/// retries with `jitter · mean(diag) · I` for growing jitters.
///
/// On final failure returns `(pivot, largest absolute jitter tried)`.
pub fn cholesky_jittered(k: usize, get: impl Fn(usize, usize) -> f64, out: &mut [f64]) -> Result<(), (usize, f64)> {
    debug_assert!(out.len() >= k * k);
    let fill = |out: &mut [f64], jitter: f64| {
        for i in 0..k {
            for j in 0..=i {
                out[i * k + j] = get(i, j);
            }
            out[i * k + i] += jitter;
        }
    };
    fill(out, 0.0);
    let first = match cholesky_in_place(out, k) {
        Ok(()) => return Ok(()),
        Err(p) => p,
    };
    let mean_diag = (0..k).map(|i| get(i, i)).sum::<f64>() / k.max(1) as f64;
    let scale = if mean_diag > 0.0 && mean_diag.is_finite() {
        mean_diag
    } else {
        1.0
    };
    let mut last = (first, 0.0);
    for rel in JITTERS {
        let jitter = rel * scale;
        fill(out, jitter);
        match cholesky_in_place(out, k) {
            Ok(()) => return Ok(()),
            Err(p) => last = (p, jitter),
        }
    }
    Err(last)
}

/// `x ← L⁻¹ x` for lower-triangular row-major `L` (`k × k`).
pub fn forward_solve(l: &[f64], k: usize, x: &mut [f64]) {
    for i in 0..k {
        let mut s = x[i];
        for p in 0..i {
            s -= l[i * k + p] * x[p];
        }
        x[i] = s / l[i * k + i];
    }
}

/// `y += L x` for lower-triangular row-major `L` (`k × k`).
pub fn add_lower_times(l: &[f64], k: usize, x: &[f64], y: &mut [f64]) {
    for a in 0..k {
        let row = &l[a * k..a * k + a + 1];
        y[a] += row.iter().zip(x).map(|(l, x)| l * x).sum::<f64>();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn factors_and_solves() {
        let a = [4.0, 2.0, 0.4, 2.0, 5.0, 1.0, 0.4, 1.0, 3.0];
        let mut l = [0.0; 9];
        cholesky_jittered(3, |i, j| a[i * 3 + j], &mut l).expect("SPD");
        for i in 0..3 {
            for j in 0..3 {
                let llt: f64 = (0..3).map(|p| l[i * 3 + p] * l[j * 3 + p]).sum();
                assert!((llt - a[i * 3 + j]).abs() < 1e-14);
            }
        }
        let mut x = [1.0, 2.0, 3.0];
        forward_solve(&l, 3, &mut x);
        for i in 0..3 {
            let lx: f64 = (0..3).map(|p| l[i * 3 + p] * x[p]).sum();
            assert!((lx - [1.0, 2.0, 3.0][i]).abs() < 1e-14);
        }
    }

    #[test]
    fn jitter_rescues_semidefinite_and_fails_on_indefinite() {
        // Rank one: needs jitter.
        let a = [1.0, 1.0, 1.0, 1.0];
        let mut l = [0.0; 4];
        assert!(cholesky_jittered(2, |i, j| a[i * 2 + j], &mut l).is_ok());
        // Indefinite beyond any jitter.
        let b = [1.0, 2.0, 2.0, 1.0];
        let err = cholesky_jittered(2, |i, j| b[i * 2 + j], &mut l);
        assert_eq!(err, Err((1, 1e-6)));
    }
}
