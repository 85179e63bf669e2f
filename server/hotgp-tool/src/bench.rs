//! `bench`: timings of this crate at HalfCheetah sizes, printed as JSON.
//!
//! The reference code's layout (one `K_ZZ` Cholesky per point and latent) is measured in
//! the same run as a baseline; GPyTorch figures come from `bench/gpytorch_bench.py`, and
//! `bench/report.py` prints the ratios.

use std::path::PathBuf;
use std::time::Instant;

use faer::Mat;
use hotgp_model::kernel::Matern52;
use hotgp_model::likelihood::Noise;
use hotgp_model::linalg::{cholesky_jittered, solve_lower};
use hotgp_model::lmc::{elbo_in, ElboWorkspace, GpParams, GpPredictor, Jitter, Layout};
use hotgp_model::model::{Dims, HotGpModel, ModelConfig};
use hotgp_model::normalize::Transitions;
use hotgp_model::optim::Adam;
use hotgp_model::sampling::{draw, RewardScale, Rule};
use hotgp_model::variational::Latent;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

#[derive(clap::Args)]
pub struct Args {
    /// Input dimension D.
    #[arg(long, default_value_t = 23)]
    d: usize,
    /// Outputs T (= latents Q).
    #[arg(long, default_value_t = 18)]
    t: usize,
    /// Inducing points per latent M.
    #[arg(long, default_value_t = 100)]
    m: usize,
    /// Prediction batch.
    #[arg(long, default_value_t = 1000)]
    batch: usize,
    /// ELBO minibatch.
    #[arg(long, default_value_t = 256)]
    elbo_batch: usize,
    /// Transitions for the whole-refit timing (0 skips it).
    #[arg(long, default_value_t = 20000)]
    refit_n: usize,
    /// Which parts to run, comma-separated: pred,ref,elbo,refit.
    #[arg(long, default_value = "pred,ref,elbo,refit")]
    parts: String,
    /// Write the JSON here as well as to stdout.
    #[arg(long)]
    out: Option<PathBuf>,
}

#[derive(Serialize, Default)]
struct Results {
    d: usize,
    t: usize,
    m: usize,
    batch: usize,
    threads: usize,
    rust_pred_tps: Option<f64>,
    rust_pred_ms: Option<f64>,
    rust_reference_layout_tps: Option<f64>,
    rust_elbo_step_ms: Option<f64>,
    rust_refit_nn_s: Option<f64>,
    rust_refit_gp_s: Option<f64>,
    rust_refit_total_s: Option<f64>,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn random_params(l: Layout, rng: &mut ChaCha8Rng) -> GpParams {
    let mut p = GpParams::zeros(l, 1e-4);
    for q in 0..l.q {
        let lat = Latent {
            kernel: Matern52 {
                scale: 1.0,
                lengthscale: vec![(l.d as f64).sqrt(); l.d],
            },
            z: Mat::from_fn(l.m, l.d, |_, _| rng.random::<f64>() * 2.0 - 1.0),
            m: (0..l.m).map(|_| rng.random::<f64>() - 0.5).collect(),
            c: Mat::from_fn(l.m, l.m, |i, j| {
                if i == j {
                    0.5
                } else if i > j {
                    0.01
                } else {
                    0.0
                }
            }),
        };
        p.set_latent(q, &lat);
    }
    p.set_mix(&Mat::from_fn(l.q, l.t, |_, _| rng.random::<f64>() - 0.5));
    p.set_noise(&Noise {
        task: vec![0.1; l.t],
        global: 0.01,
        factor: Mat::zeros(l.t, l.r),
    });
    p
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let parts: Vec<&str> = args.parts.split(',').map(str::trim).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let l = Layout {
        d: args.d,
        t: args.t,
        q: args.t,
        m: args.m,
        r: 0,
    };
    let params = random_params(l, &mut rng);
    let jit = Jitter {
        kzz: 1e-6,
        max: 1e-2,
        latent: 0.0,
        output: 0.0,
    };
    let mut res = Results {
        d: args.d,
        t: args.t,
        m: args.m,
        batch: args.batch,
        threads: rayon::current_num_threads(),
        ..Default::default()
    };
    let x = Mat::<f64>::from_fn(args.batch, args.d, |_, _| rng.random::<f64>() * 2.0 - 1.0);
    let rule = Rule::HotGp {
        q_lo: 0.5,
        q_hi: 1.0,
        sample_state: false,
        reward_scale: RewardScale::StdDev,
    };
    if parts.contains(&"pred") {
        let predictor = GpPredictor::new(&params, jit)?;
        let mut times = Vec::new();
        for rep in 0..15 {
            let t0 = Instant::now();
            let p = predictor.predict(x.as_ref());
            let y = draw(&rule, &p, None, &mut rng)?;
            std::hint::black_box(y);
            if rep >= 3 {
                times.push(t0.elapsed().as_secs_f64());
            }
        }
        let s = median(times);
        res.rust_pred_ms = Some(s * 1e3);
        res.rust_pred_tps = Some(args.batch as f64 / s);
    }
    if parts.contains(&"ref") {
        // One Cholesky of K_ZZ per (point, latent), as the reference's layout does.
        let nref = 20.min(args.batch);
        let latents: Vec<Latent> = (0..l.q).map(|q| params.latent(q)).collect();
        let t0 = Instant::now();
        let mut acc = 0.0;
        for i in 0..nref {
            let xi = x.subrows(i, 1);
            for lat in &latents {
                let kzz = lat.kernel.matrix(lat.z.as_ref(), lat.z.as_ref(), true).k;
                let ch = cholesky_jittered(kzz.as_ref(), jit.kzz, jit.max)?;
                let mut w = lat.kernel.matrix_only(lat.z.as_ref(), xi);
                solve_lower(ch.l.as_ref(), &mut w);
                acc += (0..l.m).map(|k| w[(k, 0)] * lat.m[k]).sum::<f64>();
            }
        }
        std::hint::black_box(acc);
        res.rust_reference_layout_tps = Some(nref as f64 / t0.elapsed().as_secs_f64());
    }
    if parts.contains(&"elbo") {
        let y = Mat::<f64>::from_fn(args.elbo_batch, args.t, |_, _| rng.random::<f64>() - 0.5);
        let xb = x.subrows(0, args.elbo_batch.min(args.batch)).to_owned();
        let mut p = params.clone();
        let mut adam = Adam::new(l.len(), 5e-3);
        let mut grad = vec![0.0; l.len()];
        let mut times = Vec::new();
        // As the fit loop does: buffers kept across steps.
        let mut ws = ElboWorkspace::default();
        for rep in 0..25 {
            let t0 = Instant::now();
            elbo_in(&mut ws, &p, xb.as_ref(), y.as_ref(), 1000.0, jit, Some(&mut grad))?;
            adam.step(&mut p.flat, &grad);
            if rep >= 5 {
                times.push(t0.elapsed().as_secs_f64());
            }
        }
        res.rust_elbo_step_ms = Some(median(times) * 1e3);
    }
    if parts.contains(&"refit") && args.refit_n > 0 {
        let (ds, da) = (args.t - 1, args.d + 1 - args.t);
        let data = synthetic(args.refit_n, ds, da, &mut rng);
        let mut model = HotGpModel::new(Dims { state: ds, action: da }, ModelConfig::default())?;
        let rep = model.fit(&data)?;
        res.rust_refit_nn_s = Some(rep.seconds_mean);
        res.rust_refit_gp_s = Some(rep.seconds_gp);
        res.rust_refit_total_s = Some(rep.seconds);
    }
    let text = serde_json::to_string_pretty(&res)?;
    println!("{text}");
    if let Some(path) = args.out {
        std::fs::write(path, text)?;
    }
    Ok(())
}

/// Smooth synthetic dynamics with correlated noise (the same generator as
/// `bench/gpytorch_bench.py`'s refit part is not required: only sizes matter here).
fn synthetic(n: usize, ds: usize, da: usize, rng: &mut ChaCha8Rng) -> Transitions {
    let states = Mat::<f64>::from_fn(n, ds, |_, _| rng.random::<f64>() * 2.0 - 1.0);
    let actions = Mat::<f64>::from_fn(n, da, |_, _| rng.random::<f64>() * 2.0 - 1.0);
    let next_states = Mat::<f64>::from_fn(n, ds, |i, j| {
        states[(i, j)]
            + 0.1 * (states[(i, (j + 1) % ds)] + actions[(i, j % da)]).sin()
            + 0.01 * (rng.random::<f64>() - 0.5)
    });
    let rewards = (0..n)
        .map(|i| next_states[(i, 0)] - 0.1 * actions[(i, 0)].powi(2))
        .collect();
    Transitions {
        states,
        actions,
        next_states,
        rewards,
    }
}
