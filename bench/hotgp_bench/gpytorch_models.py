"""GPyTorch builders for HOT-GP's residual model (the oracle for the Rust implementation).

The model is the authors' structure (reference-code-notes.md §1.3): Q latent GPs, each a
zero-mean GP with ``ScaleKernel(MaternKernel(nu=2.5, ARD))`` and its own M learned
inducing inputs, a whitened ``VariationalStrategy`` with ``CholeskyVariationalDistribution``
(batch shape [Q]), mixed into T outputs by ``LMCVariationalStrategy``, and a
``MultitaskGaussianLikelihood(num_tasks=T, rank=0)`` (per-task plus global noise).

Jitter (GPyTorch 1.15.2, float64): ``settings.variational_cholesky_jitter`` is 1e-6 for
double (1e-4 for float). ``VariationalStrategy.jitter_val`` (j1) is added to k(Z, Z) before
its Cholesky *and* to the diagonal of the latent prior k(X, X) (``data_data_covar.add_jitter``
in ``VariationalStrategy.forward``), so each latent variance is k(x,x) + j1 - a'a + a'Sa.
``LMCVariationalStrategy.jitter_val`` (j2) is added to the diagonal of the mixed
(N*T x N*T) covariance of f. The builders here pass both explicitly.

The one GPyTorch LMC model of the repository: tests/test_oracle_gpytorch.py checks the
Rust model against it, bench/gpytorch_bench.py times it, and
bench/quality/gpytorch_skilled.py fits it (with GPyTorch's default jitter, ``None``) as the
skilled user's residual GP.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import gpytorch
import numpy as np
import torch

# GPyTorch's own float64 default, gpytorch.settings.variational_cholesky_jitter.
F64_DEFAULT_JITTER: float = 1e-6


class LMCSVGP(gpytorch.models.ApproximateGP):
    """Q whitened SVGP latents (scaled Matérn-5/2, ARD) mixed by an LMC into T outputs."""

    def __init__(
        self,
        inducing_points: torch.Tensor,
        num_tasks: int,
        kzz_jitter: float | None = F64_DEFAULT_JITTER,
        output_jitter: float | None = F64_DEFAULT_JITTER,
    ) -> None:
        num_latents, _, dim = inducing_points.shape
        batch = torch.Size([num_latents])
        var_dist = gpytorch.variational.CholeskyVariationalDistribution(
            inducing_points.size(-2), batch_shape=batch
        )
        base = gpytorch.variational.VariationalStrategy(
            self,
            inducing_points,
            var_dist,
            learn_inducing_locations=True,
            jitter_val=kzz_jitter,
        )
        strategy = gpytorch.variational.LMCVariationalStrategy(
            base,
            num_tasks=num_tasks,
            num_latents=num_latents,
            latent_dim=-1,
            jitter_val=output_jitter,
        )
        super().__init__(strategy)
        self.mean_module = gpytorch.means.ZeroMean(batch_shape=batch)
        self.covar_module = gpytorch.kernels.ScaleKernel(
            gpytorch.kernels.MaternKernel(nu=2.5, ard_num_dims=dim, batch_shape=batch),
            batch_shape=batch,
        )

    def forward(self, x: torch.Tensor) -> gpytorch.distributions.MultivariateNormal:
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))

    @property
    def base_strategy(self) -> gpytorch.variational.VariationalStrategy:
        return self.variational_strategy.base_variational_strategy


@dataclass
class Sizes:
    dim: int  # D
    tasks: int  # T
    latents: int  # Q
    inducing: int  # M


def build(
    sizes: Sizes,
    dtype: torch.dtype = torch.float64,
    kzz_jitter: float | None = F64_DEFAULT_JITTER,
    output_jitter: float | None = F64_DEFAULT_JITTER,
    seed: int = 0,
) -> tuple[LMCSVGP, gpytorch.likelihoods.MultitaskGaussianLikelihood]:
    """Build model + likelihood with GPyTorch's default initialization (inducing ~ N(0,1))."""
    gen = torch.Generator().manual_seed(seed)
    z = torch.randn(sizes.latents, sizes.inducing, sizes.dim, generator=gen, dtype=dtype)
    model = LMCSVGP(z, sizes.tasks, kzz_jitter=kzz_jitter, output_jitter=output_jitter)
    lik = gpytorch.likelihoods.MultitaskGaussianLikelihood(num_tasks=sizes.tasks, rank=0)
    return model.to(dtype), lik.to(dtype)


def randomize(
    model: LMCSVGP,
    lik: gpytorch.likelihoods.MultitaskGaussianLikelihood,
    rng: np.random.Generator,
) -> None:
    """Random well-conditioned parameters, written through GPyTorch's own setters."""
    base = model.base_strategy
    q, m, d = base.inducing_points.shape
    t = model.variational_strategy.num_tasks
    dtype = base.inducing_points.dtype

    def tens(a: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(a, dtype=dtype)

    kern = model.covar_module
    kern.base_kernel.lengthscale = tens(rng.uniform(0.5, 2.0, size=(q, 1, d)))
    kern.outputscale = tens(rng.uniform(0.5, 2.0, size=(q,)))
    vd = base._variational_distribution
    chol = np.tril(rng.normal(0.0, 0.1, size=(q, m, m)), -1)
    chol += np.stack([np.diag(rng.uniform(0.7, 1.3, size=m)) for _ in range(q)])
    with torch.no_grad():
        base.inducing_points.copy_(tens(rng.normal(0.0, 1.0, size=(q, m, d))))
        vd.variational_mean.copy_(tens(rng.normal(0.0, 0.5, size=(q, m))))
        vd.chol_variational_covar.copy_(tens(chol))
        model.variational_strategy.lmc_coefficients.copy_(tens(rng.normal(size=(q, t))))
        # Otherwise the first forward call re-initializes q(v) from the prior (m = 0, C = I).
        base.variational_params_initialized.fill_(1)
    lik.task_noises = tens(rng.uniform(0.05, 0.3, size=(t,)))
    lik.noise = tens(rng.uniform(0.05, 0.3, size=(1,)))


def read_params(
    model: LMCSVGP, lik: gpytorch.likelihoods.MultitaskGaussianLikelihood
) -> dict[str, Any]:
    """Constrained parameter values as GPyTorch uses them, in the oracle's in.json layout."""
    base = model.base_strategy
    vd = base._variational_distribution
    with torch.no_grad():
        ls = model.covar_module.base_kernel.lengthscale  # [Q, 1, D]
        os_ = model.covar_module.outputscale  # [Q]
        z = base.inducing_points
        mean = vd.variational_mean
        chol = vd.chol_variational_covar.tril()  # GPyTorch masks to the lower triangle
        latents = [
            {
                "outputscale": float(os_[i]),
                "lengthscale": ls[i, 0].tolist(),
                "inducing": z[i].tolist(),
                "var_mean": mean[i].tolist(),
                "var_chol": chol[i].tolist(),
            }
            for i in range(z.shape[0])
        ]
        return {
            "latents": latents,
            "lmc": model.variational_strategy.lmc_coefficients.tolist(),
            "task_noise": lik.task_noises.tolist(),
            "global_noise": float(lik.noise.reshape(())),
            "kzz_jitter": float(base.jitter_val),
            # GPyTorch adds the same j1 to the latent prior variance k(x, x) as well.
            "latent_var_jitter": float(base.jitter_val),
            "output_jitter": float(model.variational_strategy.jitter_val),
        }


def predict_blocks(
    model: LMCSVGP,
    lik: gpytorch.likelihoods.MultitaskGaussianLikelihood,
    x: torch.Tensor,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """GPyTorch's predictive mean [N,T], per-point cov of f [N,T,T] and of y [N,T,T].

    The joint N*T covariance is interleaved (index n*T + t); the per-point T x T blocks are
    its diagonal blocks. Cross-point covariances are discarded.
    """
    model.eval()
    lik.eval()
    with torch.no_grad():
        fdist = model(x)
        ydist = lik(fdist)
        n, t = fdist.mean.shape
        assert fdist._interleaved, "LMC output expected in interleaved layout"

        def blocks(dist: gpytorch.distributions.MultitaskMultivariateNormal) -> np.ndarray:
            dense = dist.covariance_matrix.reshape(n, t, n, t)
            idx = torch.arange(n)
            block: np.ndarray = dense[idx, :, idx, :].numpy().copy()  # [N, T, T]
            return block

        return fdist.mean.numpy().copy(), blocks(fdist), blocks(ydist)


def elbo_value(
    model: LMCSVGP,
    lik: gpytorch.likelihoods.MultitaskGaussianLikelihood,
    x: torch.Tensor,
    y: torch.Tensor,
    num_data: float,
) -> float:
    """``VariationalELBO(lik, model, num_data)(model(x), y)`` on the full batch, train mode."""
    model.train()
    lik.train()
    mll = gpytorch.mlls.VariationalELBO(lik, model, num_data=num_data)
    with torch.no_grad():
        return float(mll(model(x), y))


# ---------------------------------------------------------------------------------------
# Plain numpy reference (independent of GPyTorch), same semantics, from read_params() output.


def matern52(x1: np.ndarray, x2: np.ndarray, lengthscale: np.ndarray, scale: float) -> np.ndarray:
    diff = (x1[:, None, :] - x2[None, :, :]) / lengthscale
    r = np.sqrt(np.sum(diff * diff, axis=-1))
    s5r = math.sqrt(5.0) * r
    k: np.ndarray = scale * (1.0 + s5r + (5.0 / 3.0) * r * r) * np.exp(-s5r)
    return k


def numpy_reference(
    params: dict[str, Any], x: np.ndarray, y: np.ndarray | None, num_data: float
) -> dict[str, Any]:
    """mean [N,T], cov_f [N,T,T], cov [N,T,T] and the ELBO, computed with numpy/scipy."""
    from scipy.linalg import solve_triangular

    a_mix = np.asarray(params["lmc"])  # [Q, T]
    q, t = a_mix.shape
    n = x.shape[0]
    j1 = params["kzz_jitter"]
    jx = params.get("latent_var_jitter", j1)
    j2 = params["output_jitter"]
    lat_mean = np.zeros((n, q))
    lat_var = np.zeros((n, q))
    kl_total = 0.0
    for i, lat in enumerate(params["latents"]):
        z = np.asarray(lat["inducing"])
        ls = np.asarray(lat["lengthscale"])
        s = lat["outputscale"]
        mvec = np.asarray(lat["var_mean"])
        c = np.asarray(lat["var_chol"])
        mm = z.shape[0]
        kzz = matern52(z, z, ls, s) + j1 * np.eye(mm)
        chol = np.linalg.cholesky(kzz)
        kzx = matern52(z, x, ls, s)
        a = solve_triangular(chol, kzx, lower=True)  # [M, N]
        lat_mean[:, i] = a.T @ mvec
        ca = c.T @ a
        lat_var[:, i] = s + jx - np.sum(a * a, axis=0) + np.sum(ca * ca, axis=0)
        sdiag = np.sum(c * c, axis=1)
        kl_total += 0.5 * (
            np.sum(sdiag) + mvec @ mvec - mm - 2.0 * np.sum(np.log(np.abs(np.diag(c))))
        )
    mean = lat_mean @ a_mix
    cov_f = np.einsum("nq,qs,qt->nst", lat_var, a_mix, a_mix) + j2 * np.eye(t)[None]
    noise = np.asarray(params["task_noise"]) + params["global_noise"]
    cov = cov_f + np.diag(noise)[None]
    elbo = None
    if y is not None:
        var_f = np.einsum("ntt->nt", cov_f)
        ell = -0.5 * (((y - mean) ** 2 + var_f) / noise + np.log(noise) + math.log(2 * math.pi))
        elbo = float(ell.sum() / n - kl_total / num_data)
    return {"mean": mean, "cov_f": cov_f, "cov": cov, "elbo": elbo}
