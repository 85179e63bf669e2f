//! Training of [`GaussianMlp`]: the NLL, Adam steps, and epochs with early stopping.

use std::time::Instant;

use candle_core::{Device, Tensor, Var};
use faer::{Mat, MatRef, Par};
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

use super::mlp::{gather, GaussianMlp, MlpReport};
use super::MlpConfig;
use crate::ModelError;

/// Smallest half-batch worth a second thread.
const MIN_SPLIT_ROWS: usize = 64;

/// Heteroscedastic Gaussian NLL without ½ and 2π, β-weighted (Seitzer et al., ICLR 2022):
/// mean over rows and outputs of `sg(e^{β·lv}) · ((μ − y)² · e^{−lv} + lv)`, `sg` stopping
/// the gradient. β = 0 is the plain NLL, whose mean gradient is scaled by 1/σ², so an
/// output the network first explains as noise stops being learned; β = 0.5 undoes half of
/// that scaling.
pub(crate) fn nll(mu: &Tensor, lv: &Tensor, y: &Tensor, beta: f64) -> candle_core::Result<Tensor> {
    let d2 = (mu - y)?.sqr()?;
    let per = ((d2 * lv.neg()?.exp()?)? + lv)?;
    if beta == 0.0 {
        return per.mean_all();
    }
    let w = (lv.detach() * beta)?.exp()?;
    (per * w)?.mean_all()
}

/// Checks shapes, index ranges and finiteness of the rows a fit will read.
pub(crate) fn check_data(
    d_in: usize,
    d_out: usize,
    x: MatRef<'_, f64>,
    y: MatRef<'_, f64>,
    train: &[usize],
    val: &[usize],
) -> Result<(), ModelError> {
    if x.ncols() != d_in {
        return Err(ModelError::Dimension {
            what: "x columns",
            expected: d_in,
            got: x.ncols(),
        });
    }
    if y.ncols() != d_out {
        return Err(ModelError::Dimension {
            what: "y columns",
            expected: d_out,
            got: y.ncols(),
        });
    }
    if y.nrows() != x.nrows() {
        return Err(ModelError::Dimension {
            what: "y rows",
            expected: x.nrows(),
            got: y.nrows(),
        });
    }
    if train.is_empty() {
        return Err(ModelError::NotEnoughData { needed: 1, have: 0 });
    }
    for &i in train.iter().chain(val) {
        if i >= x.nrows() {
            return Err(ModelError::InvalidParameter {
                name: "train/val index",
                reason: format!("{i} out of range for {} rows", x.nrows()),
            });
        }
        if (0..d_in).any(|j| !x[(i, j)].is_finite()) {
            return Err(ModelError::NonFinite { what: "x" });
        }
        if (0..d_out).any(|j| !y[(i, j)].is_finite()) {
            return Err(ModelError::NonFinite { what: "y" });
        }
    }
    Ok(())
}

/// The validation rows of one fit, gathered once.
pub(crate) struct ValSet {
    x: Mat<f64>,
    y: Mat<f64>,
}

impl ValSet {
    /// Rows `rows` of `x` and `y`.
    pub fn new(x: MatRef<'_, f64>, y: MatRef<'_, f64>, rows: &[usize]) -> Self {
        Self {
            x: Mat::from_fn(rows.len(), x.ncols(), |i, j| x[(rows[i], j)]),
            y: Mat::from_fn(rows.len(), y.ncols(), |i, j| y[(rows[i], j)]),
        }
    }
}

/// The reference's early-stopping rule over one score per model: an epoch improves if
/// any model's `(best − new) / |best|` exceeds the threshold; then every best becomes the
/// element-wise minimum and the patience counter resets.
pub(crate) struct EarlyStop {
    best: Vec<f64>,
    since: usize,
    patience: usize,
    threshold: f64,
}

impl EarlyStop {
    /// Baseline `initial` (the scores before the first epoch).
    pub fn new(initial: &[f64], cfg: &MlpConfig) -> Self {
        Self {
            best: initial.to_vec(),
            since: 0,
            patience: cfg.patience,
            threshold: cfg.min_rel_improvement,
        }
    }

    /// Records an epoch's scores; true if it improved.
    pub fn update(&mut self, scores: &[f64]) -> bool {
        let improved = self
            .best
            .iter()
            .zip(scores)
            .any(|(&b, &s)| (b - s) / b.abs() > self.threshold);
        if improved {
            for (b, &s) in self.best.iter_mut().zip(scores) {
                *b = b.min(s);
            }
            self.since = 0;
        } else {
            self.since += 1;
        }
        improved
    }

    /// True once `patience` epochs in a row did not improve.
    pub fn done(&self) -> bool {
        self.since >= self.patience
    }
}

impl GaussianMlp {
    /// Loss and its autograd gradient w.r.t. the flat parameters on one batch.
    pub(crate) fn loss_and_grad(&self, xb: &Tensor, yb: &Tensor) -> Result<(f64, Vec<f64>), ModelError> {
        let blocks = self.blocks();
        let vars = blocks
            .iter()
            .map(|(off, shape)| {
                let len: usize = shape.iter().product();
                Var::from_slice(&self.params[*off..*off + len], shape.clone(), &Device::Cpu)
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
        let (mu, lv) = self.forward(&ts, xb, Par::Seq, true)?;
        let lv = lv.ok_or_else(|| ModelError::Network("log-variance head missing".into()))?;
        let loss = nll(&mu, &lv, yb, self.cfg.nll_beta)?;
        let grads = loss.backward()?;
        let mut g = vec![0.0; self.params.len()];
        for ((off, _), v) in blocks.iter().zip(&vars) {
            let gv = grads
                .get(v.as_tensor())
                .ok_or_else(|| ModelError::Network("parameter without gradient".into()))?
                .flatten_all()?
                .to_vec1::<f64>()?;
            g[*off..*off + gv.len()].copy_from_slice(&gv);
        }
        Ok((loss.to_scalar::<f64>()?, g))
    }

    /// Loss and gradient on `rows`, split into halves computed on two rayon workers when
    /// the batch is large enough: the loss is a mean over rows, so the row-weighted mean
    /// of the halves is exact, and 128-row GEMMs still run near full speed (one 256-row
    /// batch on one core left the second idle; faer's own split of a 256×200×200 GEMM
    /// gained less).
    fn batch_loss_and_grad(
        &self,
        x: MatRef<'_, f64>,
        y: MatRef<'_, f64>,
        rows: &[usize],
    ) -> Result<(f64, Vec<f64>), ModelError> {
        let one = |r: &[usize]| -> Result<(f64, Vec<f64>), ModelError> {
            let xb = gather(x, r.iter().copied())?;
            let yb = gather(y, r.iter().copied())?;
            self.loss_and_grad(&xb, &yb)
        };
        if rows.len() < 2 * MIN_SPLIT_ROWS || rayon::current_num_threads() < 2 {
            return one(rows);
        }
        let (a, b) = rows.split_at(rows.len() / 2);
        let (ra, rb) = rayon::join(|| one(a), || one(b));
        let ((la, mut ga), (lb, gb)) = (ra?, rb?);
        let (wa, wb) = (a.len() as f64 / rows.len() as f64, b.len() as f64 / rows.len() as f64);
        for (g, h) in ga.iter_mut().zip(&gb) {
            *g = wa * *g + wb * h;
        }
        Ok((wa * la + wb * lb, ga))
    }

    /// One Adam step on the rows `rows`; returns the batch loss before the step.
    pub(crate) fn train_batch(
        &mut self,
        x: MatRef<'_, f64>,
        y: MatRef<'_, f64>,
        rows: &[usize],
    ) -> Result<f64, ModelError> {
        let (loss, grad) = self.batch_loss_and_grad(x, y, rows)?;
        self.adam.step_decayed(&mut self.params, &grad, self.cfg.weight_decay);
        Ok(loss)
    }

    /// MSE of the mean head on a validation set (mean over rows and outputs).
    pub(crate) fn val_mse(&self, v: &ValSet) -> Result<f64, ModelError> {
        let mu = self.predict_mean(v.x.as_ref())?;
        let n = (mu.nrows() * mu.ncols()).max(1) as f64;
        let mut s = 0.0;
        for j in 0..mu.ncols() {
            for i in 0..mu.nrows() {
                let d = mu[(i, j)] - v.y[(i, j)];
                s += d * d;
            }
        }
        Ok(s / n)
    }

    /// MSE of the mean head on rows `rows` of (`x`, `y`), as early stopping scores it.
    pub fn validation_mse(&self, x: MatRef<'_, f64>, y: MatRef<'_, f64>, rows: &[usize]) -> Result<f64, ModelError> {
        self.val_mse(&ValSet::new(x, y, rows))
    }

    /// Trains on rows `train` of (`x`, `y`) in reshuffled minibatches, scoring the mean
    /// head's MSE on rows `val` (on `train` if `val` is empty) after each epoch; stops after
    /// `patience` epochs without a relative improvement over the best score so far (the
    /// baseline being the score before the first epoch) and keeps the best weights (the
    /// starting ones if no epoch improved). Continues from the current weights and Adam
    /// moments; the moments are not rolled back with the weights, as in the reference.
    pub fn fit(
        &mut self,
        x: MatRef<'_, f64>,
        y: MatRef<'_, f64>,
        train: &[usize],
        val: &[usize],
        rng: &mut ChaCha8Rng,
    ) -> Result<MlpReport, ModelError> {
        let start = Instant::now();
        check_data(self.d_in, self.d_out, x, y, train, val)?;
        let vs = ValSet::new(x, y, if val.is_empty() { train } else { val });
        let initial = self.val_mse(&vs)?;
        let mut stop = EarlyStop::new(&[initial], &self.cfg);
        let (mut best_epoch, mut best_params, mut best_score) = (0, self.params.clone(), initial);
        let (mut train_loss, mut val_mse) = (Vec::new(), Vec::new());
        let mut order = train.to_vec();
        for epoch in 1..=self.cfg.max_epochs {
            order.shuffle(rng);
            let mut sum = 0.0;
            for b in order.chunks(self.cfg.batch_size) {
                sum += self.train_batch(x, y, b)? * b.len() as f64;
            }
            self.refresh()?;
            let score = self.val_mse(&vs)?;
            train_loss.push(sum / order.len() as f64);
            val_mse.push(score);
            if stop.update(&[score]) {
                (best_epoch, best_score) = (epoch, score);
                best_params.copy_from_slice(&self.params);
            }
            if stop.done() {
                break;
            }
        }
        self.params = best_params;
        self.refresh()?;
        Ok(MlpReport {
            epochs: val_mse.len(),
            best_epoch,
            initial_val_mse: initial,
            best_val_mse: best_score,
            train_loss,
            val_mse,
            seconds: start.elapsed().as_secs_f64(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mean::stable_split_train_val;
    use rand::{Rng, SeedableRng};
    use rand_distr::StandardNormal;

    fn normal(rng: &mut ChaCha8Rng) -> f64 {
        rng.sample(StandardNormal)
    }

    /// The β-NLL written out in plain Rust from the network's predictions, with the
    /// weights `e^{β·lv}` taken from `frozen` (the stop-gradient of the loss).
    fn frozen_beta_nll(net: &GaussianMlp, x: &Mat<f64>, y: &Mat<f64>, beta: f64, frozen: &Mat<f64>) -> f64 {
        let (mu, lv) = net.predict(x.as_ref()).expect("predict");
        let mut s = 0.0;
        for i in 0..y.nrows() {
            for j in 0..y.ncols() {
                let d = mu[(i, j)] - y[(i, j)];
                s += (beta * frozen[(i, j)]).exp() * (d * d * (-lv[(i, j)]).exp() + lv[(i, j)]);
            }
        }
        s / (y.nrows() * y.ncols()) as f64
    }

    /// Autograd gradient of the (β-)NLL against central differences of the loss written
    /// out independently, the β weights held at their value in the unperturbed network.
    fn check_nll_gradient(beta: f64) -> Result<(), ModelError> {
        let cfg = MlpConfig {
            hidden: 6,
            layers: 2,
            nll_beta: beta,
            ..MlpConfig::default()
        };
        let mut net = GaussianMlp::new(3, 2, &cfg, 1)?;
        let mut rng = ChaCha8Rng::seed_from_u64(42);
        // Random parameters (biases too) so that no gradient is structurally special, and
        // a log-variance bias that puts some outputs near the upper soft bound.
        for p in net.params.iter_mut() {
            *p = 0.6 * normal(&mut rng);
        }
        let blocks = net.blocks();
        let (lv_bias_off, _) = blocks[blocks.len() - 1];
        net.params[lv_bias_off] = 0.8;
        net.refresh()?;
        let x = Mat::from_fn(5, 3, |_, _| normal(&mut rng));
        let y = Mat::from_fn(5, 2, |_, _| normal(&mut rng));
        let xb = gather(x.as_ref(), 0..5)?;
        let yb = gather(y.as_ref(), 0..5)?;
        let (loss, grad) = net.loss_and_grad(&xb, &yb)?;
        let frozen = net.predict(x.as_ref())?.1;
        let direct = frozen_beta_nll(&net, &x, &y, beta, &frozen);
        assert!(
            (loss - direct).abs() <= 1e-12 * direct.abs().max(1.0),
            "loss {loss} vs {direct}"
        );
        let h = 1e-5;
        let mut worst: f64 = 0.0;
        for (off, shape) in &blocks {
            let len: usize = shape.iter().product();
            for _ in 0..4 {
                let i = off + rng.random_range(0..len);
                let p0 = net.params[i];
                net.params[i] = p0 + h;
                net.refresh()?;
                let lp = frozen_beta_nll(&net, &x, &y, beta, &frozen);
                net.params[i] = p0 - h;
                net.refresh()?;
                let lm = frozen_beta_nll(&net, &x, &y, beta, &frozen);
                net.params[i] = p0;
                net.refresh()?;
                let fd = (lp - lm) / (2.0 * h);
                let rel = (fd - grad[i]).abs() / grad[i].abs().max(fd.abs()).max(1e-4);
                assert!(
                    rel <= 1e-6,
                    "beta {beta}, param {i} (block at {off}): autograd {} vs fd {fd}",
                    grad[i]
                );
                worst = worst.max(rel);
            }
        }
        assert!(worst > 0.0);
        Ok(())
    }

    #[test]
    fn two_thread_batch_gradient_equals_one_pass() -> Result<(), ModelError> {
        let cfg = MlpConfig {
            hidden: 16,
            layers: 2,
            ..MlpConfig::default()
        };
        let net = GaussianMlp::new(3, 2, &cfg, 7)?;
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let n = 2 * MIN_SPLIT_ROWS + 9; // odd, so the halves differ in size
        let x = Mat::from_fn(n, 3, |_, _| normal(&mut rng));
        let y = Mat::from_fn(n, 2, |_, _| normal(&mut rng));
        let rows: Vec<usize> = (0..n).rev().collect();
        // Two workers even on a one-core machine, so the split path is the one tested.
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .map_err(|e| ModelError::Network(e.to_string()))?;
        let (l1, g1) = pool.install(|| net.batch_loss_and_grad(x.as_ref(), y.as_ref(), &rows))?;
        let xb = gather(x.as_ref(), rows.iter().copied())?;
        let yb = gather(y.as_ref(), rows.iter().copied())?;
        let (l0, g0) = net.loss_and_grad(&xb, &yb)?;
        assert!((l1 - l0).abs() <= 1e-13 * l0.abs().max(1.0), "loss {l1} vs {l0}");
        let scale = g0.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        for (a, b) in g1.iter().zip(&g0) {
            assert!((a - b).abs() <= 1e-12 * scale, "gradient {a} vs {b}");
        }
        Ok(())
    }

    #[test]
    fn nll_gradient_matches_central_differences() -> Result<(), ModelError> {
        check_nll_gradient(0.0)
    }

    #[test]
    fn beta_nll_gradient_matches_central_differences_with_frozen_weights() -> Result<(), ModelError> {
        check_nll_gradient(0.5)?;
        check_nll_gradient(1.0)
    }

    #[test]
    fn early_stop_rule() {
        let cfg = MlpConfig {
            patience: 2,
            ..MlpConfig::default()
        };
        let mut s = EarlyStop::new(&[1.0], &cfg);
        assert!(!s.update(&[0.995])); // 0.5% is not enough
        assert!(s.update(&[0.98])); // 2% over the baseline 1.0 (not over 0.995)
        assert!(!s.update(&[0.975]));
        assert!(!s.done());
        assert!(!s.update(&[f64::NAN]));
        assert!(s.done());
        // Ensemble: one improving member is enough; bests become element-wise minima.
        let mut e = EarlyStop::new(&[1.0, 1.0], &cfg);
        assert!(e.update(&[0.5, 2.0]));
        assert_eq!(e.best, vec![0.5, 1.0]);
    }

    /// y = (sin(x·w₁), cos(x·w₂)) + noise with σ = 0.2 where x₀ < 0 and 0.6 where x₀ > 0.
    fn synthetic(n: usize, seed: u64) -> (Mat<f64>, Mat<f64>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let x = Mat::from_fn(n, 3, |_, _| normal(&mut rng));
        let y = Mat::from_fn(n, 2, |i, j| {
            let s = if x[(i, 0)] < 0.0 { 0.2 } else { 0.6 };
            let f = if j == 0 {
                (x[(i, 0)] + 0.5 * x[(i, 1)]).sin()
            } else {
                (0.7 * x[(i, 1)] - x[(i, 2)]).cos()
            };
            f + s * normal(&mut rng)
        });
        (x, y)
    }

    #[test]
    fn fits_synthetic_data_with_early_stopping_and_warm_start() -> Result<(), ModelError> {
        let cfg = MlpConfig::default();
        let (x, y) = synthetic(2000, 3);
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let (tr, va) = stable_split_train_val(2000, cfg.val_fraction, 5);
        let mut net = GaussianMlp::new(3, 2, &cfg, 17)?;
        let rep = net.fit(x.as_ref(), y.as_ref(), &tr, &va, &mut rng)?;
        eprintln!(
            "fit: {} epochs, best {} ({} → {}), {:.2}s",
            rep.epochs, rep.best_epoch, rep.initial_val_mse, rep.best_val_mse, rep.seconds
        );
        // Early stopping: stopped by patience, well before the cap, best weights restored.
        assert!(rep.epochs < cfg.max_epochs && rep.best_epoch >= 1);
        assert_eq!(rep.epochs, rep.best_epoch + cfg.patience);
        assert_eq!(rep.val_mse[rep.best_epoch - 1], rep.best_val_mse);
        assert_eq!(net.validation_mse(x.as_ref(), y.as_ref(), &va)?, rep.best_val_mse);
        assert!(rep.val_mse[rep.epochs - 1] != rep.best_val_mse);

        // Held-out accuracy: far better than predicting the mean of y.
        let (xt, yt) = synthetic(2000, 4);
        let (mu, lv) = net.predict(xt.as_ref())?;
        let (mut mse, mut base) = (0.0, 0.0);
        for j in 0..2 {
            let m = (0..2000).map(|i| yt[(i, j)]).sum::<f64>() / 2000.0;
            for i in 0..2000 {
                mse += (mu[(i, j)] - yt[(i, j)]).powi(2);
                base += (yt[(i, j)] - m).powi(2);
            }
        }
        // Noise alone leaves (0.2² + 0.6²)/2 = 0.2 of an MSE ≈ 0.7 baseline.
        assert!(mse < 0.4 * base, "mse {} vs baseline {}", mse / 4000.0, base / 4000.0);
        // Learned variance tracks the noise in the two regions (away from the jump at 0).
        for (lo, var) in [(true, 0.2f64.powi(2)), (false, 0.6f64.powi(2))] {
            let sel: Vec<usize> = (0..2000)
                .filter(|&i| xt[(i, 0)].abs() > 0.5 && (xt[(i, 0)] < 0.0) == lo)
                .collect();
            let v = sel
                .iter()
                .map(|&i| (lv[(i, 0)].exp() + lv[(i, 1)].exp()) / 2.0)
                .sum::<f64>()
                / sel.len() as f64;
            let r = sel
                .iter()
                .map(|&i| ((mu[(i, 0)] - yt[(i, 0)]).powi(2) + (mu[(i, 1)] - yt[(i, 1)]).powi(2)) / 2.0)
                .sum::<f64>()
                / sel.len() as f64;
            eprintln!("region x0<0={lo}: predicted variance {v:.4}, true {var:.4}, residual {r:.4}");
            assert!(v > 0.6 * var && v < 1.7 * var, "predicted variance {v} vs true {var}");
        }

        // Warm start: the second fit starts from the first fit's best score.
        let rep2 = net.fit(x.as_ref(), y.as_ref(), &tr, &va, &mut rng)?;
        assert_eq!(rep2.initial_val_mse, rep.best_val_mse);
        assert!(rep2.best_val_mse <= rep.best_val_mse);
        Ok(())
    }

    #[test]
    fn same_seed_same_training() -> Result<(), ModelError> {
        let cfg = MlpConfig {
            hidden: 32,
            layers: 2,
            max_epochs: 5,
            ..MlpConfig::default()
        };
        let (x, y) = synthetic(600, 8);
        let run = |seed: u64| -> Result<(MlpReport, Mat<f64>), ModelError> {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let (tr, va) = stable_split_train_val(600, 0.2, seed);
            let mut net = GaussianMlp::new(3, 2, &cfg, seed)?;
            let rep = net.fit(x.as_ref(), y.as_ref(), &tr, &va, &mut rng)?;
            Ok((rep, net.predict_mean(x.as_ref())?))
        };
        let (a, pa) = run(1)?;
        let (b, pb) = run(1)?;
        let (c, pc) = run(2)?;
        assert_eq!((a.train_loss, a.val_mse), (b.train_loss, b.val_mse));
        assert!(pa == pb);
        assert!(pa != pc && c.val_mse.len() == 5);
        Ok(())
    }
}
