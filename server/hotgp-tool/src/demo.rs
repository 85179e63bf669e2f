//! `demo`: fit the model on a synthetic task with a known reward–state coupling and show
//! what each rollout rule does with it.

use hotgp_model::model::{Dims, HotGpModel, MeanReport, ModelConfig, RolloutRule};
use hotgp_model::sampling::{RewardScale, Rule};
use hotgp_model::synthetic::LinearRewardTask;

#[derive(clap::Args)]
pub struct Args {
    /// Training transitions.
    #[arg(long, default_value_t = 2000)]
    n: usize,
    /// Seed of the data and the model.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let task = LinearRewardTask::small();
    let train = task.sample(args.n, args.seed);
    let test = task.sample(500, args.seed + 1);
    let dims = Dims {
        state: task.state_dim(),
        action: task.action_dim,
    };
    println!(
        "HOT-GP model demo: d = {}, m = {}, reward = w·s' + noise with w = {:?}",
        dims.state, dims.action, task.w
    );
    let config = ModelConfig {
        seed: args.seed,
        ..ModelConfig::default()
    };
    let mut model = HotGpModel::new(dims, config)?;
    let rep = model.fit(&train)?;
    let nn_epochs = match &rep.mean {
        MeanReport::Mlp(r) => r.epochs,
        MeanReport::Ensemble(r) => r.epochs,
    };
    let gp = rep.gp.as_ref();
    println!(
        "fit {} transitions in {:.1} s: NN mean {} epochs ({:.1} s), GP {} epochs ({:.1} s, converged: {}, ELBO/datum {:.3})",
        rep.num_transitions,
        rep.seconds,
        nn_epochs,
        rep.seconds_mean,
        gp.map_or(0, |g| g.epochs),
        rep.seconds_gp,
        gp.is_some_and(|g| g.converged),
        gp.map_or(f64::NAN, |g| g.elbo),
    );
    let (s, a) = (test.states.as_ref(), test.actions.as_ref());
    let p = model.predict(s, a, 0)?;
    let y = test.targets();
    let (t, d) = (p.t, dims.state);
    let mut inside = 0;
    let mut corr = vec![0.0; d];
    for i in 0..p.n {
        let (m, c) = (p.mean_of(i), p.cov_of(i));
        for j in 0..t {
            inside += usize::from((y[(i, j)] - m[j]).abs() <= 1.644_853_6 * c[j * t + j].sqrt());
        }
        for (j, cj) in corr.iter_mut().enumerate() {
            *cj += c[j * t + d] / (c[j * t + j] * c[d * t + d]).sqrt() / p.n as f64;
        }
    }
    println!(
        "held-out 90% intervals cover {:.1}% of targets",
        100.0 * inside as f64 / (p.n * t) as f64
    );
    for (j, c) in corr.iter().enumerate() {
        println!("  corr(Δs_{j}, r): predicted {c:+.3}, true {:+.3}", task.true_corr(j));
    }
    let hot = |q_lo: f64, sample_state: bool| Rule::HotGp {
        q_lo,
        q_hi: 1.0,
        sample_state,
        reward_scale: RewardScale::StdDev,
    };
    let rules: Vec<(&str, RolloutRule)> = vec![
        ("mean", RolloutRule::Draw(Rule::Mean)),
        ("sample", RolloutRule::Draw(Rule::Sample)),
        ("hot_gp q_lo=0.1", RolloutRule::Draw(hot(0.1, false))),
        ("hot_gp q_lo=0.5", RolloutRule::Draw(hot(0.5, false))),
        ("hot_gp q_lo=0.5 +state sample", RolloutRule::Draw(hot(0.5, true))),
        (
            "optimistic_independent q_lo=0.5",
            RolloutRule::Draw(Rule::OptimisticIndependent {
                q_lo: 0.5,
                q_hi: 1.0,
                reward_scale: RewardScale::StdDev,
            }),
        ),
        (
            "hucrl search",
            RolloutRule::HucrlSearch {
                beta: 1.0,
                num_samples: 5,
                clip: f64::INFINITY,
            },
        ),
    ];
    let base = model.rollout(s, a, &rules[0].1, None, 1, false)?;
    println!(
        "{:<34} {:>12} {:>14} {:>14}",
        "rule", "mean reward", "mean Δs_0 shift", "mean Δs_1 shift"
    );
    for (name, rule) in &rules {
        let r = model.rollout(s, a, rule, None, 1, false)?;
        let n = test.len() as f64;
        let rew = r.rewards.iter().sum::<f64>() / n;
        let shift = |j: usize| {
            (0..test.len())
                .map(|i| r.next_states[(i, j)] - base.next_states[(i, j)])
                .sum::<f64>()
                / n
        };
        println!("{name:<34} {rew:>12.4} {:>14.4} {:>14.4}", shift(0), shift(1));
    }
    println!("(optimistic rules raise the reward; HOT-GP moves the state with it, w_0 > 0 up and w_1 < 0 down)");
    Ok(())
}
