//! The predictive distribution of `y = [Δs, r]` at a batch of inputs.

/// Mean and full covariance of the `T` outputs at each of `n` inputs.
///
/// Layout is row-major and contiguous per point, so a point's block can be viewed
/// without copying and the arrays go on the wire as they are:
/// `mean[i * t + j]` and `cov[(i * t + j) * t + k]`. The last output (`j = t − 1`) is the
/// reward; the first `t − 1` are the state change.
#[derive(Clone, Debug, PartialEq)]
pub struct Prediction {
    /// Number of inputs.
    pub n: usize,
    /// Number of outputs, `T = d + 1`.
    pub t: usize,
    /// `n × t` means.
    pub mean: Vec<f64>,
    /// `n × t × t` covariances (symmetric positive definite, noise included).
    pub cov: Vec<f64>,
}

impl Prediction {
    /// An all-zero prediction with room for `n` points of `t` outputs.
    pub fn zeros(n: usize, t: usize) -> Self {
        Self {
            n,
            t,
            mean: vec![0.0; n * t],
            cov: vec![0.0; n * t * t],
        }
    }

    /// Mean of point `i` (length `t`).
    pub fn mean_of(&self, i: usize) -> &[f64] {
        &self.mean[i * self.t..(i + 1) * self.t]
    }

    /// Covariance of point `i`, row-major `t × t`.
    pub fn cov_of(&self, i: usize) -> &[f64] {
        let tt = self.t * self.t;
        &self.cov[i * tt..(i + 1) * tt]
    }

    /// State dimension `d = t − 1`.
    pub fn state_dim(&self) -> usize {
        self.t - 1
    }
}

/// The parts of a predictive distribution that the rules without a per-point Cholesky
/// read, so a rollout under them never forms the `n × T × T` covariance: the mean, the
/// variances, and the covariance of every output with the reward.
///
/// Same layout conventions as [`Prediction`]: `mean[i * t + j]`, `var[i * t + j]` =
/// `Σ_jj` and `reward_cov[i * t + j]` = `Σ_{j,t−1}` at point `i` (so
/// `reward_cov[i * t + t − 1]` is the reward variance `Σ_rr`). `var` and `reward_cov` are
/// empty for a mean-only prediction.
#[derive(Clone, Debug, PartialEq)]
pub struct PartialPrediction {
    /// Number of inputs.
    pub n: usize,
    /// Number of outputs, `T = d + 1`.
    pub t: usize,
    /// `n × t` means.
    pub mean: Vec<f64>,
    /// `n × t` variances (empty: mean only).
    pub var: Vec<f64>,
    /// `n × t` covariances with the reward (empty: mean only).
    pub reward_cov: Vec<f64>,
}

impl PartialPrediction {
    /// An all-zero prediction for `n` points of `t` outputs, with or without variances.
    pub fn zeros(n: usize, t: usize, with_cov: bool) -> Self {
        let k = if with_cov { n * t } else { 0 };
        Self {
            n,
            t,
            mean: vec![0.0; n * t],
            var: vec![0.0; k],
            reward_cov: vec![0.0; k],
        }
    }

    /// Whether the variances and reward covariances are present.
    pub fn has_cov(&self) -> bool {
        !self.var.is_empty()
    }

    /// The parts of a full prediction.
    pub fn from_full(p: &Prediction) -> Self {
        let (n, t) = (p.n, p.t);
        let mut out = Self::zeros(n, t, true);
        out.mean.clone_from(&p.mean);
        for i in 0..n {
            let c = p.cov_of(i);
            for j in 0..t {
                out.var[i * t + j] = c[j * t + j];
                out.reward_cov[i * t + j] = c[j * t + t - 1];
            }
        }
        out
    }
}
