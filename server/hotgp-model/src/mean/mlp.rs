//! The Gaussian MLP: architecture, initialization, prediction and snapshots.
//! Training is in `train.rs`.

use candle_core::{Device, Tensor};
use faer::{Mat, MatRef, Par};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::matmul::clear_upper_registers;
use super::ops::{Linear, Silu, SoftClamp};
use super::MlpConfig;
use crate::optim::Adam;
use crate::ModelError;

/// Most rows per forward pass in [`GaussianMlp::predict`].
const PREDICT_CHUNK: usize = 256;
/// Tensors with this many values or more go to candle's parallel element-wise kernels
/// (`PAR_ELEMWISE_MIN` in candle-core 0.11.1 `cpu_backend/utils.rs`).
const PAR_ELEMWISE_MIN: usize = 64 * 1024 - 1;

/// Mean and log-variance at `n` inputs, each `n × T`.
pub type MeanLogVar = (Mat<f64>, Mat<f64>);

/// MLP `D → layers × hidden (SiLU) → (μ, log σ²)` of a heteroscedastic Gaussian over `T`
/// outputs, with its Adam state (kept across fits for warm starts).
///
/// Parameters live in one flat `f64` vector: for each linear layer (hidden layers, then
/// the mean head, then the log-variance head) its `fan_in × fan_out` weight, row-major,
/// followed by its `fan_out` bias; a layer computes `h · W + b`.
#[derive(Clone)]
pub struct GaussianMlp {
    pub(crate) cfg: MlpConfig,
    pub(crate) d_in: usize,
    pub(crate) d_out: usize,
    /// `(fan_in, fan_out)` of each linear layer.
    pub(crate) shapes: Vec<(usize, usize)>,
    pub(crate) params: Vec<f64>,
    pub(crate) adam: Adam,
    /// `params` as tensors `[W0, b0, W1, b1, …]`, used by prediction.
    cache: Vec<Tensor>,
}

impl std::fmt::Debug for GaussianMlp {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GaussianMlp")
            .field("shapes", &self.shapes)
            .field("adam_step", &self.adam.step)
            .finish_non_exhaustive()
    }
}

/// What one [`GaussianMlp::fit`] did.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MlpReport {
    /// Epochs run.
    pub epochs: usize,
    /// Epoch whose weights were kept (0: none improved, the starting weights were kept).
    pub best_epoch: usize,
    /// Validation MSE of the mean head before the first epoch.
    pub initial_val_mse: f64,
    /// Validation MSE of the kept weights.
    pub best_val_mse: f64,
    /// Mean training NLL of each epoch (weighted by batch size).
    pub train_loss: Vec<f64>,
    /// Validation MSE after each epoch.
    pub val_mse: Vec<f64>,
    /// Wall-clock seconds of the fit.
    pub seconds: f64,
}

/// Serializable state of a [`GaussianMlp`]: weights and Adam state.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MlpParams {
    /// Input dimension `D`.
    pub d_in: usize,
    /// Output dimension `T`.
    pub d_out: usize,
    /// `(fan_in, fan_out)` of each linear layer: hidden layers, mean head, log-variance head.
    pub shapes: Vec<(usize, usize)>,
    /// All weights and biases, in the layout documented on [`GaussianMlp`].
    pub weights: Vec<f64>,
    /// Adam first moments (same layout as `weights`).
    pub adam_m: Vec<f64>,
    /// Adam second moments (same layout as `weights`).
    pub adam_v: Vec<f64>,
    /// Adam steps taken.
    pub adam_step: u64,
}

fn invalid(name: &'static str, reason: impl Into<String>) -> ModelError {
    ModelError::InvalidParameter {
        name,
        reason: reason.into(),
    }
}

fn layer_shapes(d_in: usize, d_out: usize, cfg: &MlpConfig) -> Vec<(usize, usize)> {
    let mut s = Vec::with_capacity(cfg.layers + 2);
    let mut fan_in = d_in;
    for _ in 0..cfg.layers {
        s.push((fan_in, cfg.hidden));
        fan_in = cfg.hidden;
    }
    s.push((fan_in, d_out));
    s.push((fan_in, d_out));
    s
}

impl MlpConfig {
    /// Reject settings no network for `d_in` inputs and `d_out` outputs can be built or
    /// trained with.
    pub fn validate(&self, d_in: usize, d_out: usize) -> Result<(), ModelError> {
        if d_in == 0 || d_out == 0 {
            return Err(invalid("d_in/d_out", "must be positive"));
        }
        if self.hidden == 0 || self.layers == 0 || self.batch_size == 0 {
            return Err(invalid("hidden/layers/batch_size", "must be positive"));
        }
        if self.min_logvar.partial_cmp(&self.max_logvar) != Some(std::cmp::Ordering::Less) {
            return Err(invalid("min_logvar", "must be below max_logvar"));
        }
        if !(0.0..=1.0).contains(&self.nll_beta) {
            return Err(invalid("nll_beta", "must lie in [0, 1]"));
        }
        Ok(())
    }
}

/// The reference soft clamp: `lv ← max − softplus(max − lv)`, then
/// `lv ← min + softplus(lv − min)`. The result lies in `[min, max + log(1 + e^{min−max})]`.
pub(crate) fn soft_clamp(lv: &Tensor, min: f64, max: f64) -> candle_core::Result<Tensor> {
    lv.apply_op1(SoftClamp { min, max })
}

/// Rows `rows` of `x` as a row-major `rows.len() × ncols` tensor.
pub(crate) fn gather(x: MatRef<'_, f64>, rows: impl ExactSizeIterator<Item = usize>) -> candle_core::Result<Tensor> {
    let (n, d) = (rows.len(), x.ncols());
    let mut buf = Vec::with_capacity(n * d);
    for i in rows {
        buf.extend((0..d).map(|j| x[(i, j)]));
    }
    Tensor::from_vec(buf, (n, d), &Device::Cpu)
}

/// Copies row-major rows `v` into `out` from row `r0` on.
fn fill(out: &mut Mat<f64>, r0: usize, v: &[f64]) {
    let k = out.ncols();
    for (i, row) in v.chunks_exact(k).enumerate() {
        for (j, &val) in row.iter().enumerate() {
            out[(r0 + i, j)] = val;
        }
    }
}

impl GaussianMlp {
    /// A freshly initialized network for `d_in` inputs and `d_out` outputs: weights drawn
    /// from a normal truncated at ±2σ, σ = 1/(2·√fan_in), biases 0, from `seed`.
    pub fn new(d_in: usize, d_out: usize, cfg: &MlpConfig, seed: u64) -> Result<Self, ModelError> {
        cfg.validate(d_in, d_out)?;
        let shapes = layer_shapes(d_in, d_out, cfg);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut params = Vec::new();
        for &(fi, fo) in &shapes {
            let sigma = 1.0 / (2.0 * (fi as f64).sqrt());
            for _ in 0..fi * fo {
                let z = loop {
                    let z: f64 = rng.sample(StandardNormal);
                    if z.abs() <= 2.0 {
                        break z;
                    }
                };
                params.push(sigma * z);
            }
            params.extend(std::iter::repeat_n(0.0, fo));
        }
        let adam = Adam::new(params.len(), cfg.lr);
        Self::assemble(cfg.clone(), d_in, d_out, shapes, params, adam)
    }

    fn assemble(
        cfg: MlpConfig,
        d_in: usize,
        d_out: usize,
        shapes: Vec<(usize, usize)>,
        params: Vec<f64>,
        adam: Adam,
    ) -> Result<Self, ModelError> {
        let mut s = Self {
            cfg,
            d_in,
            d_out,
            shapes,
            params,
            adam,
            cache: Vec::new(),
        };
        s.refresh()?;
        Ok(s)
    }

    /// Input dimension `D`.
    pub fn d_in(&self) -> usize {
        self.d_in
    }

    /// Output dimension `T`.
    pub fn d_out(&self) -> usize {
        self.d_out
    }

    /// The configuration the network was built and is trained with.
    pub fn config(&self) -> &MlpConfig {
        &self.cfg
    }

    /// `(offset, shape)` of each parameter tensor `[W0, b0, W1, b1, …]` in `params`.
    pub(crate) fn blocks(&self) -> Vec<(usize, Vec<usize>)> {
        let mut off = 0;
        let mut out = Vec::with_capacity(2 * self.shapes.len());
        for &(fi, fo) in &self.shapes {
            out.push((off, vec![fi, fo]));
            out.push((off + fi * fo, vec![fo]));
            off += fi * fo + fo;
        }
        out
    }

    /// Rebuilds the prediction tensors from `params` (after any change to them).
    pub(crate) fn refresh(&mut self) -> Result<(), ModelError> {
        self.cache = self
            .blocks()
            .into_iter()
            .map(|(off, shape)| {
                let len: usize = shape.iter().product();
                Tensor::from_slice(&self.params[off..off + len], shape, &Device::Cpu)
            })
            .collect::<candle_core::Result<_>>()?;
        Ok(())
    }

    /// Forward pass with parameter tensors `ts` (see [`Self::blocks`]); the log-variance
    /// head (soft-clamped) only if `with_lv`.
    pub(crate) fn forward(
        &self,
        ts: &[Tensor],
        x: &Tensor,
        par: Par,
        with_lv: bool,
    ) -> candle_core::Result<(Tensor, Option<Tensor>)> {
        let l = self.shapes.len() - 2;
        let mut h = x.clone();
        let lin = |h: &Tensor, i: usize| h.apply_op3(&ts[2 * i], &ts[2 * i + 1], Linear { par });
        for i in 0..l {
            h = lin(&h, i)?.apply_op1(Silu)?;
        }
        let mu = lin(&h, l)?;
        let lv = if with_lv {
            let raw = lin(&h, l + 1)?;
            Some(soft_clamp(&raw, self.cfg.min_logvar, self.cfg.max_logvar)?)
        } else {
            None
        };
        Ok((mu, lv))
    }

    fn check_input(&self, x: MatRef<'_, f64>) -> Result<(), ModelError> {
        if x.ncols() != self.d_in {
            return Err(ModelError::Dimension {
                what: "x columns",
                expected: self.d_in,
                got: x.ncols(),
            });
        }
        Ok(())
    }

    /// Forward pass of rows `r0..r0 + nr` of `x` on this thread; row-major outputs.
    fn run_chunk(
        &self,
        x: MatRef<'_, f64>,
        r0: usize,
        nr: usize,
        with_lv: bool,
    ) -> Result<(Vec<f64>, Option<Vec<f64>>), ModelError> {
        clear_upper_registers();
        let xt = gather(x, r0..r0 + nr)?;
        let (mu, lv) = self.forward(&self.cache, &xt, Par::Seq, with_lv)?;
        let lv = lv.map(|t| t.flatten_all()?.to_vec1::<f64>()).transpose()?;
        Ok((mu.flatten_all()?.to_vec1::<f64>()?, lv))
    }

    fn run(&self, x: MatRef<'_, f64>, with_lv: bool) -> Result<(Mat<f64>, Option<Mat<f64>>), ModelError> {
        self.check_input(x)?;
        let (n, t) = (x.nrows(), self.d_out);
        // Chunks small enough that candle's element-wise kernels stay single-threaded
        // (they hand tensors of ≥ 64k values to a spinning pool of their own); the
        // chunks themselves are spread over the rayon pool.
        let widest = self.shapes.iter().map(|s| s.1).max().unwrap_or(1).max(1);
        let chunk = (PAR_ELEMWISE_MIN / widest).clamp(1, PREDICT_CHUNK);
        let starts: Vec<usize> = (0..n).step_by(chunk).collect();
        let parts: Vec<(Vec<f64>, Option<Vec<f64>>)> = if starts.len() > 1 {
            starts
                .par_iter()
                .map(|&r0| self.run_chunk(x, r0, chunk.min(n - r0), with_lv))
                .collect::<Result<_, _>>()?
        } else {
            starts
                .iter()
                .map(|&r0| self.run_chunk(x, r0, n - r0, with_lv))
                .collect::<Result<_, _>>()?
        };
        let mut mean = Mat::zeros(n, t);
        let mut logvar = with_lv.then(|| Mat::zeros(n, t));
        for (&r0, (mu, lv)) in starts.iter().zip(&parts) {
            fill(&mut mean, r0, mu);
            if let (Some(out), Some(lv)) = (logvar.as_mut(), lv) {
                fill(out, r0, lv);
            }
        }
        Ok((mean, logvar))
    }

    /// Mean and (soft-clamped) log-variance, each `n × T`, at the rows of `x` (`n × D`).
    /// Runs in chunks of 256 rows (fewer if a layer is wider than 255), each on one
    /// thread, the chunks spread over the global rayon pool.
    pub fn predict(&self, x: MatRef<'_, f64>) -> Result<MeanLogVar, ModelError> {
        let (mean, lv) = self.run(x, true)?;
        let lv = lv.ok_or_else(|| ModelError::Network("log-variance head missing".into()))?;
        Ok((mean, lv))
    }

    /// Mean head only (`n × T`), skipping the log-variance head.
    pub fn predict_mean(&self, x: MatRef<'_, f64>) -> Result<Mat<f64>, ModelError> {
        Ok(self.run(x, false)?.0)
    }

    /// The network's weights and optimizer state, for a snapshot.
    pub fn to_params(&self) -> MlpParams {
        MlpParams {
            d_in: self.d_in,
            d_out: self.d_out,
            shapes: self.shapes.clone(),
            weights: self.params.clone(),
            adam_m: self.adam.moments().0.to_vec(),
            adam_v: self.adam.moments().1.to_vec(),
            adam_step: self.adam.step,
        }
    }

    /// Rebuilds a network from [`Self::to_params`]; `cfg` must describe the same
    /// architecture (its training settings apply from now on).
    pub fn from_params(p: MlpParams, cfg: &MlpConfig) -> Result<Self, ModelError> {
        cfg.validate(p.d_in, p.d_out)?;
        let shapes = layer_shapes(p.d_in, p.d_out, cfg);
        if shapes != p.shapes {
            return Err(ModelError::Snapshot(format!(
                "layer shapes {:?} do not match the configuration {:?}",
                p.shapes, shapes
            )));
        }
        let n: usize = shapes.iter().map(|&(fi, fo)| fi * fo + fo).sum();
        for (what, len) in [
            ("weights", p.weights.len()),
            ("adam_m", p.adam_m.len()),
            ("adam_v", p.adam_v.len()),
        ] {
            if len != n {
                return Err(ModelError::Snapshot(format!("{what} has {len} values, expected {n}")));
            }
        }
        let adam = Adam::from_moments(p.adam_m, p.adam_v, p.adam_step, cfg.lr);
        Self::assemble(cfg.clone(), p.d_in, p.d_out, shapes, p.weights, adam)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small_cfg() -> MlpConfig {
        MlpConfig {
            hidden: 16,
            layers: 2,
            ..MlpConfig::default()
        }
    }

    fn inputs(n: usize, d: usize, seed: u64) -> Mat<f64> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        Mat::from_fn(n, d, |_, _| rng.sample::<f64, _>(StandardNormal))
    }

    #[test]
    fn soft_clamp_bounds_extreme_preactivations() -> Result<(), ModelError> {
        let (min, max) = (-10.0, 0.5);
        let raw = [
            -1e300,
            -1e6,
            -50.0,
            -10.0,
            0.0,
            0.5,
            3.0,
            1e6,
            1e300,
            f64::INFINITY,
            f64::NEG_INFINITY,
        ];
        let t = Tensor::from_slice(&raw, raw.len(), &Device::Cpu)?;
        let out = soft_clamp(&t, min, max)?.to_vec1::<f64>()?;
        // The double softplus of the reference overshoots max by at most log(1 + e^{min−max}).
        let top = max + (min - max).exp().ln_1p() + 1e-12;
        for (&r, &o) in raw.iter().zip(&out) {
            assert!(o.is_finite() && (min..=top).contains(&o), "clamp({r}) = {o}");
        }
        assert!((out[0] - min).abs() < 1e-12 && (out[8] - top).abs() < 1e-12);
        // Elsewhere it is the reference formula, evaluated independently here.
        let sp = |t: f64| (1.0 + t.exp()).ln();
        for (&r, &o) in raw.iter().zip(&out).skip(2).take(5) {
            let expect = min + sp(max - sp(max - r) - min);
            assert!((o - expect).abs() < 1e-12, "clamp({r}) = {o}, expected {expect}");
        }
        Ok(())
    }

    #[test]
    fn init_is_truncated_normal_and_seeded() -> Result<(), ModelError> {
        let cfg = MlpConfig::default();
        let a = GaussianMlp::new(23, 36, &cfg, 7)?;
        let b = GaussianMlp::new(23, 36, &cfg, 7)?;
        let c = GaussianMlp::new(23, 36, &cfg, 8)?;
        assert_eq!(a.params, b.params);
        assert_ne!(a.params, c.params);
        // First layer: σ = 1/(2√23), all within ±2σ, empirical std of a ±2σ truncated
        // normal is 0.88σ; biases are 0.
        let sigma = 1.0 / (2.0 * 23f64.sqrt());
        let w = &a.params[..23 * 200];
        assert!(w.iter().all(|v| v.abs() <= 2.0 * sigma));
        let sd = (w.iter().map(|v| v * v).sum::<f64>() / w.len() as f64).sqrt();
        assert!((sd / sigma - 0.88).abs() < 0.03, "sd/σ = {}", sd / sigma);
        assert!(a.params[23 * 200..23 * 200 + 200].iter().all(|&v| v == 0.0));
        let x = inputs(300, 23, 1);
        let (pa, la) = a.predict(x.as_ref())?;
        let (pb, lb) = b.predict(x.as_ref())?;
        assert!(pa == pb && la == lb);
        assert!(pa != c.predict_mean(x.as_ref())?);
        Ok(())
    }

    #[test]
    fn predict_is_chunk_independent_and_mean_matches() -> Result<(), ModelError> {
        let net = GaussianMlp::new(3, 2, &small_cfg(), 3)?;
        let x = inputs(PREDICT_CHUNK + 700, 3, 2);
        let (mu, lv) = net.predict(x.as_ref())?;
        assert_eq!(net.predict_mean(x.as_ref())?, mu);
        // Rows predicted one at a time (sequential GEMM) agree with the big batch.
        for i in [0, 17, PREDICT_CHUNK - 1, PREDICT_CHUNK, PREDICT_CHUNK + 699] {
            let (m1, l1) = net.predict(x.as_ref().subrows(i, 1))?;
            for j in 0..2 {
                assert!((m1[(0, j)] - mu[(i, j)]).abs() < 1e-12);
                assert!((l1[(0, j)] - lv[(i, j)]).abs() < 1e-12);
            }
        }
        assert!(net.predict(inputs(4, 5, 0).as_ref()).is_err());
        Ok(())
    }

    #[test]
    fn snapshot_round_trip_is_bit_exact_and_keeps_adam_state() -> Result<(), ModelError> {
        let cfg = small_cfg();
        let x = inputs(400, 3, 5);
        let y = Mat::from_fn(400, 2, |i, j| (x[(i, 0)] + j as f64 * x[(i, 1)]).sin());
        let mut net = GaussianMlp::new(3, 2, &cfg, 11)?;
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let (tr, va) = super::super::stable_split_train_val(400, 0.2, 0);
        net.fit(x.as_ref(), y.as_ref(), &tr, &va, &mut rng)?;
        assert!(net.adam.step > 0);
        let bytes = postcard::to_allocvec(&net.to_params()).map_err(|e| ModelError::Snapshot(e.to_string()))?;
        let p: MlpParams = postcard::from_bytes(&bytes).map_err(|e| ModelError::Snapshot(e.to_string()))?;
        let mut back = GaussianMlp::from_params(p, &cfg)?;
        assert!(net.predict(x.as_ref())? == back.predict(x.as_ref())?);
        // Warm start survives the restart: both continue identically.
        let mut r1 = ChaCha8Rng::seed_from_u64(9);
        let mut r2 = ChaCha8Rng::seed_from_u64(9);
        let a = net.fit(x.as_ref(), y.as_ref(), &tr, &va, &mut r1)?;
        let b = back.fit(x.as_ref(), y.as_ref(), &tr, &va, &mut r2)?;
        assert_eq!(a.val_mse, b.val_mse);
        assert_eq!(net.params, back.params);
        // A snapshot that does not fit the configuration is refused.
        let wrong = MlpConfig { hidden: 8, ..cfg };
        assert!(GaussianMlp::from_params(net.to_params(), &wrong).is_err());
        Ok(())
    }
}
