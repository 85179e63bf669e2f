//! `hotgp-tool truncnorm`: draws from the percentile-truncated standard normal and reports
//! its quantiles and moments, so tests can compare the Rust sampler with scipy.
//!
//! Input JSON: `{"q_lo": f, "q_hi": f, "n": int, "seed": int, "probs": [f, ...]}`.
//! Output JSON: `{"samples": [...], "ppf": [...], "mean": f, "var": f, "lo": f|null,
//! "hi": f|null}`; `samples` are standardized draws `z` (ChaCha8 seeded with `seed`),
//! `ppf` the band quantiles at `probs` (`null` for ±∞ at probability 0 or 1), `lo`/`hi` the bounds `α = Φ⁻¹(q_lo)`,
//! `β = Φ⁻¹(q_hi)` (`null` when infinite: `q_lo = 0`, `q_hi = 1`).

use anyhow::Context;
use hotgp_model::sampling::TruncStdNormal;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Arguments: `--input` and `--output` JSON paths.
pub type Args = crate::io::JsonPaths;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Input {
    q_lo: f64,
    q_hi: f64,
    n: usize,
    seed: u64,
    #[serde(default)]
    probs: Vec<f64>,
}

#[derive(Serialize)]
struct Output {
    samples: Vec<f64>,
    ppf: Vec<Option<f64>>,
    mean: f64,
    var: f64,
    lo: Option<f64>,
    hi: Option<f64>,
}

fn finite(x: f64) -> Option<f64> {
    x.is_finite().then_some(x)
}

/// Runs the subcommand.
pub fn run(args: Args) -> anyhow::Result<()> {
    let input: Input = crate::io::read_json(&args.input)?;
    let tn = TruncStdNormal::from_percentiles(input.q_lo, input.q_hi)?;
    let mut rng = ChaCha8Rng::seed_from_u64(input.seed);
    let samples = (0..input.n).map(|_| tn.sample(&mut rng)).collect();
    let ppf = input.probs.iter().map(|&p| tn.ppf(p)).collect::<Result<Vec<_>, _>>()?;
    let out = Output {
        samples,
        ppf: ppf.into_iter().map(finite).collect(),
        mean: tn.mean(),
        var: tn.var(),
        lo: finite(tn.lo()),
        hi: finite(tn.hi()),
    };
    let json = serde_json::to_string(&out)?;
    std::fs::write(&args.output, json).with_context(|| format!("writing {}", args.output.display()))?;
    Ok(())
}
