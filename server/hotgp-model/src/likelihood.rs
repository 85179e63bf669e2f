//! Gaussian likelihood with correlated output noise.
//!
//! $\Sigma_n = \operatorname{diag}(\tau) + g I + B B^\top$: per-output noise $\tau_t$, a
//! shared noise $g$ (GPyTorch's `MultitaskGaussianLikelihood(rank=0)` is the case
//! $B = 0$), and a rank-$r$ factor $B$ ($T \times r$) for noise that is correlated across
//! outputs, which is how reward and state change co-vary beyond what the latent GPs
//! explain (rank 0 recovers the reference model).
//!
//! Expected log-likelihood of one target under $f \sim \mathcal N(\mu, \Sigma_f)$:
//! $\mathbb E\,\ln\mathcal N(y\mid f, \Sigma_n) = -\tfrac12[T\ln 2\pi + \ln|\Sigma_n| +
//! e^\top\Sigma_n^{-1}e + \operatorname{tr}(\Sigma_n^{-1}\Sigma_f)]$, $e = y - \mu$; with a
//! diagonal $\Sigma_n$ only the marginal variances of $f$ enter, as in GPyTorch.

use faer::Mat;

/// Noise parameters in constrained form.
#[derive(Clone, Debug)]
pub struct Noise {
    /// Per-output noise variances $\tau$ (length T).
    pub task: Vec<f64>,
    /// Shared noise variance $g$.
    pub global: f64,
    /// Low-rank factor $B$, `T × r` (r may be 0).
    pub factor: Mat<f64>,
}

/// Gradients w.r.t. the constrained noise parameters.
pub struct NoiseGrad {
    /// d/d τ.
    pub task: Vec<f64>,
    /// d/d g.
    pub global: f64,
    /// d/d B.
    pub factor: Mat<f64>,
}

impl Noise {
    /// Number of outputs.
    pub fn num_outputs(&self) -> usize {
        self.task.len()
    }

    /// $\Sigma_n$ as a dense `T × T` matrix.
    pub fn covariance(&self) -> Mat<f64> {
        let t = self.num_outputs();
        let mut s = Mat::<f64>::zeros(t, t);
        crate::linalg::gemm(&mut s, false, self.factor.as_ref(), self.factor.transpose(), 1.0);
        for i in 0..t {
            s[(i, i)] += self.task[i] + self.global;
        }
        s
    }

    /// Chain rule from a symmetric $\bar\Sigma_n$ to the parameters:
    /// $\bar\tau = \operatorname{diag}\bar\Sigma_n$, $\bar g = \operatorname{tr}\bar\Sigma_n$,
    /// $\bar B = 2\bar\Sigma_n B$.
    pub fn backward(&self, cov_bar: &Mat<f64>) -> NoiseGrad {
        let t = self.num_outputs();
        let task: Vec<f64> = (0..t).map(|i| cov_bar[(i, i)]).collect();
        let global = task.iter().sum();
        let mut factor = Mat::<f64>::zeros(t, self.factor.ncols());
        crate::linalg::gemm(&mut factor, false, cov_bar.as_ref(), self.factor.as_ref(), 2.0);
        NoiseGrad { task, global, factor }
    }
}
