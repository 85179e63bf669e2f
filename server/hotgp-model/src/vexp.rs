//! A branch-free `exp` that the compiler vectorizes (glibc's scalar `exp` was the largest
//! non-GEMM cost of a training step, in SiLU).

/// `log₂ e`.
const LOG2E: f64 = std::f64::consts::LOG2_E;
/// `1.5 · 2⁵²`: adding it rounds to an integer held in the low mantissa bits.
const MAGIC: f64 = 6_755_399_441_055_744.0;

/// `exp(x)` to about 1 ulp for `−708 ≤ x ≤ 709`; `0` below (flushing what would be
/// subnormal results), `+∞` above (the true value there is ≥ 8.2e307), NaN for NaN.
///
/// Cody–Waite reduction `x = k ln 2 + r`, `|r| ≤ ln 2 / 2`, a degree-12 Taylor polynomial
/// (truncation error < 3e-16) evaluated by Estrin's scheme, and `2ᵏ` built from the
/// exponent bits.
#[inline(always)]
pub(crate) fn exp(x: f64) -> f64 {
    exp_with(x, |a, b, c| a * b + c)
}

/// [`exp`] with fused multiply-adds. Only for code compiled with the `fma` target
/// feature (inside a `pulp` dispatch): elsewhere `mul_add` is a libm call. Rust never
/// contracts `a * b + c` by itself, and the separate multiplies and adds were half the
/// instructions of the Matérn kernel's fill.
#[inline(always)]
pub(crate) fn exp_fused(x: f64) -> f64 {
    exp_with(x, f64::mul_add)
}

#[inline(always)]
fn exp_with(x: f64, madd: impl Fn(f64, f64, f64) -> f64) -> f64 {
    let ln2_hi = f64::from_bits(0x3fe6_2e42_fee0_0000);
    let ln2_lo = f64::from_bits(0x3dea_39ef_3579_3c76);
    let xc = x.clamp(-708.0, 709.0);
    let t = madd(xc, LOG2E, MAGIC);
    let k = t - MAGIC;
    let k_bits = t.to_bits().wrapping_sub(MAGIC.to_bits());
    let r = madd(-k, ln2_lo, madd(-k, ln2_hi, xc));
    // Estrin's scheme: the same polynomial as a depth-4 tree instead of a 12-deep
    // Horner chain, so the vectorized loops that call this are not latency-bound.
    const C: [f64; 13] = [
        1.0,
        1.0,
        0.5,
        1.0 / 6.0,
        1.0 / 24.0,
        1.0 / 120.0,
        1.0 / 720.0,
        1.0 / 5_040.0,
        1.0 / 40_320.0,
        1.0 / 362_880.0,
        1.0 / 3_628_800.0,
        1.0 / 39_916_800.0,
        1.0 / 479_001_600.0,
    ];
    let r2 = r * r;
    let r4 = r2 * r2;
    let r8 = r4 * r4;
    let q0 = madd(C[1], r, C[0]);
    let q1 = madd(C[3], r, C[2]);
    let q2 = madd(C[5], r, C[4]);
    let q3 = madd(C[7], r, C[6]);
    let q4 = madd(C[9], r, C[8]);
    let q5 = madd(C[11], r, C[10]);
    let s0 = madd(q1, r2, q0);
    let s1 = madd(q3, r2, q2);
    let s2 = madd(q5, r2, q4);
    let p = madd(madd(C[12], r4, s2), r8, madd(s1, r4, s0));
    let y = p * f64::from_bits(k_bits.wrapping_add(1023) << 52);
    if x > 709.0 {
        f64::INFINITY
    } else if x < -708.0 {
        0.0
    } else {
        y
    }
}

#[cfg(test)]
mod tests {
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn matches_libm_exp() {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let mut worst: f64 = 0.0;
        for i in 0..200_000 {
            let x: f64 = if i % 2 == 0 {
                rng.random_range(-708.0..709.0)
            } else {
                rng.random_range(-20.0..20.0)
            };
            let b = x.exp();
            for a in [super::exp(x), super::exp_fused(x)] {
                worst = worst.max((a - b).abs() / b);
            }
        }
        assert!(worst < 5e-16, "worst relative error {worst:e}");
        assert_eq!(super::exp(0.0), 1.0);
        assert_eq!(super::exp(-800.0), 0.0);
        assert_eq!(super::exp(f64::NEG_INFINITY), 0.0);
        assert_eq!(super::exp(800.0), f64::INFINITY);
        assert_eq!(super::exp(f64::INFINITY), f64::INFINITY);
        assert!(super::exp(f64::NAN).is_nan());
        assert_eq!(super::exp_fused(-800.0), 0.0);
        assert_eq!(super::exp_fused(800.0), f64::INFINITY);
        assert!(super::exp_fused(f64::NAN).is_nan());
    }
}
