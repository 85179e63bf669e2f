//! The standard normal truncated to a percentile band `[Φ⁻¹(q_lo), Φ⁻¹(q_hi)]`.
//!
//! Sampling is by inverse CDF. The target probability `q_lo + u (q_hi − q_lo)` is formed on
//! whichever side of ½ it lies: below ½ as a CDF value and above ½ as a survival value
//! `(1 − q_hi) + (1 − u)(q_hi − q_lo)` handed to [`normal::isf`]. So a band deep in the upper
//! tail (`q_lo = 0.999999`, `q_hi = 1`) keeps full relative precision and never produces an
//! infinite or NaN draw.

use rand::Rng;

use super::normal;
use crate::ModelError;

/// `2⁻⁵²`.
const TWO_POW_M52: f64 = 1.0 / 4_503_599_627_370_496.0;

/// A uniform draw from the open interval `(0, 1)`: `(k + ½)·2⁻⁵²` for a uniform 52-bit `k`,
/// so `u ∈ [2⁻⁵³, 1 − 2⁻⁵³]` and `1 − u` is exact. Consumes one `u64` from `rng`.
///
/// [`TruncStdNormal::sample`] is exactly `ppf(open_uniform(rng))`.
pub fn open_uniform(rng: &mut impl Rng) -> f64 {
    let k = rng.random::<u64>() >> 12;
    // k < 2^52, so k + 0.5 has at most 53 significant bits: exact.
    (k as f64 + 0.5) * TWO_POW_M52
}

/// `N(0, 1)` conditioned on `α ≤ z ≤ β` with `α = Φ⁻¹(q_lo)`, `β = Φ⁻¹(q_hi)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TruncStdNormal {
    q_lo: f64,
    q_hi: f64,
    /// `1 − q_hi`; exact whenever it is used (only when `q_hi > ½`).
    s_hi: f64,
    /// `Z = q_hi − q_lo = Φ(β) − Φ(α)`.
    mass: f64,
    alpha: f64,
    beta: f64,
}

impl TruncStdNormal {
    /// The band between percentiles `q_lo ∈ [0, 1)` and `q_hi ∈ (q_lo, 1]`.
    /// `q_lo = 0` gives `α = −∞`, `q_hi = 1` gives `β = +∞`.
    ///
    /// # Errors
    /// [`ModelError::InvalidParameter`] if either is NaN, outside `[0, 1]`, or `q_lo ≥ q_hi`.
    pub fn from_percentiles(q_lo: f64, q_hi: f64) -> Result<Self, ModelError> {
        let bad = |name: &'static str, reason: String| ModelError::InvalidParameter { name, reason };
        if !(0.0..1.0).contains(&q_lo) {
            return Err(bad("q_lo", format!("must be in [0, 1), got {q_lo}")));
        }
        if !(0.0..=1.0).contains(&q_hi) || q_hi <= 0.0 {
            return Err(bad("q_hi", format!("must be in (0, 1], got {q_hi}")));
        }
        if q_lo >= q_hi {
            return Err(bad("q_hi", format!("must exceed q_lo = {q_lo}, got {q_hi}")));
        }
        Ok(Self {
            q_lo,
            q_hi,
            s_hi: 1.0 - q_hi,
            mass: q_hi - q_lo,
            alpha: normal::ppf(q_lo),
            beta: normal::ppf(q_hi),
        })
    }

    /// Lower bound `α = Φ⁻¹(q_lo)` (`−∞` when `q_lo = 0`).
    pub fn lo(&self) -> f64 {
        self.alpha
    }

    /// Upper bound `β = Φ⁻¹(q_hi)` (`+∞` when `q_hi = 1`).
    pub fn hi(&self) -> f64 {
        self.beta
    }

    /// The lower percentile `q_lo`.
    pub fn q_lo(&self) -> f64 {
        self.q_lo
    }

    /// The upper percentile `q_hi`.
    pub fn q_hi(&self) -> f64 {
        self.q_hi
    }

    /// The normalizer `Z = Φ(β) − Φ(α) = q_hi − q_lo`.
    pub fn mass(&self) -> f64 {
        self.mass
    }

    /// Quantile function: the `z` with `P(Z ≤ z) = u`, for `u ∈ [0, 1]`
    /// (`u = 0 → α`, `u = 1 → β`).
    ///
    /// # Errors
    /// [`ModelError::InvalidParameter`] if `u` is NaN or outside `[0, 1]`.
    pub fn ppf(&self, u: f64) -> Result<f64, ModelError> {
        if !(0.0..=1.0).contains(&u) {
            return Err(ModelError::InvalidParameter {
                name: "probability",
                reason: format!("must be in [0, 1], got {u}"),
            });
        }
        Ok(self.quantile(u))
    }

    /// One draw, `ppf(open_uniform(rng))`: always finite and within `[α, β]`.
    pub fn sample(&self, rng: &mut impl Rng) -> f64 {
        self.quantile(open_uniform(rng))
    }

    /// Mean `(φ(α) − φ(β)) / Z`.
    pub fn mean(&self) -> f64 {
        (normal::pdf(self.alpha) - normal::pdf(self.beta)) / self.mass
    }

    /// Variance `1 + (α φ(α) − β φ(β)) / Z − mean²`.
    ///
    /// With one bound infinite this is evaluated as `1 − m (m − α)` (or `1 − m (m − β)`),
    /// which keeps ~`1e-13` relative accuracy out to `α ≈ 8`; for a very narrow band with
    /// both bounds finite the general form loses digits to cancellation.
    pub fn var(&self) -> f64 {
        let m = self.mean();
        match (self.alpha.is_finite(), self.beta.is_finite()) {
            (true, false) => 1.0 - m * (m - self.alpha),
            (false, true) => 1.0 - m * (m - self.beta),
            (false, false) => 1.0,
            (true, true) => {
                let t = self.alpha * normal::pdf(self.alpha) - self.beta * normal::pdf(self.beta);
                1.0 + t / self.mass - m * m
            }
        }
    }

    /// `ppf` without validation; `u ∈ [0, 1]`.
    fn quantile(&self, u: f64) -> f64 {
        if u <= 0.0 {
            return self.alpha;
        }
        if u >= 1.0 {
            return self.beta;
        }
        let lower = self.q_lo + u * self.mass;
        let z = if lower <= 0.5 {
            normal::ppf(lower.max(f64::MIN_POSITIVE))
        } else {
            // Here q_hi > ½, so s_hi = 1 − q_hi is exact; 1 − u is exact for u ≥ ½ and
            // carries relative error ≤ 2⁻⁵³ otherwise (it is then > ½).
            let upper = self.s_hi + (1.0 - u) * self.mass;
            normal::isf(upper.max(f64::MIN_POSITIVE))
        };
        // The rational approximations are monotone only up to rounding: stay in the band.
        z.clamp(self.alpha, self.beta)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn draws_stay_in_band_and_finite() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let q_los = [0.0, 0.1, 0.5, 0.9, 0.99, 0.999, 0.999999];
        for &q_lo in &q_los {
            for &q_hi in &[1.0, 0.9999999, 0.9999999999999999] {
                if q_lo >= q_hi {
                    continue;
                }
                let tn = TruncStdNormal::from_percentiles(q_lo, q_hi).expect("valid band");
                let n = 20_000;
                let mut sum = 0.0;
                for _ in 0..n {
                    let z = tn.sample(&mut rng);
                    assert!(z.is_finite(), "non-finite draw for ({q_lo}, {q_hi})");
                    assert!(z >= tn.lo() && z <= tn.hi(), "{z} outside band ({q_lo}, {q_hi})");
                    sum += z;
                }
                // Sample mean within 5 standard errors of the analytic mean.
                let se = (tn.var() / f64::from(n)).sqrt();
                let mean = sum / f64::from(n);
                assert!(
                    (mean - tn.mean()).abs() < 5.0 * se,
                    "({q_lo}, {q_hi}): sample mean {mean} vs {} (se {se})",
                    tn.mean()
                );
                // The extreme uniforms the sampler can produce give finite values.
                for u in [TWO_POW_M52 * 0.5, 1.0 - TWO_POW_M52 * 0.5] {
                    let z = tn.quantile(u);
                    assert!(z.is_finite() && z >= tn.lo() && z <= tn.hi(), "u = {u}: {z}");
                }
            }
        }
    }

    #[test]
    fn bands_inside_the_lower_half() {
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        for (q_lo, q_hi) in [(0.0, 1e-12), (0.0, 0.3), (0.3, 0.9), (1e-300, 1e-200)] {
            let tn = TruncStdNormal::from_percentiles(q_lo, q_hi).expect("valid band");
            for _ in 0..5000 {
                let z = tn.sample(&mut rng);
                assert!(z.is_finite() && z >= tn.lo() && z <= tn.hi());
            }
        }
    }

    #[test]
    fn ppf_matches_untruncated_quantile_formula() {
        // In the bulk the band ppf is Φ⁻¹(q_lo + u (q_hi − q_lo)) (no cancellation there).
        let tn = TruncStdNormal::from_percentiles(0.3, 0.9).expect("valid band");
        for i in 0..=100 {
            let u = f64::from(i) / 100.0;
            let want = normal::ppf(0.3 + u * 0.6);
            let got = tn.ppf(u).expect("valid u");
            assert!((got - want).abs() <= 1e-14 * want.abs().max(1.0), "u = {u}");
        }
        // Upper tail: survival form, checked against Φc round trip.
        let tn = TruncStdNormal::from_percentiles(0.999999, 1.0).expect("valid band");
        for i in 1..100 {
            let u = f64::from(i) / 100.0;
            let z = tn.ppf(u).expect("valid u");
            let s = normal::sf(z);
            let want = (1.0 - u) * 1e-6;
            assert!((s - want).abs() <= 1e-9 * want, "u = {u}: Φc(z) = {s}, want {want}");
        }
        assert_eq!(tn.ppf(1.0), Ok(f64::INFINITY));
        assert_eq!(tn.ppf(0.0), Ok(tn.lo()));
    }

    #[test]
    fn known_moments() {
        // scipy.stats.truncnorm(ndtri(q), inf).mean() / .var(), scipy 1.17.
        let cases = [
            (0.1, 0.19499814659165204, 0.7120755427829935),
            (0.5, 0.7978845608028654, 0.3633802276324186),
            (0.999, 3.367090077063996, 0.06779494685740495),
        ];
        for (q, mean, var) in cases {
            let tn = TruncStdNormal::from_percentiles(q, 1.0).expect("valid band");
            assert!((tn.mean() - mean).abs() <= 1e-13 * mean, "mean at {q}: {}", tn.mean());
            assert!((tn.var() - var).abs() <= 1e-12 * var, "var at {q}: {}", tn.var());
        }
        let full = TruncStdNormal::from_percentiles(0.0, 1.0).expect("valid band");
        assert_eq!(full.mean(), 0.0);
        assert_eq!(full.var(), 1.0);
    }

    #[test]
    fn invalid_percentiles() {
        let cases = [
            (f64::NAN, 1.0),
            (0.1, f64::NAN),
            (-0.1, 1.0),
            (1.0, 1.0),
            (0.5, 0.5),
            (0.6, 0.5),
            (0.1, 1.5),
            (0.0, 0.0),
            (f64::NEG_INFINITY, 1.0),
        ];
        for (q_lo, q_hi) in cases {
            let r = TruncStdNormal::from_percentiles(q_lo, q_hi);
            assert!(
                matches!(r, Err(ModelError::InvalidParameter { .. })),
                "({q_lo}, {q_hi}) gave {r:?}"
            );
        }
        let tn = TruncStdNormal::from_percentiles(0.1, 1.0).expect("valid band");
        for u in [f64::NAN, -1e-9, 1.0 + 1e-9] {
            assert!(matches!(tn.ppf(u), Err(ModelError::InvalidParameter { .. })));
        }
    }

    #[test]
    fn same_seed_same_draws() {
        let tn = TruncStdNormal::from_percentiles(0.2, 1.0).expect("valid band");
        let draw = |seed| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            (0..100).map(|_| tn.sample(&mut rng)).collect::<Vec<_>>()
        };
        assert_eq!(draw(3), draw(3));
        assert_ne!(draw(3), draw(4));
    }
}
