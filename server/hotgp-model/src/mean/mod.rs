//! Neural-network mean of the model: a Gaussian MLP (mean and log-variance heads)
//! trained with the heteroscedastic Gaussian NLL, and the MBPO ensemble baseline.
//!
//! * [`GaussianMlp`]: `D → layers × hidden (SiLU) → (μ, log σ²)`, Adam with coupled L2,
//!   early stopping on the validation MSE of the mean head, warm start across fits.
//! * [`GaussianEnsemble`]: bootstrap ensemble of [`GaussianMlp`]s with elites and the
//!   "random elite per row" propagation of MBPO.
//!
//! Threads: every product goes through fused custom ops (`ops.rs`: linear layer with
//! bias, SiLU, soft clamp, each with its backward) that call faer's GEMM with a per-call
//! `faer::Par`, because candle's own matmul and large element-wise kernels take their
//! thread counts from process-wide settings. Training steps run `Par::Seq` on the calling
//! thread; prediction splits the rows into chunks of ≤ 256 and spreads them over the
//! global rayon pool. The AVX-512 GEMM kernels leave the upper vector registers dirty,
//! which slows every later libm `exp` on that thread, so the ops issue `vzeroupper` after
//! each GEMM. Measurements: `docs/model.md` ("Speed") and `examples/mlp_bench.rs`.

pub mod ensemble;
mod matmul;
pub mod mlp;
mod ops;
mod train;

pub use ensemble::{EnsembleConfig, EnsembleParams, EnsembleReport, GaussianEnsemble};
pub use mlp::{GaussianMlp, MeanLogVar, MlpParams, MlpReport};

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
    /// Fraction of the data held out for validation by [`stable_split_train_val`].
    pub val_fraction: f64,
    /// Stop after this many consecutive epochs without improvement.
    pub patience: usize,
    /// An epoch improves if `(best − new) / |best|` exceeds this.
    pub min_rel_improvement: f64,
    /// Safety cap on the number of epochs of one fit.
    pub max_epochs: usize,
    /// β of the β-NLL loss (0: plain heteroscedastic NLL; Seitzer et al., 2022): each
    /// point's NLL is weighted by `stop_gradient(σ²)^β`, so an output the network first
    /// explains as noise is still learned (`docs/model.md`, "β-NLL mean").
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

/// Splits `0..n` into (train, validation) so that each index keeps its side as `n` grows:
/// index `i` is held out iff a hash of `(seed, i)`, read as a uniform number in [0, 1),
/// is below `val_fraction`. Refits warm-start the networks, so a reshuffled split would
/// put points they trained on into validation: early stopping would then judge them on
/// their own training data, and the GP, fit to validation residuals, would see
/// in-sample ones (too small: an overconfident model). The share held out is
/// `val_fraction` up to binomial noise. Only where fewer than half the expected count
/// fall below the threshold (a small `n`: under 1% of draws at n = 100, never in
/// practice past a few hundred) are the lowest-hashed training indices moved over, at
/// least one; those go back to training as `n` grows.
pub fn stable_split_train_val(n: usize, val_fraction: f64, seed: u64) -> (Vec<usize>, Vec<usize>) {
    let frac = val_fraction.clamp(0.0, 1.0);
    let u = |i: usize| (splitmix64(seed ^ splitmix64(i as u64)) >> 11) as f64 / (1u64 << 53) as f64;
    let (mut val, mut train): (Vec<usize>, Vec<usize>) = (0..n).partition(|&i| u(i) < frac);
    let want = if frac > 0.0 && n >= 2 {
        (((n as f64) * frac / 2.0).round() as usize).clamp(1, n - 1)
    } else {
        0
    };
    if val.len() < want {
        train.sort_by(|&a, &b| u(a).total_cmp(&u(b)));
        val.extend(train.drain(..want - val.len()));
        val.sort_unstable();
        train.sort_unstable();
    }
    (train, val)
}

/// SplitMix64's finalizer: a bijective 64-bit mix.
fn splitmix64(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

#[cfg(test)]
mod split_tests {
    use super::*;

    #[test]
    fn a_stable_split_never_moves_a_training_index_into_validation() {
        let (frac, seed) = (0.2, 7);
        let mut prev_train: Vec<usize> = Vec::new();
        for n in [10usize, 11, 12, 13, 14, 15] {
            let (train, val) = stable_split_train_val(n, frac, seed);
            assert!(!val.is_empty() && !train.is_empty() && train.len() + val.len() == n);
        }
        for n in [200usize, 201, 1000, 1250, 1500, 5000, 20000] {
            let (train, val) = stable_split_train_val(n, frac, seed);
            let mut all: Vec<usize> = train.iter().chain(&val).copied().collect();
            all.sort_unstable();
            assert_eq!(all, (0..n).collect::<Vec<_>>(), "a partition of 0..{n}");
            assert!(!val.is_empty() && !train.is_empty(), "n {n}");
            // What trained before keeps training (the warm-started networks saw it).
            let val_set: std::collections::HashSet<_> = val.iter().collect();
            assert!(prev_train.iter().all(|i| !val_set.contains(i)), "n {n}");
            if n >= 1000 {
                let share = val.len() as f64 / n as f64;
                let se = (frac * (1.0 - frac) / n as f64).sqrt();
                assert!((share - frac).abs() < 5.0 * se, "n {n}: share {share}");
            }
            prev_train = train;
        }
        // Past the small-n top-up, validation only grows.
        let (_, v5) = stable_split_train_val(5000, frac, seed);
        let (_, v20) = stable_split_train_val(20000, frac, seed);
        assert!(v5.iter().all(|i| v20.binary_search(i).is_ok()));
        // Another seed, another split; the same seed, the same one.
        assert_ne!(
            stable_split_train_val(1000, frac, 8).1,
            stable_split_train_val(1000, frac, seed).1
        );
        assert_eq!(
            stable_split_train_val(1000, frac, seed),
            stable_split_train_val(1000, frac, seed)
        );
        assert_eq!(stable_split_train_val(5, 0.0, seed).1, Vec::<usize>::new());
    }
}
