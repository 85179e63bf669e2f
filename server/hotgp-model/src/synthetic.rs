//! A synthetic task with known reward–state coupling, for tests, the demo and benchmarks.
//!
//! States `s ∈ [−1, 1]^d`, actions `a ∈ [−1, 1]^m`;
//! `s'_j = s_j + 0.3 sin(s_j + a_{j mod m}) + σ_s ε_j` and the reward is a known linear
//! function of the **next** state, `r = w·s' + σ_r ε`. Given `(s, a)`, the state change and
//! the reward residuals are therefore correlated with
//! `corr(Δs_j, r) = w_j σ_s / sqrt(|w|² σ_s² + σ_r²)`, which is what HOT-GP's optimism
//! rides on.

use faer::Mat;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use crate::normalize::Transitions;

/// The task's constants.
#[derive(Clone, Debug, PartialEq)]
pub struct LinearRewardTask {
    /// Reward weights on the next state (length d).
    pub w: Vec<f64>,
    /// Action dimension m.
    pub action_dim: usize,
    /// Noise std of each next-state component.
    pub state_noise: f64,
    /// Noise std of the reward.
    pub reward_noise: f64,
}

impl LinearRewardTask {
    /// d = 3, m = 1, `w = [1, −0.5, 0]`, σ_s = 0.1, σ_r = 0.05.
    pub fn small() -> Self {
        Self {
            w: vec![1.0, -0.5, 0.0],
            action_dim: 1,
            state_noise: 0.1,
            reward_noise: 0.05,
        }
    }

    /// State dimension d.
    pub fn state_dim(&self) -> usize {
        self.w.len()
    }

    /// The true correlation between the change of state `j` and the reward given `(s, a)`.
    pub fn true_corr(&self, j: usize) -> f64 {
        let wn: f64 = self.w.iter().map(|w| w * w).sum();
        let sr = (wn * self.state_noise.powi(2) + self.reward_noise.powi(2)).sqrt();
        self.w[j] * self.state_noise / sr
    }

    /// `n` transitions from uniformly random states and actions.
    pub fn sample(&self, n: usize, seed: u64) -> Transitions {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (d, m) = (self.state_dim(), self.action_dim);
        let states = Mat::<f64>::from_fn(n, d, |_, _| 2.0 * rng.random::<f64>() - 1.0);
        let actions = Mat::<f64>::from_fn(n, m, |_, _| 2.0 * rng.random::<f64>() - 1.0);
        let mut next = Mat::<f64>::zeros(n, d);
        let mut rewards = vec![0.0; n];
        for i in 0..n {
            for j in 0..d {
                let e: f64 = rng.sample(StandardNormal);
                next[(i, j)] =
                    states[(i, j)] + 0.3 * (states[(i, j)] + actions[(i, j % m)]).sin() + self.state_noise * e;
            }
            let e: f64 = rng.sample(StandardNormal);
            rewards[i] = (0..d).map(|j| self.w[j] * next[(i, j)]).sum::<f64>() + self.reward_noise * e;
        }
        Transitions {
            states,
            actions,
            next_states: next,
            rewards,
        }
    }
}
