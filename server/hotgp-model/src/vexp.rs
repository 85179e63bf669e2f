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
/// (truncation error < 3e-16), and `2ᵏ` built from the exponent bits.
#[inline(always)]
pub(crate) fn exp(x: f64) -> f64 {
    let ln2_hi = f64::from_bits(0x3fe6_2e42_fee0_0000);
    let ln2_lo = f64::from_bits(0x3dea_39ef_3579_3c76);
    let xc = x.clamp(-708.0, 709.0);
    let t = xc * LOG2E + MAGIC;
    let k = t - MAGIC;
    let k_bits = t.to_bits().wrapping_sub(MAGIC.to_bits());
    let r = (xc - k * ln2_hi) - k * ln2_lo;
    let mut p = 1.0 / 479_001_600.0;
    for c in [
        1.0 / 39_916_800.0,
        1.0 / 3_628_800.0,
        1.0 / 362_880.0,
        1.0 / 40_320.0,
        1.0 / 5_040.0,
        1.0 / 720.0,
        1.0 / 120.0,
        1.0 / 24.0,
        1.0 / 6.0,
        0.5,
        1.0,
        1.0,
    ] {
        p = p * r + c;
    }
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
            let x = if i % 2 == 0 {
                rng.random_range(-708.0..709.0)
            } else {
                rng.random_range(-20.0..20.0)
            };
            let (a, b) = (super::exp(x), x.exp());
            worst = worst.max((a - b).abs() / b);
        }
        assert!(worst < 5e-16, "worst relative error {worst:e}");
        assert_eq!(super::exp(0.0), 1.0);
        assert_eq!(super::exp(-800.0), 0.0);
        assert_eq!(super::exp(f64::NEG_INFINITY), 0.0);
        assert_eq!(super::exp(800.0), f64::INFINITY);
        assert_eq!(super::exp(f64::INFINITY), f64::INFINITY);
        assert!(super::exp(f64::NAN).is_nan());
    }
}
