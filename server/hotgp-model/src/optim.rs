//! Adam (Kingma & Ba, 2015) over a flat parameter vector, as in PyTorch: bias-corrected
//! moments, `eps` added to the root of the second moment, no weight decay.

use serde::{Deserialize, Serialize};

/// Adam state; it persists across fits so warm starts keep their moments.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Adam {
    /// Learning rate.
    pub lr: f64,
    /// First-moment decay.
    pub beta1: f64,
    /// Second-moment decay.
    pub beta2: f64,
    /// Denominator guard.
    pub eps: f64,
    /// Steps taken.
    pub step: u64,
    m: Vec<f64>,
    v: Vec<f64>,
}

impl Adam {
    /// Fresh state for `n` parameters.
    pub fn new(n: usize, lr: f64) -> Self {
        Self {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            step: 0,
            m: vec![0.0; n],
            v: vec![0.0; n],
        }
    }

    /// Number of parameters this state is for.
    pub fn len(&self) -> usize {
        self.m.len()
    }

    /// Whether it tracks no parameters.
    pub fn is_empty(&self) -> bool {
        self.m.is_empty()
    }

    /// One descent step on `params` along the loss gradient `grad`.
    pub fn step(&mut self, params: &mut [f64], grad: &[f64]) {
        assert_eq!(params.len(), self.m.len(), "Adam state size");
        assert_eq!(grad.len(), self.m.len(), "gradient size");
        self.step += 1;
        let b1t = 1.0 - self.beta1.powi(self.step as i32);
        let b2t = 1.0 - self.beta2.powi(self.step as i32);
        let step_size = self.lr / b1t;
        for i in 0..params.len() {
            let g = grad[i];
            self.m[i] = self.beta1 * self.m[i] + (1.0 - self.beta1) * g;
            self.v[i] = self.beta2 * self.v[i] + (1.0 - self.beta2) * g * g;
            let denom = (self.v[i] / b2t).sqrt() + self.eps;
            params[i] -= step_size * self.m[i] / denom;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn minimizes_a_quadratic_and_matches_a_hand_computed_first_step() {
        let mut p = vec![3.0, -2.0];
        let mut adam = Adam::new(2, 0.1);
        // First step of Adam moves each coordinate by lr·sign(g) (bias correction).
        adam.step(&mut p, &[6.0, -4.0]);
        assert!((p[0] - 2.9).abs() < 1e-9 && (p[1] + 1.9).abs() < 1e-9);
        for _ in 0..2000 {
            let g = [2.0 * p[0], 2.0 * p[1]];
            adam.step(&mut p, &g);
        }
        assert!(p[0].abs() < 1e-3 && p[1].abs() < 1e-3, "{p:?}");
    }
}
