//! Timing of the NN mean: training step (batch 256, 23 → 4×200 → 36) and the forward
//! pass over 100k rows. Run with `cargo run -p hotgp-model --release --example mlp_bench`.

use std::time::Instant;

use faer::Mat;
use hotgp_model::mean::{EnsembleConfig, GaussianEnsemble, GaussianMlp, MlpConfig};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// CPU time of the calling thread in seconds (first field of `/proc/thread-self/schedstat`),
/// immune to other processes on a shared machine; 0 where unavailable.
fn thread_cpu() -> f64 {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| s.split_whitespace().next()?.parse::<f64>().ok())
        .map_or(0.0, |ns| ns * 1e-9)
}

fn main() -> Result<(), hotgp_model::ModelError> {
    let (d, t) = (23, 36);
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let n = 100_000;
    let x = Mat::from_fn(n, d, |_, _| rng.random::<f64>() * 2.0 - 1.0);
    let y = Mat::from_fn(n, t, |i, j| (x[(i, j % d)] * 2.0).sin());
    let steps: usize = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(20);

    // Training steps: best of 5 one-epoch fits over `steps` batches of 256 (plus one
    // validation pass over 256 rows each).
    let cfg = MlpConfig {
        max_epochs: 1,
        ..MlpConfig::default()
    };
    let mut net = GaussianMlp::new(d, t, &cfg, 1)?;
    let train: Vec<usize> = (0..256 * steps).collect();
    let val: Vec<usize> = (n - 256..n).collect();
    net.fit(x.as_ref(), y.as_ref(), &train[..256], &val, &mut rng)?; // warm-up
    let (mut best, mut best_cpu) = (f64::INFINITY, f64::INFINITY);
    for _ in 0..5 {
        let (t0, c0) = (Instant::now(), thread_cpu());
        net.fit(x.as_ref(), y.as_ref(), &train, &val, &mut rng)?;
        best = best.min(t0.elapsed().as_secs_f64() * 1e3 / steps as f64);
        best_cpu = best_cpu.min((thread_cpu() - c0) * 1e3 / steps as f64);
    }
    println!("train step (batch 256, {d}→4×200→{t}, f64, 1 thread): {best:.2} ms wall, {best_cpu:.2} ms thread CPU");

    if std::env::var("TRAIN_ONLY").is_ok() {
        return Ok(());
    }
    for rows in [1_000usize, 10_000, 100_000] {
        let xs = x.as_ref().subrows(0, rows);
        net.predict(xs)?;
        let mut s = f64::INFINITY;
        for _ in 0..(300_000 / rows).max(3) {
            let t0 = Instant::now();
            std::hint::black_box(net.predict(xs)?);
            s = s.min(t0.elapsed().as_secs_f64());
        }
        println!(
            "predict {rows:>6} rows (mean+logvar): {:.3e} rows/s ({:.1} ms), rayon threads {}",
            rows as f64 / s,
            s * 1e3,
            rayon::current_num_threads()
        );
    }

    let ecfg = EnsembleConfig {
        mlp: cfg,
        ..EnsembleConfig::default()
    };
    let mut ens = GaussianEnsemble::new(d, t, &ecfg, 2)?;
    let t0 = Instant::now();
    ens.fit(x.as_ref(), y.as_ref(), &train, &val, &mut rng)?;
    let ms = t0.elapsed().as_secs_f64() * 1e3 / steps as f64;
    println!("ensemble step (7 members in parallel, batch 256 each): {ms:.2} ms");
    Ok(())
}
