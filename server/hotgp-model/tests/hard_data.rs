//! Property tests of fitting and predicting on hard data: duplicated inputs, constant or
//! zero-variance outputs, values at 1e-8 and 1e8 scale, fewer points than inducing inputs,
//! a single transition, huge and tiny action bounds.
//!
//! The property: a fit either returns a typed error or succeeds, and then every prediction
//! and rollout is finite with positive-definite covariances. A panic, a NaN or an abort
//! fails the case (proptest shrinks it to the smallest failing data). Models are tiny (an
//! 8-wide MLP, a few inducing points, a few epochs) so the whole file runs in seconds.

use std::sync::atomic::{AtomicU32, Ordering};

use faer::Mat;
use hotgp_model::model::{Dims, HotGpModel, ModelConfig, ModelKind, RolloutRule};
use hotgp_model::normalize::Transitions;
use hotgp_model::prediction::Prediction;
use hotgp_model::sampling::{RewardScale, Rule};
use proptest::prelude::*;
use proptest::test_runner::TestRunner;

/// Cases per run (each fits one tiny model).
const CASES: u32 = 2048;

/// How the rows of a data set are laid out.
#[derive(Clone, Copy, Debug)]
enum Layout {
    /// Independent rows.
    Random,
    /// Every row the same input (and the same target).
    Duplicated,
    /// Two distinct inputs, each repeated.
    TwoInputs,
    /// Varied inputs, one constant target for all.
    ConstantTargets,
    /// Varied inputs, next state = state and reward 0 (zero-variance outputs).
    ZeroTargets,
}

#[derive(Clone, Debug)]
struct Case {
    d: usize,
    m: usize,
    n: usize,
    layout: Layout,
    /// Scale of the states and of the targets.
    state_scale: f64,
    target_scale: f64,
    /// Actions lie in `[-bound, bound]`.
    action_bound: f64,
    num_inducing: usize,
    kind: ModelKind,
    seed: u64,
}

fn scale() -> impl Strategy<Value = f64> {
    prop_oneof![Just(1e-8), Just(1.0), Just(1e8)]
}

fn layout() -> impl Strategy<Value = Layout> {
    prop_oneof![
        Just(Layout::Random),
        Just(Layout::Duplicated),
        Just(Layout::TwoInputs),
        Just(Layout::ConstantTargets),
        Just(Layout::ZeroTargets),
    ]
}

fn case() -> impl Strategy<Value = Case> {
    (
        1usize..=2,
        0usize..=2,
        prop_oneof![1 => Just(1usize), 1 => 2usize..=9, 6 => 10usize..=40],
        layout(),
        (scale(), scale(), scale()),
        prop_oneof![Just(1usize), Just(4), Just(16)],
        prop_oneof![3 => Just(ModelKind::Gp), 1 => Just(ModelKind::Ensemble)],
        any::<u64>(),
    )
        .prop_map(
            |(d, m, n, layout, (state_scale, target_scale, action_bound), num_inducing, kind, seed)| Case {
                d,
                m,
                n,
                layout,
                state_scale,
                target_scale,
                action_bound,
                num_inducing,
                kind,
                seed,
            },
        )
}

/// A small xorshift stream in [-1, 1): the data, reproducible from the case's seed.
struct Stream(u64);

impl Stream {
    fn next(&mut self) -> f64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
    }
}

fn data(c: &Case) -> Transitions {
    let mut r = Stream(c.seed | 1);
    let (d, m, n) = (c.d, c.m, c.n);
    let base_s: Vec<Vec<f64>> = (0..2)
        .map(|_| (0..d).map(|_| r.next() * c.state_scale).collect())
        .collect();
    let base_a: Vec<Vec<f64>> = (0..2)
        .map(|_| (0..m).map(|_| r.next() * c.action_bound).collect())
        .collect();
    let mut states = Mat::<f64>::zeros(n, d);
    let mut actions = Mat::<f64>::zeros(n, m);
    let mut next_states = Mat::<f64>::zeros(n, d);
    let mut rewards = vec![0.0; n];
    let constant: Vec<f64> = (0..=d).map(|_| r.next() * c.target_scale).collect();
    for i in 0..n {
        let pick = match c.layout {
            Layout::Duplicated => Some(0),
            Layout::TwoInputs => Some(i % 2),
            _ => None,
        };
        for j in 0..d {
            states[(i, j)] = pick.map_or_else(|| r.next() * c.state_scale, |p| base_s[p][j]);
        }
        for j in 0..m {
            actions[(i, j)] = pick.map_or_else(|| r.next() * c.action_bound, |p| base_a[p][j]);
        }
        // A smooth target (in the data's own units) with a little noise.
        let signal = states[(i, 0)] / c.state_scale + if m > 0 { actions[(i, 0)] / c.action_bound } else { 0.0 };
        for j in 0..d {
            let delta = match c.layout {
                Layout::ConstantTargets => constant[j],
                Layout::ZeroTargets => 0.0,
                Layout::Duplicated | Layout::TwoInputs => signal * c.target_scale,
                Layout::Random => (signal + 0.1 * r.next()) * c.target_scale,
            };
            next_states[(i, j)] = states[(i, j)] + delta;
        }
        rewards[i] = match c.layout {
            Layout::ConstantTargets => constant[d],
            Layout::ZeroTargets => 0.0,
            Layout::Duplicated | Layout::TwoInputs => signal.sin() * c.target_scale,
            Layout::Random => (signal.sin() + 0.1 * r.next()) * c.target_scale,
        };
    }
    Transitions {
        states,
        actions,
        next_states,
        rewards,
    }
}

fn config(c: &Case) -> ModelConfig {
    let mut cfg = ModelConfig {
        kind: c.kind,
        seed: c.seed,
        gp_subsample: 32,
        ..ModelConfig::default()
    };
    cfg.mlp.hidden = 8;
    cfg.mlp.layers = 1;
    cfg.mlp.max_epochs = 3;
    cfg.mlp.batch_size = 16;
    cfg.ensemble.members = 2;
    cfg.ensemble.elites = 1;
    cfg.ensemble.mlp = cfg.mlp.clone();
    cfg.gp.num_inducing = c.num_inducing;
    cfg.gp.noise_rank = 1;
    cfg.gp.max_epochs = 3;
    cfg.gp.min_epochs = 1;
    cfg.gp.batch_size = 16;
    cfg.gp.kmeans_iters = 2;
    cfg
}

/// `c` (row-major `t × t`) is finite, symmetric and positive definite (a Cholesky
/// factorization exists with positive pivots).
fn check_pd(c: &[f64], t: usize) -> Result<(), String> {
    if c.iter().any(|v| !v.is_finite()) {
        return Err(format!("non-finite covariance {c:?}"));
    }
    let scale = (0..t).map(|j| c[j * t + j].abs()).fold(0.0, f64::max);
    for j in 0..t {
        for k in 0..j {
            if (c[j * t + k] - c[k * t + j]).abs() > 1e-9 * scale {
                return Err(format!("asymmetric covariance {c:?}"));
            }
        }
    }
    let mut l = vec![0.0; t * t];
    for j in 0..t {
        let pivot = c[j * t + j] - (0..j).map(|k| l[j * t + k] * l[j * t + k]).sum::<f64>();
        // Written so that a NaN pivot fails too.
        if pivot.is_nan() || pivot <= 0.0 {
            return Err(format!("not positive definite (pivot {j} is {pivot}): {c:?}"));
        }
        l[j * t + j] = pivot.sqrt();
        for i in j + 1..t {
            let s = c[i * t + j] - (0..j).map(|k| l[i * t + k] * l[j * t + k]).sum::<f64>();
            l[i * t + j] = s / l[j * t + j];
        }
    }
    Ok(())
}

fn check_prediction(p: &Prediction, n: usize, t: usize) -> Result<(), String> {
    if (p.n, p.t, p.mean.len(), p.cov.len()) != (n, t, n * t, n * t * t) {
        return Err(format!("prediction shape {} x {}", p.n, p.t));
    }
    if let Some(v) = p.mean.iter().find(|v| !v.is_finite()) {
        return Err(format!("non-finite mean {v}"));
    }
    (0..n).try_for_each(|i| check_pd(p.cov_of(i), t).map_err(|e| format!("row {i}: {e}")))
}

fn rules() -> Vec<RolloutRule> {
    vec![
        RolloutRule::Draw(Rule::Mean),
        RolloutRule::Draw(Rule::Sample),
        RolloutRule::Draw(Rule::HotGp {
            q_lo: 0.5,
            q_hi: 1.0,
            sample_state: true,
            reward_scale: RewardScale::StdDev,
        }),
        RolloutRule::Draw(Rule::OptimisticIndependent {
            q_lo: 0.9,
            q_hi: 1.0,
            reward_scale: RewardScale::Variance,
        }),
        RolloutRule::Draw(Rule::Hucrl { beta: 1.0 }),
        RolloutRule::HucrlSearch {
            beta: 0.1,
            num_samples: 2,
            clip: f64::INFINITY,
        },
    ]
}

/// Fits the case's model; on success checks predictions at the training inputs and at
/// fresh inputs of the same scale, and a rollout under every rule. `Ok(true)`: the fit
/// succeeded and was checked.
fn fit_and_check(c: &Case) -> Result<bool, TestCaseError> {
    let train = data(c);
    let dims = Dims {
        state: c.d,
        action: c.m,
    };
    let mut model = HotGpModel::new(dims, config(c)).map_err(|e| TestCaseError::fail(format!("new: {e}")))?;
    if model.fit(&train).is_err() {
        // A typed error is an allowed outcome (e.g. too few transitions).
        return Ok(false);
    }
    let fresh = data(&Case {
        seed: c.seed ^ 0x5555,
        layout: Layout::Random,
        ..c.clone()
    });
    let t = c.d + 1;
    for (what, set) in [("training inputs", &train), ("fresh inputs", &fresh)] {
        let (s, a) = (set.states.as_ref(), set.actions.as_ref());
        let p = model
            .predict(s, a, 1)
            .map_err(|e| TestCaseError::fail(format!("{what}: a fitted model fails to predict: {e}")))?;
        check_prediction(&p, c.n, t).map_err(|e| TestCaseError::fail(format!("{what}: {e}")))?;
        let eta: Vec<f64> = (0..c.n * c.d).map(|i| ((i % 3) as f64) - 1.0).collect();
        for rule in rules() {
            let r = model
                .rollout(s, a, &rule, Some(&eta), 2, true)
                .map_err(|e| TestCaseError::fail(format!("{what}, {rule:?}: a fitted model fails to roll out: {e}")))?;
            let finite = r.next_states.col_iter().all(|col| col.iter().all(|v| v.is_finite()))
                && r.rewards.iter().all(|v| v.is_finite());
            prop_assert!(finite, "{what}, {rule:?}: non-finite rollout");
            if let Some(p) = &r.prediction {
                check_prediction(p, c.n, t).map_err(|e| TestCaseError::fail(format!("{what}, {rule:?}: {e}")))?;
            }
        }
    }
    Ok(true)
}

#[test]
fn a_fit_on_hard_data_is_a_typed_error_or_sound() {
    let config = ProptestConfig {
        cases: CASES,
        failure_persistence: None,
        ..ProptestConfig::default()
    };
    let mut runner = TestRunner::new(config);
    let fitted = AtomicU32::new(0);
    let result = runner.run(&case(), |c| {
        if fit_and_check(&c)? {
            fitted.fetch_add(1, Ordering::Relaxed);
        }
        Ok(())
    });
    if let Err(e) = result {
        panic!("{e}");
    }
    // Not vacuous: most cases have enough rows to fit, and those must be checked.
    let fitted = fitted.into_inner();
    assert!(fitted >= CASES / 2, "only {fitted} of {CASES} cases fitted");
}
