"""The HOT-GP model as a skilled GPyTorch user would build it (the quality baseline).

Structure follows the authors' model (NN mean + residual LMC SVGP, see
``/work/shared/reference/reference-code-notes.md`` §1); on top of it, the fixes a
careful user applies: GP targets z-scored per output; noise, lengthscales, LMC rows and
inducing inputs (k-means) initialized from the data; 1000 epochs; float64 for the GP.

Targets are y = [s' - s, r] (reward last); inputs x = zscore([s, a]) over the training
set. ``predict`` returns everything in raw target units, covariances mapped back with
D Σ D (D = diag of the per-output residual standard deviations).
"""

from __future__ import annotations

import copy
import itertools
import math
import time
from dataclasses import dataclass, field

import gpytorch
import numpy as np
import torch
from scipy.cluster.vq import kmeans2
from torch import nn

from hotgp_bench.gpytorch_models import LMCSVGP

# Soft clamp bounds of the NN log-variance head (reference values, raw target units).
MIN_LOGVAR = -10.0
MAX_LOGVAR = 0.5
# Record the GP loss every this many epochs.
TRACE_EVERY = 50
# Standard deviations below this are treated as constant dimensions (reference rule).
MIN_STD = 1e-12


@dataclass
class Config:
    """Hyperparameters; defaults are the reference's plus the skilled user's fixes."""

    hidden: int = 200
    """Width of each of the 4 hidden layers of the NN mean."""
    layers: int = 4
    """Number of hidden layers."""
    nn_zscore_targets: bool = True
    """Train the NN on per-output z-scored targets (False: raw targets, as the reference)."""
    nn_lr: float = 1e-3
    """Adam learning rate of the NN."""
    nn_weight_decay: float = 5e-5
    """Coupled L2 weight decay of the NN (reference: 1e-5 on HalfCheetah, 5e-5 elsewhere)."""
    batch_size: int = 256
    """Minibatch size for both the NN and the GP."""
    val_fraction: float = 0.2
    """Share of the training transitions held out for the NN's early stopping."""
    patience: int = 5
    """Epochs without a relative improvement of ``min_rel_improvement`` before stopping."""
    min_rel_improvement: float = 0.01
    """Relative decrease of the validation MSE that counts as an improvement."""
    max_nn_epochs: int = 1000
    """Safety cap on NN epochs (early stopping normally ends far sooner)."""
    gp_points: int = 1000
    """Size of the random subsample of the NN's training split the GP is fit to."""
    num_latents: int | None = None
    """LMC latents Q; None means Q = T."""
    num_inducing: int = 100
    """Inducing inputs per latent (k-means centres of the GP inputs)."""
    gp_lr: float = 1e-2
    """Adam learning rate of the GP and likelihood parameters."""
    gp_epochs: int = 1000
    """Passes over the GP subsample."""
    min_noise_fraction: float = 0.02
    """Floor of the initial per-output noise, as a share of the z-scored target variance."""
    max_noise_fraction: float = 0.9
    """Cap of the initial per-output noise, as a share of the z-scored target variance."""
    verbose: bool = False
    """Print the GP loss every ``TRACE_EVERY`` epochs."""


@dataclass
class FitTimes:
    nn_seconds: float = 0.0
    gp_seconds: float = 0.0
    nn_epochs: int = 0
    gp_final_loss: float = float("nan")
    gp_loss_trace: list[float] = field(default_factory=list)
    """Mean negative ELBO per datum of every ``TRACE_EVERY``-th epoch."""
    extra: dict[str, float] = field(default_factory=dict)

    @property
    def total_seconds(self) -> float:
        return self.nn_seconds + self.gp_seconds


def _targets(states: np.ndarray, next_states: np.ndarray, rewards: np.ndarray) -> np.ndarray:
    return np.concatenate([next_states - states, rewards[:, None]], axis=1)


class MeanMLP(nn.Module):
    """MLP with a mean head and a soft-clamped log-variance head (reference §1.2)."""

    def __init__(
        self, d_in: int, d_out: int, hidden: int, layers: int, gen: torch.Generator
    ) -> None:
        super().__init__()
        dims = [d_in] + [hidden] * layers
        blocks: list[nn.Module] = []
        for a, b in itertools.pairwise(dims):
            blocks += [nn.Linear(a, b), nn.SiLU()]
        self.body = nn.Sequential(*blocks)
        self.head = nn.Linear(hidden, 2 * d_out)
        self.d_out = d_out
        for module in self.modules():
            if isinstance(module, nn.Linear):
                std = 1.0 / (2.0 * math.sqrt(module.in_features))
                nn.init.trunc_normal_(module.weight, std=std, a=-2 * std, b=2 * std, generator=gen)
                nn.init.zeros_(module.bias)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.head(self.body(x))
        mean, logvar = out[:, : self.d_out], out[:, self.d_out :]
        logvar = MAX_LOGVAR - nn.functional.softplus(MAX_LOGVAR - logvar)
        logvar = MIN_LOGVAR + nn.functional.softplus(logvar - MIN_LOGVAR)
        return mean, logvar


def train_nn(
    x: torch.Tensor, y: torch.Tensor, cfg: Config, gen: torch.Generator
) -> tuple[MeanMLP, torch.Tensor, int]:
    """Train the NN mean with early stopping; returns (net, train-split indices, epochs)."""
    n = len(x)
    perm = torch.randperm(n, generator=gen)
    n_val = round(cfg.val_fraction * n)
    train_idx, val_idx = perm[: n - n_val], perm[n - n_val :]
    xt, yt, xv, yv = x[train_idx], y[train_idx], x[val_idx], y[val_idx]
    net = MeanMLP(x.shape[1], y.shape[1], cfg.hidden, cfg.layers, gen)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.nn_lr, weight_decay=cfg.nn_weight_decay)

    def val_mse() -> float:
        with torch.no_grad():
            return float(((net(xv)[0] - yv) ** 2).mean())

    best, best_state, stale, epochs = val_mse(), copy.deepcopy(net.state_dict()), 0, 0
    while stale < cfg.patience and epochs < cfg.max_nn_epochs:
        order = torch.randperm(len(xt), generator=gen)
        net.train()
        for start in range(0, len(xt), cfg.batch_size):
            b = order[start : start + cfg.batch_size]
            mean, logvar = net(xt[b])
            loss = (((mean - yt[b]) ** 2) * torch.exp(-logvar) + logvar).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        net.eval()
        epochs += 1
        score = val_mse()
        if (best - score) / abs(best) > cfg.min_rel_improvement:
            best, best_state, stale = score, copy.deepcopy(net.state_dict()), 0
        else:
            stale += 1
    net.load_state_dict(best_state)
    net.eval()
    return net, train_idx, epochs


def _nn_noise_estimate(x: np.ndarray, e: np.ndarray) -> np.ndarray:
    """Per-output noise variance from nearest-neighbour differences: Var(e_i - e_nn(i)) / 2."""
    sq = (x**2).sum(1)
    dist = sq[:, None] + sq[None, :] - 2 * x @ x.T
    np.fill_diagonal(dist, np.inf)
    nn_idx = dist.argmin(1)
    return 0.5 * ((e - e[nn_idx]) ** 2).mean(0)


def init_gp(
    x: np.ndarray, z: np.ndarray, cfg: Config, rng: np.random.Generator
) -> tuple[LMCSVGP, gpytorch.likelihoods.MultitaskGaussianLikelihood, dict[str, float]]:
    """Build the LMC model with every parameter initialized from the (z-scored) data."""
    n, d = x.shape
    t = z.shape[1]
    q = cfg.num_latents or t
    m = min(cfg.num_inducing, n)
    centres = []
    for _ in range(q):
        c, _ = kmeans2(x, m, minit="++", seed=rng, iter=25)
        centres.append(c)
    inducing = torch.as_tensor(np.stack(centres), dtype=torch.float64)
    # GPyTorch's own jitter (None: its float64 default), as a user who does not tune it.
    model = LMCSVGP(inducing, t, kzz_jitter=None, output_jitter=None).double()
    lik = gpytorch.likelihoods.MultitaskGaussianLikelihood(num_tasks=t, rank=0).double()

    # Noise: nearest-neighbour difference estimate, kept inside [min, max] fractions.
    noise = np.clip(_nn_noise_estimate(x, z), cfg.min_noise_fraction, cfg.max_noise_fraction)
    global_noise = 1e-3
    lik.noise = torch.tensor([global_noise], dtype=torch.float64)
    lik.task_noises = torch.as_tensor(np.maximum(noise - global_noise, 1e-4), dtype=torch.float64)
    # LMC rows: principal directions of the signal part of the residual correlation.
    corr = np.corrcoef(z, rowvar=False)
    signal = corr - np.diag(noise)
    evals, evecs = np.linalg.eigh(signal)
    order = np.argsort(evals)[::-1][:q]
    evals = np.maximum(evals[order], 1e-3 * evals.max())
    a = (evecs[:, order] * np.sqrt(evals)).T  # QxT, rows a_q
    model.variational_strategy.lmc_coefficients.data = torch.as_tensor(a, dtype=torch.float64)
    # Outputscale 1 (the LMC rows carry the scale); lengthscale = median pairwise distance
    # (z-scored inputs), the same for every dimension before ARD learns them apart.
    sub = x[rng.choice(n, size=min(n, 500), replace=False)]
    pair = np.sqrt(((sub[:, None, :] - sub[None, :, :]) ** 2).sum(-1))
    ell = float(np.median(pair[np.triu_indices(len(sub), 1)]))
    model.covar_module.outputscale = torch.ones(q, dtype=torch.float64)
    model.covar_module.base_kernel.lengthscale = torch.full((q, 1, d), ell, dtype=torch.float64)
    info = {"init_lengthscale": ell, "init_noise_mean": float(noise.mean())}
    return model, lik, info


def train_gp(
    model: LMCSVGP,
    lik: gpytorch.likelihoods.MultitaskGaussianLikelihood,
    x: torch.Tensor,
    z: torch.Tensor,
    cfg: Config,
    gen: torch.Generator,
) -> list[float]:
    """Adam on the negative ELBO (num_data = subsample size); returns the loss trace."""
    model.train()
    lik.train()
    params = list(model.parameters()) + list(lik.parameters())
    opt = torch.optim.Adam(params, lr=cfg.gp_lr)
    mll = gpytorch.mlls.VariationalELBO(lik, model, num_data=len(x))
    trace: list[float] = []
    for epoch in range(cfg.gp_epochs):
        order = torch.randperm(len(x), generator=gen)
        total = 0.0
        for start in range(0, len(x), cfg.batch_size):
            b = order[start : start + cfg.batch_size]
            opt.zero_grad()
            loss = -mll(model(x[b]), z[b])
            loss.backward()
            opt.step()
            total += loss.item() * len(b)
        if epoch % TRACE_EVERY == 0 or epoch == cfg.gp_epochs - 1:
            trace.append(total / len(x))
            if cfg.verbose:
                print(f"  GP epoch {epoch + 1}/{cfg.gp_epochs}: loss {trace[-1]:.4f}", flush=True)
    model.eval()
    lik.eval()
    return trace


class SkilledModel:
    """Fitted NN mean + residual LMC GP; ``predict`` works in raw target units."""

    def __init__(self, cfg: Config | None = None, seed: int = 0) -> None:
        self.cfg = cfg or Config()
        self.seed = seed
        self.times = FitTimes()

    def fit(
        self, states: np.ndarray, actions: np.ndarray, next_states: np.ndarray, rewards: np.ndarray
    ) -> SkilledModel:
        cfg = self.cfg
        torch.manual_seed(self.seed)  # GPyTorch draws some initial values from the global RNG.
        gen = torch.Generator().manual_seed(self.seed)
        rng = np.random.default_rng(self.seed)
        t0 = time.perf_counter()
        xa = np.concatenate([states, actions], axis=1)
        self.x_mean = xa.mean(0)
        std = xa.std(0, ddof=1)
        self.x_std = np.where(std < MIN_STD, 1.0, std)
        x = (xa - self.x_mean) / self.x_std
        y = _targets(states, next_states, rewards)
        self.y_mean = np.zeros(y.shape[1])
        self.y_std = np.ones(y.shape[1])
        if cfg.nn_zscore_targets:
            y_std = y.std(0, ddof=1)
            self.y_mean, self.y_std = y.mean(0), np.where(y_std < MIN_STD, 1.0, y_std)
        x32 = torch.as_tensor(x, dtype=torch.float32)
        y32 = torch.as_tensor((y - self.y_mean) / self.y_std, dtype=torch.float32)
        self.net, train_idx, epochs = train_nn(x32, y32, cfg, gen)
        t1 = time.perf_counter()

        idx = rng.choice(train_idx.numpy(), size=min(cfg.gp_points, len(train_idx)), replace=False)
        resid = y[idx] - self._nn(x[idx])[0]
        self.e_mean = resid.mean(0)
        e_std = resid.std(0, ddof=1)
        self.e_std = np.where(e_std < MIN_STD, 1.0, e_std)
        z = (resid - self.e_mean) / self.e_std
        self.gp, self.lik, info = init_gp(x[idx], z, cfg, rng)
        xg = torch.as_tensor(x[idx], dtype=torch.float64)
        zg = torch.as_tensor(z, dtype=torch.float64)
        trace = train_gp(self.gp, self.lik, xg, zg, cfg, gen)
        t2 = time.perf_counter()
        self.times = FitTimes(t1 - t0, t2 - t1, epochs, trace[-1], trace, info)
        self.gp_inputs = xg
        return self

    def _nn(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """NN mean and variance heads at normalized inputs, in raw target units."""
        with torch.no_grad():
            mean, logvar = self.net(torch.as_tensor(x, dtype=torch.float32))
        mean = mean.double().numpy() * self.y_std + self.y_mean
        return mean, torch.exp(logvar).double().numpy() * self.y_std**2

    def _latents(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-latent marginal mean and variance at x (QxN each), in z-scored units."""
        base = self.gp.variational_strategy.base_variational_strategy
        dist = base(x, diag=True)
        return dist.mean, dist.variance

    def predict(self, states: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, ...]:
        """Return (mean NxT, cov NxTxT, nn_mean NxT, nn_var NxT) in raw target units."""
        x = (np.concatenate([states, actions], axis=1) - self.x_mean) / self.x_std
        nn_mean, nn_var = self._nn(x)
        with torch.no_grad():
            means, variances = [], []
            x64 = torch.as_tensor(x, dtype=torch.float64)
            for start in range(0, len(x64), 500):
                mu_q, var_q = self._latents(x64[start : start + 500])
                means.append(mu_q)
                variances.append(var_q)
            mu_q, var_q = torch.cat(means, 1).numpy(), torch.cat(variances, 1).numpy()
            a = self.gp.variational_strategy.lmc_coefficients.numpy()  # QxT
            noise = (self.lik.task_noises + self.lik.noise).numpy()
        # LMCVariationalStrategy adds jitter_val to the diagonal of the mixed covariance.
        jitter = self.gp.variational_strategy.jitter_val
        mu_z = mu_q.T @ a  # NxT
        cov_z = np.einsum("qn,qs,qt->nst", var_q, a, a) + np.diag(noise + jitter)[None]
        mean = nn_mean + self.e_mean + mu_z * self.e_std
        cov = cov_z * self.e_std[None, :, None] * self.e_std[None, None, :]
        return mean, cov, nn_mean, nn_var

    def check_against_gpytorch(self, states: np.ndarray, actions: np.ndarray) -> float:
        """Max abs difference of ``predict`` from GPyTorch's own joint predictive (few points)."""
        mean, cov, nn_mean, _ = self.predict(states, actions)
        x = (np.concatenate([states, actions], axis=1) - self.x_mean) / self.x_std
        with torch.no_grad(), gpytorch.settings.fast_pred_var(False):
            out = self.lik(self.gp(torch.as_tensor(x, dtype=torch.float64)))
            full = out.covariance_matrix.numpy()
            gmean = out.mean.numpy()
        n, t = mean.shape
        worst = 0.0
        d = self.e_std
        for i in range(n):
            # MultitaskMultivariateNormal is point-major (interleaved): block i is rows i*t..i*t+t.
            block = full[i * t : (i + 1) * t, i * t : (i + 1) * t] * d[:, None] * d[None, :]
            worst = max(worst, float(np.abs(block - cov[i]).max()))
            m = nn_mean[i] + self.e_mean + gmean[i] * d
            worst = max(worst, float(np.abs(m - mean[i]).max()))
        return worst


def fit(train: dict[str, np.ndarray], cfg: Config | None = None, seed: int = 0) -> SkilledModel:
    """Fit on a dict with ``states``, ``actions``, ``next_states``, ``rewards``."""
    return SkilledModel(cfg, seed).fit(
        train["states"], train["actions"], train["next_states"], train["rewards"]
    )
