//! Imagined steps: a prediction turned into next states and rewards under a rule.

use faer::{Mat, MatRef};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::HotGpModel;
use crate::sampling::{draw, draw_partial, hucrl_random_search_partial, partial_rule, Rule};
use crate::{ModelError, PartialPrediction, Prediction};

/// How a rollout turns a prediction into a transition.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RolloutRule {
    /// One of the rules of [`crate::sampling::Rule`].
    Draw(Rule),
    /// The reference code's H-UCRL random-search approximation (bugs fixed).
    HucrlSearch {
        /// Perturbation scale β.
        beta: f64,
        /// Candidates besides the mean.
        num_samples: usize,
        /// Clip of each perturbation (raw state-change units).
        clip: f64,
    },
}

/// Result of a rollout step.
#[derive(Clone, Debug)]
pub struct Rollout {
    /// `n × d` next states.
    pub next_states: Mat<f64>,
    /// `n` rewards.
    pub rewards: Vec<f64>,
    /// The predictive distribution used (raw units), if asked for.
    pub prediction: Option<Prediction>,
}

impl HotGpModel {
    /// One imagined step from each row of `states` under `actions`.
    pub fn rollout(
        &self,
        states: MatRef<'_, f64>,
        actions: MatRef<'_, f64>,
        rule: &RolloutRule,
        eta: Option<&[f64]>,
        seed: u64,
        return_prediction: bool,
    ) -> Result<Rollout, ModelError> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let d = self.dims.state;
        // Candidates of the random search are scored by the reward mean alone.
        let reward_at = |deltas: &[f64]| -> Result<Vec<f64>, ModelError> {
            let s2 = Mat::<f64>::from_fn(states.nrows(), d, |i, j| states[(i, j)] + deltas[i * d + j]);
            let p = self.predict_partial(s2.as_ref(), actions, seed.wrapping_add(2), false)?;
            Ok((0..p.n).map(|i| p.mean[i * p.t + d]).collect())
        };
        // Only what the rule reads is computed: the full n × T × T covariance for the
        // rules with a per-point factorization (and when the caller wants it back), the
        // variances and reward column for the optimistic rules, the mean for `mean`.
        let partial = match rule {
            _ if return_prediction => None,
            RolloutRule::Draw(r) => partial_rule(r),
            RolloutRule::HucrlSearch { .. } => Some(true),
        };
        let (mut y, pred) = match partial {
            Some(with_cov) => {
                let part = self.predict_partial(states, actions, seed.wrapping_add(1), with_cov)?;
                let y = match rule {
                    RolloutRule::Draw(r) => draw_partial(r, &part, &mut rng)?,
                    RolloutRule::HucrlSearch {
                        beta,
                        num_samples,
                        clip,
                    } => hucrl_random_search_partial(&part, *beta, *num_samples, *clip, reward_at, &mut rng)?,
                };
                (y, None)
            }
            None => {
                let pred = self.predict(states, actions, seed.wrapping_add(1))?;
                let y = match rule {
                    RolloutRule::Draw(r) => draw(r, &pred, eta, &mut rng)?,
                    RolloutRule::HucrlSearch {
                        beta,
                        num_samples,
                        clip,
                    } => hucrl_random_search_partial(
                        &PartialPrediction::from_full(&pred),
                        *beta,
                        *num_samples,
                        *clip,
                        reward_at,
                        &mut rng,
                    )?,
                };
                (y, Some(pred))
            }
        };
        let (n, t) = (states.nrows(), self.dims.output());
        if let Some(norm) = &self.norm {
            // Draws put ~1e-9 of noise on a constant output: make it exact.
            for (j, _) in norm.constant_outputs.iter().enumerate().filter(|(_, c)| **c) {
                for yi in y.chunks_exact_mut(t) {
                    yi[j] = norm.target.mean[j];
                }
            }
        }
        let next_states = Mat::from_fn(n, d, |i, j| states[(i, j)] + y[i * t + j]);
        let rewards = (0..n).map(|i| y[i * t + d]).collect();
        Ok(Rollout {
            next_states,
            rewards,
            prediction: if return_prediction { pred } else { None },
        })
    }
}
