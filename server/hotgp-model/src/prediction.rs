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
