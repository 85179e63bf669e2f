//! Bit-level fingerprint of fits, predictions and rollouts, for refactors that must not
//! change behaviour: run it before and after, and the printed lines must be equal.
//!
//! `cargo run --release -p hotgp-model --example fingerprint`
//!
//! Covers the GP model (learned and identity mixer, Adam and L-BFGS fits, every residual
//! scaling), the ensemble, a warm-started refit, a constant output (pinning), a snapshot
//! round trip, the NN's own prediction and every rollout rule. Each line is a case and an
//! FNV-1a hash of the `f64` bits it produced (fit reports without their timings).

use faer::Mat;
use hotgp_model::lmc::{GpOptimizer, Mixer};
use hotgp_model::model::{
    Dims, FitReport, HotGpModel, MeanReport, ModelConfig, ModelKind, ResidualScaling, ResidualSource, RolloutRule,
};
use hotgp_model::normalize::Transitions;
use hotgp_model::sampling::{RewardScale, Rule};
use hotgp_model::synthetic::LinearRewardTask;
use hotgp_model::ModelError;

/// FNV-1a over the bits of a stream of `f64`s.
#[derive(Default)]
struct Hash(u64);

impl Hash {
    fn new() -> Self {
        Self(0xcbf2_9ce4_8422_2325)
    }
    fn add(&mut self, v: f64) {
        for b in v.to_bits().to_le_bytes() {
            self.0 ^= u64::from(b);
            self.0 = self.0.wrapping_mul(0x0000_0100_0000_01b3);
        }
    }
    fn all<'a>(mut self, vs: impl IntoIterator<Item = &'a f64>) -> Self {
        vs.into_iter().for_each(|v| self.add(*v));
        self
    }
}

fn mat_values(m: &Mat<f64>) -> Vec<f64> {
    (0..m.nrows())
        .flat_map(|i| (0..m.ncols()).map(move |j| m[(i, j)]))
        .collect()
}

/// The report's numbers, timings left out.
fn report_values(r: &FitReport) -> Vec<f64> {
    let mut v = vec![r.version as f64, r.num_train as f64, r.num_val as f64];
    match &r.mean {
        MeanReport::Mlp(m) => {
            v.push(m.epochs as f64);
            v.extend(&m.train_loss);
            v.extend(&m.val_mse);
        }
        MeanReport::Ensemble(e) => {
            v.push(e.epochs as f64);
            v.extend(&e.train_loss);
            v.extend(e.val_mse.iter().flatten());
            v.extend(e.elites.iter().map(|&i| i as f64));
        }
    }
    if let Some(gp) = &r.gp {
        v.extend([gp.epochs as f64, gp.evaluations as f64, gp.elbo, gp.jitter]);
        v.extend(&gp.elbo_history);
        v.extend(&gp.noise_diag);
        v.extend(&gp.outputscales);
        v.extend(&gp.mean_lengthscales);
    }
    v.extend(&r.scaling_exponents);
    v.extend(&r.scaling_gains);
    v
}

/// The small synthetic task with one more state component that never moves (pinning).
fn with_constant_state(t: &Transitions) -> Transitions {
    let n = t.states.nrows();
    let d = t.states.ncols();
    let widen = |m: &Mat<f64>| Mat::<f64>::from_fn(n, d + 1, |i, j| if j < d { m[(i, j)] } else { 0.25 });
    Transitions {
        states: widen(&t.states),
        actions: t.actions.clone(),
        next_states: widen(&t.next_states),
        rewards: t.rewards.clone(),
    }
}

fn head(t: &Transitions, n: usize) -> Transitions {
    let sub = |m: &Mat<f64>| Mat::<f64>::from_fn(n, m.ncols(), |i, j| m[(i, j)]);
    Transitions {
        states: sub(&t.states),
        actions: sub(&t.actions),
        next_states: sub(&t.next_states),
        rewards: t.rewards[..n].to_vec(),
    }
}

fn small_config() -> ModelConfig {
    let mut c = ModelConfig::default();
    c.mlp.hidden = 48;
    c.mlp.layers = 2;
    c.mlp.max_epochs = 40;
    c.gp.num_inducing = 24;
    c.gp.max_epochs = 30;
    c.gp.max_iters = 30;
    c.gp_subsample = 300;
    c.ensemble.members = 3;
    c.ensemble.elites = 2;
    c.ensemble.mlp.hidden = 32;
    c.ensemble.mlp.layers = 2;
    c.ensemble.mlp.max_epochs = 25;
    c.seed = 11;
    c
}

fn rules() -> Vec<(&'static str, RolloutRule)> {
    let hot = |sample_state, reward_scale| Rule::HotGp {
        q_lo: 0.6,
        q_hi: 0.95,
        sample_state,
        reward_scale,
    };
    vec![
        ("mean", RolloutRule::Draw(Rule::Mean)),
        ("sample", RolloutRule::Draw(Rule::Sample)),
        ("hot_gp", RolloutRule::Draw(hot(false, RewardScale::StdDev))),
        ("hot_gp_state", RolloutRule::Draw(hot(true, RewardScale::StdDev))),
        ("hot_gp_variance", RolloutRule::Draw(hot(false, RewardScale::Variance))),
        (
            "optimistic_independent",
            RolloutRule::Draw(Rule::OptimisticIndependent {
                q_lo: 0.5,
                q_hi: 1.0,
                reward_scale: RewardScale::StdDev,
            }),
        ),
        ("hucrl", RolloutRule::Draw(Rule::Hucrl { beta: 0.7 })),
        (
            "hucrl_search",
            RolloutRule::HucrlSearch {
                beta: 1.0,
                num_samples: 5,
                clip: 0.5,
            },
        ),
    ]
}

fn case(name: &str, config: ModelConfig, data: &Transitions, query: &Transitions) -> Result<(), ModelError> {
    let dims = Dims {
        state: data.states.ncols(),
        action: data.actions.ncols(),
    };
    let mut model = HotGpModel::new(dims, config)?;
    let first = model.fit(&head(data, data.states.nrows() * 3 / 4))?;
    println!("{name} fit1 {:016x}", Hash::new().all(&report_values(&first)).0);
    let second = model.fit(data)?;
    println!("{name} fit2 {:016x}", Hash::new().all(&report_values(&second)).0);
    let model = HotGpModel::from_bytes(&model.to_bytes()?)?;
    let (s, a) = (query.states.as_ref(), query.actions.as_ref());
    let p = model.predict(s, a, 3)?;
    println!("{name} predict {:016x}", Hash::new().all(p.mean.iter().chain(&p.cov)).0);
    if model.config().kind == ModelKind::Gp {
        let (m, v) = model.predict_nn(s, a)?;
        let h = Hash::new().all(&mat_values(&m)).all(&mat_values(&v));
        println!("{name} predict_nn {:016x}", h.0);
    }
    let n = s.nrows();
    let eta: Vec<f64> = (0..n * dims.state)
        .map(|k| ((k * 7919) % 201) as f64 / 100.0 - 1.0)
        .collect();
    for (rule_name, rule) in rules() {
        let r = model.rollout(s, a, &rule, Some(&eta), 17, true)?;
        let p = r.prediction.as_ref().expect("asked for the prediction");
        let h = Hash::new()
            .all(&mat_values(&r.next_states))
            .all(&r.rewards)
            .all(p.mean.iter().chain(&p.cov));
        println!("{name} rollout {rule_name} {:016x}", h.0);
    }
    Ok(())
}

fn main() -> Result<(), ModelError> {
    let task = LinearRewardTask::small();
    let data = task.sample(500, 1);
    let query = task.sample(40, 2);
    let base = small_config();
    let cfg = |f: fn(&mut ModelConfig)| {
        let mut c = base.clone();
        f(&mut c);
        c
    };
    case("gp", base.clone(), &data, &query)?;
    case("gp_identity", cfg(|c| c.gp.mixer = Mixer::Identity), &data, &query)?;
    case("gp_lbfgs", cfg(|c| c.gp.optimizer = GpOptimizer::Lbfgs), &data, &query)?;
    case(
        "gp_in_sample_auto",
        cfg(|c| {
            c.residuals = ResidualSource::InSample;
            c.residual_scaling = ResidualScaling::Auto;
        }),
        &data,
        &query,
    )?;
    case(
        "gp_nn_std",
        cfg(|c| c.residual_scaling = ResidualScaling::NnStd),
        &data,
        &query,
    )?;
    case(
        "gp_constant_output",
        base.clone(),
        &with_constant_state(&data),
        &with_constant_state(&query),
    )?;
    case("ensemble", cfg(|c| c.kind = ModelKind::Ensemble), &data, &query)?;
    case(
        "ensemble_constant_output",
        cfg(|c| c.kind = ModelKind::Ensemble),
        &with_constant_state(&data),
        &with_constant_state(&query),
    )?;
    Ok(())
}
