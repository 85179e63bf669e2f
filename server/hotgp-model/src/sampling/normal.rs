//! The standard normal distribution: density, CDF, survival function and quantiles.
//!
//! The CDF and survival function go through `erfc` (from `libm`), so both keep full
//! relative accuracy in their own tail: use [`sf`] rather than `1 − cdf` for upper tails
//! and [`isf`] rather than `ppf(1 − q)`.

use std::f64::consts::FRAC_1_SQRT_2;

/// `1 / sqrt(2π)`.
const FRAC_1_SQRT_2PI: f64 = 0.398_942_280_401_432_7;

/// Density `φ(x) = exp(−x²/2) / sqrt(2π)`; `0` at `±∞`.
///
/// `x²` is split as `h² + (x − h)(x + h)` with `h` = `|x|` truncated to 1/16 (so `h²` is
/// exact), as in Cody's erfc: this keeps a few-ulp relative accuracy in the tails, where a
/// rounded `x²` would cost `x²/2` ulps.
pub fn pdf(x: f64) -> f64 {
    let ax = x.abs();
    if ax.is_infinite() {
        return 0.0;
    }
    let h = (ax * 16.0).trunc() / 16.0;
    let del = (ax - h) * (ax + h);
    FRAC_1_SQRT_2PI * (-0.5 * h * h).exp() * (-0.5 * del).exp()
}

/// CDF `Φ(x) = erfc(−x/√2) / 2`, accurate relative to its value in the lower tail.
pub fn cdf(x: f64) -> f64 {
    0.5 * libm::erfc(-x * FRAC_1_SQRT_2)
}

/// Survival function `Φc(x) = 1 − Φ(x) = erfc(x/√2) / 2`, accurate in the upper tail.
pub fn sf(x: f64) -> f64 {
    0.5 * libm::erfc(x * FRAC_1_SQRT_2)
}

/// Quantile `Φ⁻¹(p)`.
///
/// Wichura's algorithm AS 241 (`PPND16`, Applied Statistics 37(3), 477–484, 1988):
/// three rational approximations of degree 7/7, in `p − ½` near the centre and in
/// `sqrt(−ln min(p, 1 − p))` in the tails; relative accuracy about `1e-16` down to
/// `p = 1e-300` (and below, gracefully). `p = 0 → −∞`, `p = 1 → +∞`, `p` outside
/// `[0, 1]` or NaN → NaN.
///
/// Near `p = 1` the input itself carries only absolute precision `~1e-16`; for upper-tail
/// quantiles pass the survival probability to [`isf`] instead.
pub fn ppf(p: f64) -> f64 {
    if p.is_nan() || !(0.0..=1.0).contains(&p) {
        return f64::NAN;
    }
    if p == 0.0 {
        return f64::NEG_INFINITY;
    }
    if p == 1.0 {
        return f64::INFINITY;
    }
    let q = p - 0.5;
    if q.abs() <= 0.425 {
        let r = 0.180625 - q * q;
        return q * central(r);
    }
    // Tail: r = min(p, 1 − p); 1 − p is exact here (p > 0.5, Sterbenz).
    let r = if q < 0.0 { p } else { 1.0 - p };
    let v = tail(r);
    if q < 0.0 {
        -v
    } else {
        v
    }
}

/// Inverse survival function `Φc⁻¹(q) = −Φ⁻¹(q)`: the `x` with `P(X > x) = q`, with full
/// relative accuracy for small `q`.
pub fn isf(q: f64) -> f64 {
    -ppf(q)
}

// The published 20-digit coefficients are kept verbatim (they round to the same f64s).
/// AS 241 central region, `|p − ½| ≤ 0.425`, argument `r = 0.180625 − (p − ½)²`.
#[allow(clippy::excessive_precision)]
fn central(r: f64) -> f64 {
    const A: [f64; 8] = [
        3.387_132_872_796_366_608_0,
        1.331_416_678_917_843_774_5e2,
        1.971_590_950_306_551_442_7e3,
        1.373_169_376_550_946_112_5e4,
        4.592_195_393_154_987_145_7e4,
        6.726_577_092_700_870_085_3e4,
        3.343_057_558_358_812_810_5e4,
        2.509_080_928_730_122_672_7e3,
    ];
    const B: [f64; 8] = [
        1.0,
        4.231_333_070_160_091_125_2e1,
        6.871_870_074_920_579_083_0e2,
        5.394_196_021_424_751_107_7e3,
        2.121_379_430_158_659_586_7e4,
        3.930_789_580_009_271_061_0e4,
        2.872_908_573_572_194_267_4e4,
        5.226_495_278_852_854_561_0e3,
    ];
    horner(&A, r) / horner(&B, r)
}

// Published coefficients kept verbatim, as above.
/// AS 241 tails for `r = min(p, 1 − p) ∈ (0, 0.075)`: returns `|Φ⁻¹(p)|`.
#[allow(clippy::excessive_precision)]
fn tail(r: f64) -> f64 {
    const C: [f64; 8] = [
        1.423_437_110_749_683_577_34,
        4.630_337_846_156_545_295_90,
        5.769_497_221_460_691_405_50,
        3.647_848_324_763_204_605_04,
        1.270_458_252_452_368_382_58,
        2.417_807_251_774_506_117_70e-1,
        2.272_384_498_926_918_458_33e-2,
        7.745_450_142_783_414_076_40e-4,
    ];
    const D: [f64; 8] = [
        1.0,
        2.053_191_626_637_758_821_87,
        1.676_384_830_183_803_849_40,
        6.897_673_349_851_000_045_50e-1,
        1.481_039_764_274_800_745_90e-1,
        1.519_866_656_361_645_719_66e-2,
        5.475_938_084_995_344_946_00e-4,
        1.050_750_071_644_416_843_24e-9,
    ];
    const E: [f64; 8] = [
        6.657_904_643_501_103_777_20,
        5.463_784_911_164_114_369_90,
        1.784_826_539_917_291_335_80,
        2.965_605_718_285_048_912_30e-1,
        2.653_218_952_657_612_309_30e-2,
        1.242_660_947_388_078_438_60e-3,
        2.711_555_568_743_487_578_15e-5,
        2.010_334_399_292_288_132_65e-7,
    ];
    const F: [f64; 8] = [
        1.0,
        5.998_322_065_558_879_376_90e-1,
        1.369_298_809_227_358_053_10e-1,
        1.487_536_129_085_061_485_25e-2,
        7.868_691_311_456_132_591_00e-4,
        1.846_318_317_510_054_681_80e-5,
        1.421_511_758_316_445_888_70e-7,
        2.044_263_103_389_939_785_64e-15,
    ];
    let s = (-r.ln()).sqrt();
    if s <= 5.0 {
        let s = s - 1.6;
        horner(&C, s) / horner(&D, s)
    } else {
        let s = s - 5.0;
        horner(&E, s) / horner(&F, s)
    }
}

/// `c[0] + c[1] x + … + c[7] x⁷`.
fn horner(c: &[f64; 8], x: f64) -> f64 {
    c.iter().rev().fold(0.0, |acc, &ci| acc * x + ci)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64, rel: f64) -> bool {
        (a - b).abs() <= rel * b.abs().max(f64::MIN_POSITIVE)
    }

    #[test]
    fn known_values() {
        // Sanity values printed by scipy 1.17 (scipy.special.ndtri / ndtr, scipy.stats.norm);
        // the full oracle comparison is tests/test_truncnorm_scipy.py.
        let ppf_cases = [
            (0.975, 1.959963984540054),
            (0.1, -1.2815515655446004),
            (1e-10, -6.361340902404056),
            (1e-100, -21.273453560965322),
            (1e-300, -37.0470962993612),
        ];
        for (p, want) in ppf_cases {
            assert!(close(ppf(p), want, 1e-15), "ppf({p}) = {} want {want}", ppf(p));
            assert!(close(isf(p), -want, 1e-15), "isf({p})");
        }
        assert_eq!(ppf(0.5), 0.0);
        assert!(close(cdf(-1.0), 0.15865525393145707, 1e-15));
        assert!(close(cdf(-10.0), 7.61985302416047e-24, 1e-14));
        assert!(close(cdf(-37.0), 5.7255712225239266e-300, 1e-13));
        assert!(close(sf(10.0), 7.61985302416047e-24, 1e-14));
        assert!(close(sf(30.0), 4.906713927147908e-198, 1e-13));
        assert!(close(pdf(1.5), 0.12951759566589174, 1e-15));
        assert_eq!(pdf(f64::INFINITY), 0.0);
        assert_eq!(pdf(f64::NEG_INFINITY), 0.0);
        assert!(pdf(f64::NAN).is_nan());
        // Tail densities from mpmath at 30 digits (mpmath.npdf).
        assert!(close(pdf(30.0), 1.4736461348785475e-196, 2e-15));
        assert!(close(pdf(8.25), 6.627137455968752e-16, 2e-15));
        assert!(close(pdf(-8.25), pdf(8.25), 0.0));
    }

    #[test]
    fn edge_inputs() {
        assert_eq!(ppf(0.0), f64::NEG_INFINITY);
        assert_eq!(ppf(1.0), f64::INFINITY);
        assert!(ppf(-0.1).is_nan());
        assert!(ppf(1.1).is_nan());
        assert!(ppf(f64::NAN).is_nan());
        // Far below the designed range it stays finite and monotone.
        assert!(ppf(f64::MIN_POSITIVE).is_finite());
        assert!(ppf(5e-324).is_finite());
        assert!(ppf(5e-324) < ppf(f64::MIN_POSITIVE));
        assert_eq!(cdf(f64::NEG_INFINITY), 0.0);
        assert_eq!(cdf(f64::INFINITY), 1.0);
        assert_eq!(sf(f64::INFINITY), 0.0);
    }

    #[test]
    fn round_trip_including_tails() {
        // Lower half through Φ, upper half through Φc (each keeps its tail's precision).
        // Conditioning: a relative error ε in the probability moves x by ε·p/φ(x) ≈ ε/|x|.
        let mut worst: f64 = 0.0;
        let mut x = -37.5;
        while x <= 37.5 {
            let back = if x <= 0.0 { ppf(cdf(x)) } else { isf(sf(x)) };
            let err = (back - x).abs() / x.abs().max(1.0);
            worst = worst.max(err);
            assert!(err < 1e-14, "round trip at x = {x}: got {back}");
            x += 0.0625 + 1e-3;
        }
        // And probabilities on a log grid from 1e-300 to 0.5 and towards 1.
        for k in 0..=300 {
            let p = 10f64.powi(-k);
            if p < 1e-300 {
                continue;
            }
            let x = ppf(p);
            let back = cdf(x);
            assert!(close(back, p, 1e-13 * (1.0 + x * x)), "Φ(Φ⁻¹({p})) = {back}");
            let up = sf(isf(p));
            assert!(close(up, p, 1e-13 * (1.0 + x * x)), "Φc(Φc⁻¹({p})) = {up}");
        }
        for i in 1..1000 {
            let p = f64::from(i) / 1000.0;
            let x = ppf(p);
            let back = if x <= 0.0 { cdf(x) } else { 1.0 - sf(x) };
            assert!((back - p).abs() < 4e-16, "Φ(Φ⁻¹({p})) = {back}");
        }
        eprintln!("worst round-trip error {worst:e}");
    }

    #[test]
    fn monotone_and_symmetric() {
        let mut prev = f64::NEG_INFINITY;
        for i in 1..10_000 {
            let p = f64::from(i) / 10_000.0;
            let x = ppf(p);
            assert!(x > prev, "not increasing at {p}");
            prev = x;
            // 1 − p is rounded (absolute 1.1e-16), which moves the quantile by ~1e-16/φ(x).
            let mirrored = ppf(1.0 - p);
            let tol = 1e-15 * x.abs().max(1.0) + 2.3e-16 / pdf(x);
            assert!((x + mirrored).abs() <= tol, "asymmetric at {p}");
        }
    }
}
