//! Sampling rules for imagined rollouts: from a [`Prediction`](crate::Prediction) (mean
//! $\mu$ and full covariance $\Sigma$ of $y = [\Delta s, r]$ per point) to one draw of $y$.
//!
//! Partition per point, with $d = t - 1$ state outputs and the reward last:
//! $$\mu = \begin{bmatrix}\mu_s \\ \mu_r\end{bmatrix},\quad
//!   \Sigma = \begin{bmatrix}\Sigma_{ss} & \Sigma_{sr} \\ \Sigma_{rs} & \Sigma_{rr}\end{bmatrix}.$$
//!
//! | [`Rule`] | reward $r'$ | state change $\Delta s'$ |
//! |---|---|---|
//! | `Mean` | $\mu_r$ | $\mu_s$ |
//! | `Sample` | jointly $y \sim \mathcal N(\mu, \Sigma)$ | (joint) |
//! | `HotGp` | $\mu_r + \sigma z$, $z \sim \mathcal{TN}(\alpha, \beta)$ | $\mu_{s\mid r}$ or $\sim \mathcal N(\mu_{s\mid r}, \Sigma_{s\mid r})$ |
//! | `OptimisticIndependent` | as `HotGp` | $\Delta s_j \sim \mathcal N(\mu_{s_j}, \Sigma_{jj})$ independently |
//! | `Hucrl` | $\mu_r + \Sigma_{rs}\Sigma_{ss}^{-1}(\Delta s' - \mu_s)$ | $\mu_s + \beta L_{ss}\eta$ |
//!
//! **HOT-GP.** The band is $\alpha = \Phi^{-1}(q_{lo})$, $\beta = \Phi^{-1}(q_{hi})$ and
//! $z = \Phi^{-1}\big(q_{lo} + U (q_{hi} - q_{lo})\big)$, $U \sim \mathcal U(0, 1)$
//! ([`TruncStdNormal`], evaluated on the survival side in the upper tail). The scale is
//! $\sigma = \sqrt{\Sigma_{rr}}$ ([`RewardScale::StdDev`]); [`RewardScale::Variance`]
//! reproduces the reference code's bug $\sigma = \Sigma_{rr}$ (compatibility only). The state
//! follows by Gaussian conditioning on $r'$, which always divides by $\Sigma_{rr}$:
//! $$\mu_{s\mid r} = \mu_s + \Sigma_{sr}\,\frac{r' - \mu_r}{\Sigma_{rr}},\qquad
//!   \Sigma_{s\mid r} = \Sigma_{ss} - \frac{\Sigma_{sr}\Sigma_{sr}^\top}{\Sigma_{rr}}.$$
//! With $q_{lo} = 0$, $q_{hi} = 1$, state sampling and `StdDev` this is exactly `Sample`.
//!
//! **H-UCRL.** $L_{ss}$ is the Cholesky factor of $\Sigma_{ss}$ and $\eta \in [-1, 1]^d$
//! comes from the caller (a hallucination policy). The reward is the model's conditional
//! mean given the hallucinated state, computed as
//! $\mu_r + \beta\,(L_{ss}^{-1}\Sigma_{sr})^\top \eta$. [`hucrl_random_search`] is the
//! reference's random-search approximation (mean plus $N$ candidates
//! $\mu_s + \mathrm{clip}(\beta\,\sigma_s \odot \eta_k, \pm c)$, scored by a caller-supplied
//! reward, best per point).
//!
//! Per-point Cholesky factorizations (only `Sample`, `HotGp` with state sampling, `Hucrl`)
//! retry with a small relative jitter before failing with
//! [`ModelError::NotPositiveDefinite`](crate::ModelError::NotPositiveDefinite). `Mean`,
//! `HotGp` without state sampling and `OptimisticIndependent` factor nothing.

mod check;
pub mod chol;
mod hucrl;
pub mod normal;
mod rules;
pub mod truncnorm;

#[cfg(test)]
mod tests;

pub use hucrl::{
    hucrl_random_search, hucrl_random_search_partial, HUCRL_DEFAULT_BETA, HUCRL_DEFAULT_CLIP, HUCRL_DEFAULT_NUM_SAMPLES,
};
pub use rules::{draw, draw_partial, partial_rule, RewardScale, Rule};
pub use truncnorm::{open_uniform, TruncStdNormal};
