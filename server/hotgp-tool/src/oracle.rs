//! `oracle`: evaluate the residual GP alone from explicit parameters (JSON), so tests can
//! compare it with GPyTorch's LMC variational model given the same numbers.

use anyhow::{bail, ensure};
use faer::Mat;
use hotgp_model::kernel::Matern52;
use hotgp_model::likelihood::Noise;
use hotgp_model::lmc::{elbo, GpParams, GpPredictor, Jitter, Layout};
use hotgp_model::variational::Latent;
use serde::{Deserialize, Serialize};

use crate::io::{blocks, read_json, to_mat, write_json};

/// Arguments: `--input` and `--output` JSON paths.
pub type Args = crate::io::JsonPaths;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct LatentIn {
    outputscale: f64,
    lengthscale: Vec<f64>,
    inducing: Vec<Vec<f64>>,
    var_mean: Vec<f64>,
    var_chol: Vec<Vec<f64>>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Input {
    x: Vec<Vec<f64>>,
    y: Option<Vec<Vec<f64>>>,
    num_data: f64,
    latents: Vec<LatentIn>,
    lmc: Vec<Vec<f64>>,
    task_noise: Vec<f64>,
    global_noise: f64,
    #[serde(default)]
    noise_factor: Option<Vec<Vec<f64>>>,
    kzz_jitter: f64,
    #[serde(default)]
    latent_var_jitter: f64,
    output_jitter: f64,
}

#[derive(Serialize)]
struct Output {
    mean: Vec<Vec<f64>>,
    cov_f: Vec<Vec<Vec<f64>>>,
    cov: Vec<Vec<Vec<f64>>>,
    elbo: Option<f64>,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let inp: Input = read_json(&args.input)?;
    let x = to_mat(&inp.x, "x")?;
    let q = inp.latents.len();
    ensure!(q > 0, "no latents");
    let t = inp.task_noise.len();
    let d = x.ncols();
    let m = inp.latents[0].var_mean.len();
    let factor = match &inp.noise_factor {
        Some(rows) => to_mat(rows, "noise_factor")?,
        None => Mat::zeros(t, 0),
    };
    let layout = Layout {
        d,
        t,
        q,
        m,
        r: factor.ncols(),
    };
    // A zero floor: GPyTorch's constrained noise values are passed through as they are.
    let mut params = GpParams::zeros(layout, 0.0);
    for (i, l) in inp.latents.iter().enumerate() {
        ensure!(l.lengthscale.len() == d && l.var_mean.len() == m, "latent {i}: sizes");
        let z = to_mat(&l.inducing, "inducing")?;
        let c = to_mat(&l.var_chol, "var_chol")?;
        ensure!(
            z.nrows() == m && z.ncols() == d && c.nrows() == m && c.ncols() == m,
            "latent {i}: shapes"
        );
        let lat = Latent {
            kernel: Matern52 {
                scale: l.outputscale,
                lengthscale: l.lengthscale.clone(),
            },
            z,
            m: l.var_mean.clone(),
            c,
        };
        params.set_latent(i, &lat);
    }
    let a = to_mat(&inp.lmc, "lmc")?;
    ensure!(a.nrows() == q && a.ncols() == t, "lmc must be Q × T");
    params.set_mix(&a);
    params.set_noise(&Noise {
        task: inp.task_noise.clone(),
        global: inp.global_noise,
        factor,
    });
    let jitter = Jitter {
        kzz: inp.kzz_jitter,
        max: inp.kzz_jitter,
        latent: inp.latent_var_jitter,
        output: inp.output_jitter,
    };
    let predictor = GpPredictor::new(&params, jitter)?;
    let p = predictor.predict(x.as_ref());
    let (mean, cov) = blocks(&p);
    let noise = params.noise().covariance();
    let cov_f = cov
        .iter()
        .map(|c| {
            (0..t)
                .map(|i| (0..t).map(|j| c[i][j] - noise[(i, j)]).collect())
                .collect()
        })
        .collect();
    let elbo_value = match &inp.y {
        Some(rows) => {
            let y = to_mat(rows, "y")?;
            if y.nrows() != x.nrows() || y.ncols() != t {
                bail!("y must be N × T");
            }
            Some(elbo(&params, x.as_ref(), y.as_ref(), inp.num_data, jitter, None)?.elbo)
        }
        None => None,
    };
    write_json(
        &args.output,
        &Output {
            mean,
            cov_f,
            cov,
            elbo: elbo_value,
        },
    )
}
