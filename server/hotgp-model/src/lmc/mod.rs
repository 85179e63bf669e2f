//! The residual GP: a linear model of coregionalization (LMC) over `Q` whitened sparse
//! variational latents.
//!
//! $f_t(x) = \sum_q A_{qt}\,g_q(x)$ with independent latents $g_q$ ([`crate::variational`]).
//! At one input the outputs are jointly Gaussian with mean $A^\top\mu_g(x)$ and **full**
//! covariance $\Sigma_f(x) = \sum_q \sigma^2_q(x)\,a_q a_q^\top + \epsilon_o I$ ($a_q$ = row
//! $q$ of $A$), to which the likelihood adds $\Sigma_n$ ([`crate::likelihood`]). The
//! reward–state block of that covariance is what HOT-GP conditions on.
//!
//! "No coregionalization" is the identity mixer ($Q = T$, $A = I$ fixed) with diagonal
//! noise: then every output is its own GP and no output informs another.
//!
//! Parameters live in one flat vector ([`Layout`]) so the optimizer is one loop; each
//! positive quantity is stored raw: kernel scales and lengthscales as logs
//! ([`crate::positive::LogPositive`]), noises through softplus with a floor
//! ([`crate::positive::Positive`]).

mod elbo;
mod fit;
mod predict;

pub use elbo::{elbo, elbo_in, ElboValue, ElboWorkspace, Jitter};
pub use fit::{GpFitReport, ResidualGp};
pub use predict::GpPredictor;

use faer::Mat;
use serde::{Deserialize, Serialize};

use crate::kernel::Matern52;
use crate::likelihood::Noise;
use crate::positive::{LogPositive, Positive};
use crate::variational::Latent;

/// How outputs are mixed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Mixer {
    /// A learned `Q × T` mixing matrix (the LMC).
    #[default]
    Learned,
    /// `A = I`, fixed, `Q = T`, and no correlated noise: the no-coregionalization ablation.
    Identity,
}

/// How the variational distributions `q(v_q)` are updated during a fit.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum VariationalUpdate {
    /// Closed-form updates on the full subsample: with Adam, one Gauss–Seidel sweep per
    /// epoch (each latent's optimal Gaussian given the others); with L-BFGS, the joint
    /// optimum at every evaluation.
    #[default]
    ClosedForm,
    /// Adam on the variational parameters too (the reference code's scheme).
    Adam,
}

/// Which optimizer fits the hyperparameters.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum GpOptimizer {
    /// Full-batch L-BFGS on the profile ELBO (q(v) at its optimum at every evaluation).
    Lbfgs,
    /// Minibatch Adam (`lr`, `batch_size`, `max_epochs`), q(v) swept once per epoch.
    #[default]
    Adam,
}

/// Hyperparameters of the residual GP and its fit. Unknown keys are rejected.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GpConfig {
    /// Number of latent GPs `Q`; `None` means `T`.
    pub num_latents: Option<usize>,
    /// Inducing inputs per latent `M`.
    pub num_inducing: usize,
    /// Rank `r` of the correlated noise factor (0 = diagonal noise as in the reference).
    pub noise_rank: usize,
    /// Learned LMC or the identity ablation.
    pub mixer: Mixer,
    /// How `q(v)` is updated.
    pub variational_update: VariationalUpdate,
    /// Adam learning rate.
    pub lr: f64,
    /// Minibatch size for Adam steps.
    pub batch_size: usize,
    /// Hard cap on epochs.
    pub max_epochs: usize,
    /// Epochs always run (also on warm starts).
    pub min_epochs: usize,
    /// Stop when the mean ELBO per datum of the last `window` epochs exceeds that of the
    /// `window` epochs before by less than `tol` (absolute, per datum: the ELBO is
    /// already an average over data). Adam's per-epoch ELBO is the mean of its minibatch
    /// ELBOs; L-BFGS's is the full-data value per iteration.
    pub tol: f64,
    /// Window of the convergence check, in epochs.
    pub window: usize,
    /// Base jitter added to `K_ZZ` (grown ×10 on failure, up to `max_jitter`).
    pub kzz_jitter: f64,
    /// Largest jitter tried before reporting a non-PD matrix.
    pub max_jitter: f64,
    /// Jitter added to each latent's marginal variance.
    pub latent_jitter: f64,
    /// Jitter added to each point's `Σ_f` (GPyTorch's LMC adds one too).
    pub output_jitter: f64,
    /// Floor of every noise variance (normalized units).
    pub noise_floor: f64,
    /// Share of the residual variance given to the latents at initialization.
    pub init_signal_fraction: f64,
    /// Lloyd iterations of the k-means that places the inducing inputs.
    pub kmeans_iters: usize,
    /// Adam's rate at the last epoch as a fraction of `lr` (cosine decay over
    /// `max_epochs`; 1 keeps it constant).
    pub lr_final_fraction: f64,
    /// Optimizer of the hyperparameters. `tol`, `window` and `min_epochs` apply to both
    /// (per iteration for L-BFGS, per epoch for Adam).
    pub optimizer: GpOptimizer,
    /// Hard cap on L-BFGS iterations.
    pub max_iters: usize,
    /// Curvature pairs L-BFGS keeps.
    pub lbfgs_memory: usize,
    /// Largest change of any raw parameter in one L-BFGS step.
    pub lbfgs_max_step: f64,
    /// Relative residual at which the conjugate-gradient solve for the optimal
    /// variational means stops.
    pub cg_tol: f64,
}

impl Default for GpConfig {
    fn default() -> Self {
        Self {
            num_latents: None,
            num_inducing: 100,
            noise_rank: 4,
            mixer: Mixer::Learned,
            variational_update: VariationalUpdate::ClosedForm,
            // Log-scale kernel parameters let a cosine-decayed rate (0.02 → 0.002) converge
            // in 150 epochs (`docs/model.md`, "GP optimizer").
            lr: 2e-2,
            batch_size: 256,
            max_epochs: 150,
            min_epochs: 10,
            tol: 1e-3,
            window: 10,
            kzz_jitter: 1e-6,
            max_jitter: 1e-2,
            latent_jitter: 0.0,
            output_jitter: 0.0,
            noise_floor: 1e-4,
            init_signal_fraction: 0.5,
            kmeans_iters: 10,
            lr_final_fraction: 0.1,
            optimizer: GpOptimizer::Adam,
            max_iters: 500,
            lbfgs_memory: 10,
            lbfgs_max_step: 1.0,
            cg_tol: 1e-9,
        }
    }
}

impl GpConfig {
    /// Reject values the fit cannot run with, naming the field (a create-time check, so a
    /// bad config never reaches a fit).
    pub fn validate(&self) -> Result<(), crate::ModelError> {
        let bad = |name: &'static str, reason: &str| {
            Err(crate::ModelError::InvalidParameter {
                name,
                reason: reason.into(),
            })
        };
        let positive = |v: f64| v.is_finite() && v > 0.0;
        let non_negative = |v: f64| v.is_finite() && v >= 0.0;
        if self.num_latents == Some(0) {
            return bad("gp.num_latents", "must be positive (or null for one per output)");
        }
        if self.num_inducing == 0 {
            return bad("gp.num_inducing", "must be positive");
        }
        if self.batch_size == 0 {
            return bad("gp.batch_size", "must be positive");
        }
        if self.window == 0 {
            return bad("gp.window", "must be positive");
        }
        if self.lbfgs_memory == 0 {
            return bad("gp.lbfgs_memory", "must be positive");
        }
        for (name, v) in [
            ("gp.lr", self.lr),
            ("gp.lbfgs_max_step", self.lbfgs_max_step),
            ("gp.cg_tol", self.cg_tol),
        ] {
            if !positive(v) {
                return bad(name, "must be a positive finite number");
            }
        }
        for (name, v) in [
            ("gp.tol", self.tol),
            ("gp.kzz_jitter", self.kzz_jitter),
            ("gp.latent_jitter", self.latent_jitter),
            ("gp.output_jitter", self.output_jitter),
            ("gp.noise_floor", self.noise_floor),
        ] {
            if !non_negative(v) {
                return bad(name, "must be a finite number ≥ 0");
            }
        }
        if !(self.max_jitter.is_finite() && self.max_jitter >= self.kzz_jitter) {
            return bad("gp.max_jitter", "must be finite and at least kzz_jitter");
        }
        if !(self.init_signal_fraction > 0.0 && self.init_signal_fraction < 1.0) {
            return bad("gp.init_signal_fraction", "must lie in (0, 1)");
        }
        if !(self.lr_final_fraction > 0.0 && self.lr_final_fraction <= 1.0) {
            return bad("gp.lr_final_fraction", "must lie in (0, 1]");
        }
        Ok(())
    }
}

/// Transform of the kernel's positive parameters (scale, lengthscales): log, so that
/// Adam's steps are relative (see [`LogPositive`]); the noise keeps softplus with a floor.
pub const KERNEL_POSITIVE: LogPositive = LogPositive;

/// Where each parameter sits in the flat vector.
///
/// Per latent `q` (contiguous, `q`-th block): raw scale (1), raw lengthscales (D),
/// inducing inputs (M·D, column-major `M × D`), variational mean (M), variational factor
/// (M·M, column-major, upper part unused and kept at 0). Then the mixing matrix
/// (Q·T, row-major `Q × T`), raw task noises (T), raw global noise (1), noise factor
/// (T·r, row-major `T × r`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Layout {
    /// Input dimension D.
    pub d: usize,
    /// Outputs T.
    pub t: usize,
    /// Latents Q.
    pub q: usize,
    /// Inducing points per latent M.
    pub m: usize,
    /// Noise rank r.
    pub r: usize,
}

impl Layout {
    /// Length of one latent's block.
    pub fn latent_len(&self) -> usize {
        1 + self.d + self.m * self.d + self.m + self.m * self.m
    }
    /// Start of latent `q`'s block.
    pub fn latent(&self, q: usize) -> usize {
        q * self.latent_len()
    }
    /// Offsets inside a latent block: (scale, lengthscale, z, mean, chol).
    pub fn latent_fields(&self) -> (usize, usize, usize, usize, usize) {
        let ls = 1;
        let z = ls + self.d;
        let mean = z + self.m * self.d;
        let chol = mean + self.m;
        (0, ls, z, mean, chol)
    }
    /// Start of the mixing matrix.
    pub fn mix(&self) -> usize {
        self.q * self.latent_len()
    }
    /// Start of the raw task noises.
    pub fn task_noise(&self) -> usize {
        self.mix() + self.q * self.t
    }
    /// Index of the raw global noise.
    pub fn global_noise(&self) -> usize {
        self.task_noise() + self.t
    }
    /// Start of the noise factor.
    pub fn noise_factor(&self) -> usize {
        self.global_noise() + 1
    }
    /// Total number of parameters.
    pub fn len(&self) -> usize {
        self.noise_factor() + self.t * self.r
    }
    /// Whether there are no parameters (never, for a valid layout).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// A GP's parameters: the flat vector and its layout, with typed views.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GpParams {
    /// Where things are.
    pub layout: Layout,
    /// All parameters, raw where positive.
    pub flat: Vec<f64>,
    /// Floor of the noise variances.
    pub noise_floor: f64,
}

impl GpParams {
    /// Zero parameters for `layout`.
    pub fn zeros(layout: Layout, noise_floor: f64) -> Self {
        Self {
            layout,
            flat: vec![0.0; layout.len()],
            noise_floor,
        }
    }

    /// Noise constraint.
    pub fn noise_positive(&self) -> Positive {
        Positive::new(self.noise_floor)
    }

    /// Latent `q` in constrained form.
    pub fn latent(&self, q: usize) -> Latent {
        let l = &self.layout;
        let base = l.latent(q);
        let (os, ls, z, mean, chol) = l.latent_fields();
        let p = &self.flat[base..base + l.latent_len()];
        let kernel = Matern52 {
            scale: KERNEL_POSITIVE.value(p[os]),
            lengthscale: p[ls..ls + l.d].iter().map(|&r| KERNEL_POSITIVE.value(r)).collect(),
        };
        let zm = Mat::<f64>::from_fn(l.m, l.d, |i, k| p[z + i + k * l.m]);
        let m = p[mean..mean + l.m].to_vec();
        let c = Mat::<f64>::from_fn(l.m, l.m, |i, j| if i >= j { p[chol + i + j * l.m] } else { 0.0 });
        Latent { kernel, z: zm, m, c }
    }

    /// Write latent `q` (constrained form) into the flat vector.
    pub fn set_latent(&mut self, q: usize, lat: &Latent) {
        let l = self.layout;
        let base = l.latent(q);
        let (os, ls, z, mean, chol) = l.latent_fields();
        let p = &mut self.flat[base..base + l.latent_len()];
        p[os] = KERNEL_POSITIVE.raw(lat.kernel.scale);
        for k in 0..l.d {
            p[ls + k] = KERNEL_POSITIVE.raw(lat.kernel.lengthscale[k]);
        }
        for k in 0..l.d {
            for i in 0..l.m {
                p[z + i + k * l.m] = lat.z[(i, k)];
            }
        }
        p[mean..mean + l.m].copy_from_slice(&lat.m);
        for j in 0..l.m {
            for i in 0..l.m {
                p[chol + i + j * l.m] = if i >= j { lat.c[(i, j)] } else { 0.0 };
            }
        }
    }

    /// The mixing matrix `Q × T`.
    pub fn mix(&self) -> Mat<f64> {
        let l = &self.layout;
        let o = l.mix();
        Mat::<f64>::from_fn(l.q, l.t, |q, t| self.flat[o + q * l.t + t])
    }

    /// Set the mixing matrix.
    pub fn set_mix(&mut self, a: &Mat<f64>) {
        let l = self.layout;
        let o = l.mix();
        for q in 0..l.q {
            for t in 0..l.t {
                self.flat[o + q * l.t + t] = a[(q, t)];
            }
        }
    }

    /// The noise model in constrained form.
    pub fn noise(&self) -> Noise {
        let l = &self.layout;
        let pos = self.noise_positive();
        let task = (0..l.t).map(|t| pos.value(self.flat[l.task_noise() + t])).collect();
        let global = pos.value(self.flat[l.global_noise()]);
        let o = l.noise_factor();
        let factor = Mat::<f64>::from_fn(l.t, l.r, |t, k| self.flat[o + t * l.r + k]);
        Noise { task, global, factor }
    }

    /// Set the noise model (values are clamped at the floor).
    pub fn set_noise(&mut self, noise: &Noise) {
        let l = self.layout;
        let pos = self.noise_positive();
        for t in 0..l.t {
            self.flat[l.task_noise() + t] = pos.raw(noise.task[t]);
        }
        self.flat[l.global_noise()] = pos.raw(noise.global);
        let o = l.noise_factor();
        for t in 0..l.t {
            for k in 0..l.r {
                self.flat[o + t * l.r + k] = noise.factor[(t, k)];
            }
        }
    }
}

#[cfg(test)]
mod tests;
