//! The covariance-free paths: `predict_partial` agrees with the entries of the full
//! `predict`, and a rollout under a rule that needs no per-point factorization (computed
//! without the `n × T × T` covariance) agrees with the same rollout computed through it.

use hotgp_model::model::{Dims, HotGpModel, ModelConfig, ModelKind, RolloutRule};
use hotgp_model::normalize::Transitions;
use hotgp_model::sampling::{RewardScale, Rule};
use hotgp_model::synthetic::LinearRewardTask;

fn small(kind: ModelKind) -> ModelConfig {
    let mut c = ModelConfig {
        kind,
        seed: 3,
        gp_subsample: 200,
        ..ModelConfig::default()
    };
    c.mlp.hidden = 32;
    c.mlp.layers = 2;
    c.mlp.max_epochs = 30;
    c.gp.num_inducing = 20;
    c.gp.max_epochs = 30;
    c.ensemble.members = 3;
    c.ensemble.elites = 2;
    c.ensemble.mlp.hidden = 16;
    c.ensemble.mlp.layers = 2;
    c.ensemble.mlp.max_epochs = 20;
    c
}

/// A fitted model and held-out inputs; with `constant_state` the last state component
/// never changes (a pinned output, outside the GP).
fn fitted(kind: ModelKind, constant_state: bool) -> (HotGpModel, Transitions) {
    let task = LinearRewardTask::small();
    let mut train = task.sample(600, 1);
    let test = task.sample(300, 2);
    if constant_state {
        let d = train.states.ncols();
        for i in 0..train.states.nrows() {
            train.next_states[(i, d - 1)] = train.states[(i, d - 1)];
        }
    }
    let dims = Dims {
        state: task.state_dim(),
        action: task.action_dim,
    };
    let mut model = HotGpModel::new(dims, small(kind)).unwrap();
    model.fit(&train).unwrap();
    (model, test)
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-9 * (1.0 + a.abs().max(b.abs()))
}

#[test]
fn partial_prediction_matches_the_full_one() {
    for kind in [ModelKind::Gp, ModelKind::Ensemble] {
        for constant_state in [false, true] {
            let (model, test) = fitted(kind, constant_state);
            let (s, a) = (test.states.as_ref(), test.actions.as_ref());
            let full = model.predict(s, a, 11).unwrap();
            let part = model.predict_partial(s, a, 11, true).unwrap();
            let mean_only = model.predict_partial(s, a, 11, false).unwrap();
            assert!(mean_only.var.is_empty() && mean_only.reward_cov.is_empty());
            let t = full.t;
            for i in 0..full.n {
                let c = full.cov_of(i);
                for j in 0..t {
                    let what = format!("{kind:?} constant {constant_state}, point {i}, output {j}");
                    assert!(close(part.mean[i * t + j], full.mean[i * t + j]), "mean {what}");
                    assert_eq!(mean_only.mean[i * t + j], part.mean[i * t + j], "mean-only {what}");
                    assert!(close(part.var[i * t + j], c[j * t + j]), "var {what}");
                    assert!(
                        close(part.reward_cov[i * t + j], c[j * t + t - 1]),
                        "reward cov {what}: {} vs {}",
                        part.reward_cov[i * t + j],
                        c[j * t + t - 1]
                    );
                }
            }
        }
    }
}

#[test]
fn rollouts_without_the_covariance_match_the_full_path() {
    let rules = [
        RolloutRule::Draw(Rule::Mean),
        RolloutRule::Draw(Rule::HotGp {
            q_lo: 0.3,
            q_hi: 0.9,
            sample_state: false,
            reward_scale: RewardScale::StdDev,
        }),
        RolloutRule::Draw(Rule::OptimisticIndependent {
            q_lo: 0.5,
            q_hi: 1.0,
            reward_scale: RewardScale::Variance,
        }),
        RolloutRule::HucrlSearch {
            beta: 0.5,
            num_samples: 4,
            clip: f64::INFINITY,
        },
    ];
    for kind in [ModelKind::Gp, ModelKind::Ensemble] {
        let (model, test) = fitted(kind, true);
        let (s, a) = (test.states.as_ref(), test.actions.as_ref());
        for rule in &rules {
            // return_prediction forces the full covariance; without it the rule's own
            // (partial) path runs. Same seed: the same draws.
            let cheap = model.rollout(s, a, rule, None, 5, false).unwrap();
            let full = model.rollout(s, a, rule, None, 5, true).unwrap();
            assert!(cheap.prediction.is_none() && full.prediction.is_some());
            for (x, y) in cheap.rewards.iter().zip(&full.rewards) {
                assert!(close(*x, *y), "{kind:?} {rule:?}: reward {x} vs {y}");
            }
            for i in 0..cheap.next_states.nrows() {
                for j in 0..cheap.next_states.ncols() {
                    let (x, y) = (cheap.next_states[(i, j)], full.next_states[(i, j)]);
                    assert!(close(x, y), "{kind:?} {rule:?}: next state ({i},{j}) {x} vs {y}");
                }
            }
        }
    }
}
