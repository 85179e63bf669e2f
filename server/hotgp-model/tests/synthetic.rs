//! End-to-end model behaviour on a synthetic task whose reward is a known function of the
//! next state, so the true reward–state coupling is known.

use hotgp_model::lmc::Mixer;
use hotgp_model::model::{Dims, HotGpModel, ModelConfig, RolloutRule};
use hotgp_model::normalize::Transitions;
use hotgp_model::sampling::{RewardScale, Rule};
use hotgp_model::synthetic::LinearRewardTask;

fn config(mixer: Mixer) -> ModelConfig {
    let mut c = ModelConfig::default();
    c.gp.mixer = mixer;
    c.gp.num_inducing = 50;
    c.seed = 7;
    c
}

struct Quality {
    coverage90: f64,
    corr: Vec<f64>,
}

fn evaluate(model: &HotGpModel, test: &Transitions) -> Quality {
    let p = model.predict(test.states.as_ref(), test.actions.as_ref(), 0).unwrap();
    let y = test.targets();
    let (t, d, z90) = (p.t, p.t - 1, 1.644_853_626_951_472_2);
    let mut inside = 0usize;
    let mut corr = vec![0.0; d];
    for i in 0..p.n {
        let (m, c) = (p.mean_of(i), p.cov_of(i));
        for j in 0..t {
            if (y[(i, j)] - m[j]).abs() <= z90 * c[j * t + j].sqrt() {
                inside += 1;
            }
        }
        for (j, cj) in corr.iter_mut().enumerate() {
            *cj += c[j * t + d] / (c[j * t + j] * c[d * t + d]).sqrt() / p.n as f64;
        }
    }
    Quality {
        coverage90: inside as f64 / (p.n * t) as f64,
        corr,
    }
}

#[test]
fn fitted_model_is_calibrated_and_couples_reward_to_state_as_the_task_does() {
    let task = LinearRewardTask::small();
    let train = task.sample(2500, 1);
    let test = task.sample(800, 2);
    let dims = Dims {
        state: task.state_dim(),
        action: task.action_dim,
    };
    let mut model = HotGpModel::new(dims, config(Mixer::Learned)).unwrap();
    let report = model.fit(&train).unwrap();
    assert_eq!(report.version, 1);
    let q = evaluate(&model, &test);
    assert!((0.85..=0.95).contains(&q.coverage90), "90% coverage {}", q.coverage90);
    for (j, c) in q.corr.iter().enumerate() {
        assert!(
            (c - task.true_corr(j)).abs() < 0.15,
            "corr[{j}] {c} vs true {}",
            task.true_corr(j)
        );
    }

    // The optimistic rule moves the state along the coupling: with q_lo = 0.5 the reward
    // is above its mean, so Δs_0 goes up and Δs_1 down relative to the mean rule.
    let (s, a) = (test.states.as_ref(), test.actions.as_ref());
    let hot = RolloutRule::Draw(Rule::HotGp {
        q_lo: 0.5,
        q_hi: 1.0,
        sample_state: false,
        reward_scale: RewardScale::StdDev,
    });
    let r_hot = model.rollout(s, a, &hot, None, 3, false).unwrap();
    let r_mean = model
        .rollout(s, a, &RolloutRule::Draw(Rule::Mean), None, 3, false)
        .unwrap();
    let n = test.len() as f64;
    let shift = |j: usize| {
        (0..test.len())
            .map(|i| r_hot.next_states[(i, j)] - r_mean.next_states[(i, j)])
            .sum::<f64>()
            / n
    };
    assert!(shift(0) > 0.0 && shift(1) < 0.0, "shifts {} {}", shift(0), shift(1));
    let rew_gain = (0..test.len())
        .map(|i| r_hot.rewards[i] - r_mean.rewards[i])
        .sum::<f64>()
        / n;
    assert!(rew_gain > 0.0);

    // The ablation (identity mixer, diagonal noise) has no reward–state coupling at all.
    let mut ablation = HotGpModel::new(dims, config(Mixer::Identity)).unwrap();
    ablation.fit(&train).unwrap();
    let qa = evaluate(&ablation, &test);
    assert!(qa.corr.iter().all(|c| c.abs() < 1e-12), "ablation corr {:?}", qa.corr);
    assert!(
        (0.85..=0.95).contains(&qa.coverage90),
        "ablation 90% coverage {}",
        qa.coverage90
    );

    // Snapshot round trip serves identical predictions, and a warm refit advances the version.
    let bytes = model.to_bytes().unwrap();
    let restored = HotGpModel::from_bytes(&bytes).unwrap();
    assert_eq!(model.predict(s, a, 0).unwrap(), restored.predict(s, a, 0).unwrap());
    assert_eq!(restored.version(), 1);
    let mut warm = restored;
    let rep2 = warm.fit(&train).unwrap();
    assert_eq!(rep2.version, 2);
    assert!(rep2.gp.as_ref().unwrap().warm_start);
    let mut corrupt = bytes.clone();
    corrupt[0] ^= 0xff;
    assert!(HotGpModel::from_bytes(&corrupt).is_err());
    assert!(HotGpModel::from_bytes(&bytes[..bytes.len() - 3]).is_err());
    // Older formats (2: before `mlp.nll_beta`, 3: before the constant-output record, 4:
    // before the residual scaling exponents) are
    // refused with a message naming them, rather than decoded positionally into the wrong
    // fields.
    for format in [2u32, 3, 4] {
        let mut old = bytes.clone();
        old[8..12].copy_from_slice(&format.to_le_bytes());
        match HotGpModel::from_bytes(&old) {
            Err(hotgp_model::ModelError::Snapshot(msg)) => {
                assert!(msg.contains(&format!("format {format} predates")), "{msg}")
            }
            Err(e) => panic!("wrong error for a format-{format} snapshot: {e}"),
            Ok(_) => panic!("a format-{format} snapshot decoded"),
        }
    }
}

/// An output whose training targets never change (a goal coordinate carried in the state,
/// a sparse reward never yet collected) is predicted as exactly that value with no
/// covariance; imagined steps keep it fixed, and conditioning on a constant reward moves
/// no state. Before, such an output was z-scored with scale 1 and the model predicted
/// small noise there, which drifted the goal during rollouts and could couple the reward
/// to the states.
#[test]
fn constant_outputs_are_predicted_exactly_and_stay_fixed_in_rollouts() {
    let task = LinearRewardTask::small();
    let goal = 0.25;
    let pin = |mut tr: Transitions| {
        for i in 0..tr.len() {
            tr.states[(i, 0)] = goal;
            tr.next_states[(i, 0)] = goal;
            tr.rewards[i] = 0.0;
        }
        tr
    };
    let train = pin(task.sample(600, 11));
    let test = pin(task.sample(200, 12));
    let dims = Dims {
        state: task.state_dim(),
        action: task.action_dim,
    };
    let mut cfg = config(Mixer::Learned);
    cfg.gp.num_inducing = 20;
    cfg.gp.max_epochs = 20;
    let mut model = HotGpModel::new(dims, cfg).unwrap();
    let report = model.fit(&train).unwrap();
    let (s, a) = (test.states.as_ref(), test.actions.as_ref());
    let p = model.predict(s, a, 0).unwrap();
    let (t, d) = (p.t, p.t - 1);
    // The GP models only the outputs that vary: no latent or noise spent on the others.
    let gp = report.gp.as_ref().unwrap();
    assert_eq!(gp.noise_diag.len(), t - 2, "GP outputs");
    for i in 0..p.n {
        let (m, c) = (p.mean_of(i), p.cov_of(i));
        assert_eq!(m[0], 0.0, "Δ of the fixed coordinate");
        assert_eq!(m[d], 0.0, "constant reward");
        for j in [0, d] {
            for k in (0..t).filter(|k| *k != j) {
                assert_eq!(c[j * t + k], 0.0, "cov[{j},{k}] at point {i}");
            }
            assert!(c[j * t + j] > 0.0 && c[j * t + j] <= 1e-18, "var[{j}] {}", c[j * t + j]);
        }
        // The other outputs are still modelled.
        assert!(c[t + 1] > 1e-6, "var[1] {}", c[t + 1]);
    }
    let (nn_mean, nn_var) = model.predict_nn(s, a).unwrap();
    assert!((0..p.n).all(|i| nn_mean[(i, 0)] == 0.0 && nn_var[(i, 0)] <= 1e-18));
    let rollout = |rule: Rule| model.rollout(s, a, &RolloutRule::Draw(rule), None, 5, false).unwrap();
    let hot = rollout(Rule::HotGp {
        q_lo: 0.5,
        q_hi: 1.0,
        sample_state: false,
        reward_scale: RewardScale::StdDev,
    });
    let mean = rollout(Rule::Mean);
    let sample = rollout(Rule::Sample);
    for i in 0..test.len() {
        assert_eq!(hot.rewards[i], 0.0);
        assert_eq!(sample.rewards[i], 0.0);
        assert_eq!(hot.next_states[(i, 0)], goal);
        assert_eq!(sample.next_states[(i, 0)], goal);
        // Σ_sr = 0: the optimistic (constant) reward shifts no state.
        for j in 0..d {
            assert_eq!(hot.next_states[(i, j)], mean.next_states[(i, j)], "state {j} at {i}");
        }
    }
    // The record survives a snapshot.
    let restored = HotGpModel::from_bytes(&model.to_bytes().unwrap()).unwrap();
    assert_eq!(restored.predict(s, a, 0).unwrap(), p);
}

/// Format-5 snapshots (written by the code before format 6, one per model kind, with the
/// predictions that code made from them at four fixed inputs) still load and predict
/// bit for bit the same.
#[test]
fn format_5_snapshots_still_load_and_predict_the_same() {
    for kind in ["gp", "ensemble"] {
        let bytes = std::fs::read(format!(
            "{}/tests/data/snapshot_v5_{kind}.bin",
            env!("CARGO_MANIFEST_DIR")
        ))
        .unwrap();
        assert_eq!(u32::from_le_bytes(bytes[8..12].try_into().unwrap()), 5);
        let text = std::fs::read_to_string(format!(
            "{}/tests/data/snapshot_v5_{kind}.pred",
            env!("CARGO_MANIFEST_DIR")
        ))
        .unwrap();
        let rows: Vec<Vec<f64>> = text
            .lines()
            .map(|l| {
                l.split_whitespace()
                    .map(|w| f64::from_bits(u64::from_str_radix(w, 16).unwrap()))
                    .collect()
            })
            .collect();
        let model = HotGpModel::from_bytes(&bytes).unwrap();
        let (d, m) = (model.dims().state, model.dims().action);
        let n = rows[0].len() / d;
        let s = faer::Mat::<f64>::from_fn(n, d, |i, j| rows[0][i * d + j]);
        let a = faer::Mat::<f64>::from_fn(n, m, |i, j| rows[1][i * m + j]);
        let p = model.predict(s.as_ref(), a.as_ref(), 9).unwrap();
        assert_eq!(p.mean, rows[2], "{kind} mean");
        assert_eq!(p.cov, rows[3], "{kind} covariance");
        // Written again, it is format 6 and predicts the same.
        let again = HotGpModel::from_bytes(&model.to_bytes().unwrap()).unwrap();
        assert_eq!(
            again.predict(s.as_ref(), a.as_ref(), 9).unwrap(),
            p,
            "{kind} after a format-6 round trip"
        );
    }
}
