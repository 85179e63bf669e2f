//! Neural-network mean of the model: a Gaussian MLP (mean and log-variance heads)
//! trained with the heteroscedastic Gaussian NLL, and the MBPO ensemble baseline.
//!
//! * [`GaussianMlp`]: `D → layers × hidden (SiLU) → (μ, log σ²)`, Adam with coupled L2,
//!   early stopping on the validation MSE of the mean head, warm start across fits.
//! * [`GaussianEnsemble`]: bootstrap ensemble of [`GaussianMlp`]s with elites and the
//!   "random elite per row" propagation of MBPO.
//!
//! Speed and threads (measured on this 2-core machine, see `examples/mlp_bench.rs`):
//!
//! * candle's own matmul takes its thread count from `RAYON_NUM_THREADS` (else the
//!   physical core count) on every call, a process-wide setting, and its element-wise
//!   kernels hand tensors of ≥ 64k values to a spinning pool of their own, sized once.
//!   We use neither: every product goes through fused custom ops (`ops.rs`: linear layer
//!   with bias, SiLU, soft clamp, each with its backward) that call faer's GEMM with a
//!   per-call `faer::Par`. Training steps run `Par::Seq` on the calling thread;
//!   prediction splits the rows into chunks of ≤ 256 (below the 64k threshold) and
//!   spreads the chunks over the global rayon pool. No global state is touched.
//! * The AVX-512 GEMM kernels return with the upper vector-register state dirty, which
//!   made every later libm `exp` of the same thread ~50× slower; the ops issue
//!   `vzeroupper` after each GEMM.

mod adam;
pub mod ensemble;
mod matmul;
pub mod mlp;
mod ops;
mod train;

pub use ensemble::{EnsembleConfig, EnsembleParams, EnsembleReport, GaussianEnsemble};
pub use mlp::{GaussianMlp, MeanLogVar, MlpParams, MlpReport};

use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Hyper-parameters of a [`GaussianMlp`] and of its training.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MlpConfig {
    /// Width of every hidden layer.
    pub hidden: usize,
    /// Number of hidden layers (each followed by SiLU).
    pub layers: usize,
    /// Lower soft bound of the predicted log-variance.
    pub min_logvar: f64,
    /// Upper soft bound of the predicted log-variance.
    pub max_logvar: f64,
    /// Adam learning rate.
    pub lr: f64,
    /// Coupled L2 weight decay (added to the gradient, as PyTorch's `Adam`).
    pub weight_decay: f64,
    /// Minibatch size (the last partial batch of an epoch is kept).
    pub batch_size: usize,
    /// Fraction of the data held out for validation by [`split_train_val`].
    pub val_fraction: f64,
    /// Stop after this many consecutive epochs without improvement.
    pub patience: usize,
    /// An epoch improves if `(best − new) / |best|` exceeds this.
    pub min_rel_improvement: f64,
    /// Safety cap on the number of epochs of one fit.
    pub max_epochs: usize,
    /// β of the β-NLL loss (0: plain heteroscedastic NLL). With β = 0 on Reacher-v5 the
    /// network leaves 6 of 9 varying outputs unlearned (held-out RMSE ≈ their std) and
    /// early stopping ends the fit at epoch 20; β = 0.5 brings them to 2–13% of their std.
    pub nll_beta: f64,
}

impl Default for MlpConfig {
    fn default() -> Self {
        Self {
            hidden: 200,
            layers: 4,
            min_logvar: -10.0,
            max_logvar: 0.5,
            lr: 1e-3,
            weight_decay: 5e-5,
            batch_size: 256,
            val_fraction: 0.2,
            patience: 5,
            min_rel_improvement: 0.01,
            max_epochs: 500,
            nll_beta: 0.5,
        }
    }
}

/// Shuffles `0..n` and splits it into (train, validation), the validation part being the
/// last `round(n · val_fraction)` indices of the permutation (as the reference does).
pub fn split_train_val(n: usize, val_fraction: f64, rng: &mut ChaCha8Rng) -> (Vec<usize>, Vec<usize>) {
    let mut idx: Vec<usize> = (0..n).collect();
    idx.shuffle(rng);
    let n_val = ((n as f64) * val_fraction.clamp(0.0, 1.0)).round() as usize;
    let val = idx.split_off(n - n_val.min(n));
    (idx, val)
}
