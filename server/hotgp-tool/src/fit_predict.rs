//! `fit-predict`: fit the full model on transitions, predict at test inputs (JSON).

use hotgp_model::model::MeanReport;
use hotgp_model::{Dims, FitReport, HotGpModel, ModelConfig, ModelKind, Transitions};
use serde::{Deserialize, Serialize};

use crate::io::{blocks, from_mat, read_json, to_mat, write_json};

/// Arguments: `--input` and `--output` JSON paths.
pub type Args = crate::io::JsonPaths;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Train {
    states: Vec<Vec<f64>>,
    actions: Vec<Vec<f64>>,
    next_states: Vec<Vec<f64>>,
    rewards: Vec<f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Test {
    states: Vec<Vec<f64>>,
    actions: Vec<Vec<f64>>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Input {
    train: Train,
    test: Test,
    #[serde(default)]
    seed: u64,
    #[serde(default)]
    config: serde_json::Value,
}

#[derive(Serialize)]
struct Output {
    mean: Vec<Vec<f64>>,
    cov: Vec<Vec<Vec<f64>>>,
    /// The NN mean's own diagonal Gaussian (for an ensemble: the prediction's diagonal).
    nn_mean: Vec<Vec<f64>>,
    nn_var: Vec<Vec<f64>>,
    fit_seconds: f64,
    report: FitReport,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let input: Input = read_json(&args.input)?;
    let mut config: ModelConfig = match input.config {
        serde_json::Value::Null => ModelConfig::default(),
        v => serde_json::from_value(v)?,
    };
    config.seed = input.seed;
    let data = Transitions {
        states: to_mat(&input.train.states, "train.states")?,
        actions: to_mat(&input.train.actions, "train.actions")?,
        next_states: to_mat(&input.train.next_states, "train.next_states")?,
        rewards: input.train.rewards,
    };
    let dims = Dims {
        state: data.states.ncols(),
        action: data.actions.ncols(),
    };
    let mut model = HotGpModel::new(dims, config)?;
    let started = std::time::Instant::now();
    let report = model.fit(&data)?;
    let fit_seconds = started.elapsed().as_secs_f64();
    eprintln!(
        "fit {} transitions in {:.2}s (NN {:.2}s, {} epochs; GP {:.2}s, {} epochs, converged {})",
        data.len(),
        fit_seconds,
        report.seconds_mean,
        match &report.mean {
            MeanReport::Mlp(r) => r.epochs,
            MeanReport::Ensemble(r) => r.epochs,
        },
        report.seconds_gp,
        report.gp.as_ref().map_or(0, |g| g.epochs),
        report.gp.as_ref().is_some_and(|g| g.converged),
    );
    let s = to_mat(&input.test.states, "test.states")?;
    let a = to_mat(&input.test.actions, "test.actions")?;
    let p = model.predict(s.as_ref(), a.as_ref(), input.seed)?;
    let (mean, cov) = blocks(&p);
    let (nn_mean, nn_var) = match model.config().kind {
        ModelKind::Gp => {
            let (m, v) = model.predict_nn(s.as_ref(), a.as_ref())?;
            (from_mat(m.as_ref()), from_mat(v.as_ref()))
        }
        // An ensemble has no separate NN mean: its own prediction is diagonal.
        ModelKind::Ensemble => {
            let var = cov.iter().map(|c| (0..c.len()).map(|j| c[j][j]).collect()).collect();
            (mean.clone(), var)
        }
    };
    write_json(
        &args.output,
        &Output {
            mean,
            cov,
            nn_mean,
            nn_var,
            fit_seconds,
            report,
        },
    )
}
