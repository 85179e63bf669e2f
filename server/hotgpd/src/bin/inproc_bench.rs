//! `hotgpd-inproc-bench`: the in-process baseline for the Zenoh overhead benchmark
//! (`bench/service_bench.py`), a binary of its own so that it is not in the server's.
//! Loads a model from the data directory exactly as a restart does and times
//! `HotGpModel::rollout` with the default HOT-GP rule on `n` stored states; prints one
//! JSON line.

use std::time::Instant;

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Parser;
use hotgpd::config::{Limits, DEFAULT_DATA_DIR};
use hotgpd::service::Service;
use hotgpd::{array, rules, storage};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Time HotGpModel::rollout in-process on a stored model (the Zenoh overhead baseline).
#[derive(Debug, Parser)]
#[command(name = "hotgpd-inproc-bench", version = hotgpd::BUILD)]
pub struct BenchArgs {
    /// Directory of the SQLite database
    #[arg(long, default_value = DEFAULT_DATA_DIR)]
    pub data_dir: PathBuf,
    /// The model to load (as at restart)
    #[arg(long)]
    pub model: String,
    /// States per rollout call (drawn from the stored transitions)
    #[arg(long, default_value_t = 1000)]
    pub n: usize,
    /// Timed calls
    #[arg(long, default_value_t = 50)]
    pub reps: usize,
    /// Seed of the state draw and of the rollouts
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// tracing filter
    #[arg(long, default_value = "warn")]
    pub log: String,
}

fn main() -> ExitCode {
    let args = BenchArgs::parse();
    let filter = tracing_subscriber::EnvFilter::try_new(&args.log).unwrap_or_else(|_| "warn".into());
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .init();
    match run(&args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("hotgpd-inproc-bench: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(args: &BenchArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.n > 0 && args.reps > 0, "--n and --reps must be at least 1");
    let db = args.data_dir.join(storage::DB_FILE);
    anyhow::ensure!(db.exists(), "{} does not exist", db.display());
    let service = Service::open(&args.data_dir, Limits::default())
        .with_context(|| format!("opening {}", args.data_dir.display()))?;
    let model = service
        .model(&args.model)
        .with_context(|| format!("no model {:?} in {}", args.model, args.data_dir.display()))?;
    let current = model.current();
    anyhow::ensure!(current.version() > 0, "model {:?} has not been fitted", args.model);
    let total = model.num_transitions();
    anyhow::ensure!(total > 0, "model {:?} has no transitions", args.model);
    let mut rng = ChaCha8Rng::seed_from_u64(args.seed);
    let rows: Vec<usize> = (0..args.n).map(|_| rng.random_range(0..total)).collect();
    let (s, a) = model.sample_inputs(&rows);
    let (d, m) = (model.dims().state, model.dims().action);
    let states = array::to_mat(args.n, d, &s);
    let actions = array::to_mat(args.n, m, &a);
    let rule = rules::to_model(&rules::default_rule())?;
    let call = |seed: u64| current.rollout(states.as_ref(), actions.as_ref(), &rule, None, seed, false);
    // One untimed call: first-touch allocations and thread-pool start-up.
    call(args.seed)?;
    let mut seconds = Vec::with_capacity(args.reps);
    for rep in 0..args.reps {
        let t = Instant::now();
        let out = call(args.seed.wrapping_add(rep as u64))?;
        seconds.push(t.elapsed().as_secs_f64());
        std::hint::black_box(out);
    }
    let mean = seconds.iter().sum::<f64>() / seconds.len() as f64;
    seconds.sort_by(f64::total_cmp);
    let p50 = seconds[seconds.len() / 2];
    let line = serde_json::json!({
        "n": args.n,
        "reps": args.reps,
        "seconds_per_call_p50": p50,
        "seconds_per_call_mean": mean,
        "transitions_per_second": args.n as f64 / mean,
    });
    println!("{line}");
    Ok(())
}
