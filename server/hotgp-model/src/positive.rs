//! The one transform for positive parameters.
//!
//! A positive quantity `θ` is stored as an unconstrained `raw` value and mapped by
//! $\theta = \text{floor} + \operatorname{softplus}(\text{raw})$,
//! $\operatorname{softplus}(x) = \ln(1 + e^x)$, as GPyTorch's `Positive()` constraint does.
//! Its derivative is the logistic sigmoid, so chain rules read
//! $\partial L/\partial \text{raw} = \partial L/\partial\theta \cdot \sigma(\text{raw})$.

/// `softplus(x) = ln(1 + e^x)`, stable for large |x|.
#[inline]
pub fn softplus(x: f64) -> f64 {
    if x > 30.0 {
        x
    } else if x < -30.0 {
        x.exp()
    } else {
        x.exp().ln_1p()
    }
}

/// Inverse of [`softplus`] for `y > 0`: `ln(e^y − 1)`.
#[inline]
pub fn inv_softplus(y: f64) -> f64 {
    if y > 30.0 {
        y
    } else {
        y.exp_m1().ln()
    }
}

/// Logistic sigmoid, the derivative of [`softplus`].
#[inline]
pub fn sigmoid(x: f64) -> f64 {
    if x >= 0.0 {
        1.0 / (1.0 + (-x).exp())
    } else {
        let e = x.exp();
        e / (1.0 + e)
    }
}

/// A positivity constraint with a floor: `value = floor + softplus(raw)`.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Positive {
    /// Smallest value the parameter can take (noise floors keep covariances PD).
    pub floor: f64,
}

impl Positive {
    /// A constraint with the given floor.
    pub const fn new(floor: f64) -> Self {
        Self { floor }
    }

    /// Constrained value of `raw`.
    #[inline]
    pub fn value(&self, raw: f64) -> f64 {
        self.floor + softplus(raw)
    }

    /// Raw value whose constrained value is `value` (clamped just above the floor).
    #[inline]
    pub fn raw(&self, value: f64) -> f64 {
        inv_softplus((value - self.floor).max(1e-12))
    }

    /// `d value / d raw`.
    #[inline]
    pub fn grad(&self, raw: f64) -> f64 {
        sigmoid(raw)
    }
}

/// A log transform for positive parameters: `value = exp(raw)`.
///
/// For kernel lengthscales and scales. Adam moves each raw coordinate by about `lr` per
/// step, so under softplus (≈ identity above 1) a lengthscale that has to grow from its
/// initial √D ≈ 4 to ≈ 15 (Reacher-v5, HalfCheetah-v5) needs over a thousand steps at
/// lr 0.01; in log space that is a move of ≈ 1.3, and every step is a relative change.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LogPositive;

impl LogPositive {
    /// Constrained value of `raw` (clamped away from 0 and ∞ so kernels stay finite).
    #[inline]
    pub fn value(&self, raw: f64) -> f64 {
        raw.clamp(-700.0, 700.0).exp()
    }

    /// Raw value whose constrained value is `value` (> 0; tiny values are clamped).
    #[inline]
    pub fn raw(&self, value: f64) -> f64 {
        value.max(1e-300).ln()
    }

    /// `d value / d raw`.
    #[inline]
    pub fn grad(&self, raw: f64) -> f64 {
        self.value(raw)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn log_positive_round_trips_and_derivative_matches_finite_difference() {
        let p = LogPositive;
        for &v in &[1e-3, 0.1, 1.0, 7.0, 45.0] {
            let r = p.raw(v);
            assert!((p.value(r) - v).abs() <= 1e-12 * v, "v={v}");
            let h = 1e-6;
            let fd = (p.value(r + h) - p.value(r - h)) / (2.0 * h);
            assert!((fd - p.grad(r)).abs() < 1e-7 * v.max(1.0), "v={v}");
        }
    }

    #[test]
    fn raw_round_trips_and_derivative_matches_finite_difference() {
        let p = Positive::new(1e-4);
        for &v in &[1e-3, 0.1, 0.693, 1.0, 7.0, 45.0] {
            let r = p.raw(v);
            assert!((p.value(r) - v).abs() <= 1e-12 * v.max(1.0), "v={v}");
            let h = 1e-6;
            let fd = (p.value(r + h) - p.value(r - h)) / (2.0 * h);
            assert!((fd - p.grad(r)).abs() < 1e-8, "v={v}");
        }
        assert!(softplus(-800.0) >= 0.0 && softplus(800.0).is_finite());
    }
}
