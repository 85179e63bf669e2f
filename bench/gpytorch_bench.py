"""GPyTorch baselines for HOT-GP's residual model at HalfCheetah sizes (not a test).

Parts (``--parts``, comma separated, default all):
  pred   tuned GPyTorch prediction: the base ``VariationalStrategy`` called once on the whole
         batch (one K_zz Cholesky per latent, cached in eval mode), each latent's marginal
         mean/variance mixed by A into the per-point T x T covariance (einsum) + likelihood
         noise + output jitter, then one HOT-GP draw per point (reward r ~ N(mu_r, sigma_r^2)
         truncated to [F^-1(q_lo), inf) with q_lo = 0.5, states = conditional mean given r).
  ref    the reference layout (reference-code-notes.md §7): inputs reshaped to [B, Q, 1, D]
         so every (point, latent) pair is its own batch element with its own K_zz Cholesky,
         through the full LMC model and likelihood, same HOT-GP draw. ``reference_layout_tps``
         clears GPyTorch's Cholesky cache before each call (training, and the first chunk of
         each model update); ``reference_layout_cached_tps`` keeps it (later eval chunks).
  elbo   one ELBO Adam step (forward, backward, step over all GP + likelihood parameters,
         lr 5e-3) at minibatch 256 on 1000 points.
  refit  a whole model update on 20k synthetic transitions: NN (4 x 200 SiLU, mean and
         log-variance heads with mbrl-lib's soft log-variance bounds, Gaussian NLL, Adam lr
         1e-3, batch 256, 80/20 split, early stopping patience 5 at 1% relative improvement
         of the validation MSE, best weights restored), then the GP on 1000 residuals drawn
         without replacement from the training split, ``--gp-epochs`` epochs of 4 steps
         (batches 256, 256, 256, 232).

GP work is float64 with ``torch.set_num_threads(--threads)`` (default 2); the NN uses
``--nn-dtype`` (default float32, as the reference).

Synthetic data (``synthetic``; seed ``--seed``, default 0, numpy PCG64): x ~ N(0, I_D);
y = tanh(x W1 + b1) W2 + 0.3 sin(x[:, :T]) + eps, W1 ~ N(0, 1/D) (D x 64), b1 ~ U(-1, 1),
W2 ~ N(0, 1/64) (64 x T), eps ~ N(0, diag(sigma(x)^2)) with
sigma(x) = 0.05 + 0.1 * logistic(x[:, 0]). The GP parameters for pred/ref/elbo are
``hotgp_bench.gpytorch_models.randomize`` draws (inducing inputs ~ N(0, 1), as the inputs).

Prints one JSON object and writes it to ``--out`` if given. Run from the repo root:
  .venv/bin/python bench/gpytorch_bench.py --out runs/gpytorch_bench.json
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gpytorch
import numpy as np
import torch

from hotgp_bench import gpytorch_models as gm

DTYPE = torch.float64


def synthetic(n: int, d: int, t: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    g = np.random.default_rng(seed)
    w1 = g.normal(scale=1.0 / math.sqrt(d), size=(d, 64))
    b1 = g.uniform(-1.0, 1.0, size=64)
    w2 = g.normal(scale=1.0 / 8.0, size=(64, t))
    x = g.normal(size=(n, d))
    sigma = 0.05 + 0.1 / (1.0 + np.exp(-x[:, :1]))
    y = np.tanh(x @ w1 + b1) @ w2 + 0.3 * np.sin(x[:, :t]) + sigma * g.normal(size=(n, t))
    return x, y


def timed(fn: Callable[[], Any], repeats: int, warmup: int) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def hot_gp_draw(
    mean: torch.Tensor, cov: torch.Tensor, q_lo: float, gen: torch.Generator
) -> torch.Tensor:
    """[N, T] next outputs: truncated-normal reward (last output), conditional-mean states."""
    mu_r = mean[:, -1]
    s_rr = cov[:, -1, -1]
    u = torch.rand(mu_r.shape, generator=gen, dtype=mean.dtype)
    z = torch.special.ndtri(q_lo + u * (1.0 - q_lo))
    r = mu_r + s_rr.sqrt() * z
    ds = mean[:, :-1] + cov[:, :-1, -1] * ((r - mu_r) / s_rr).unsqueeze(-1)
    return torch.cat([ds, r.unsqueeze(-1)], dim=-1)


def make_gp(sizes: gm.Sizes, seed: int) -> tuple[gm.LMCSVGP, Any]:
    model, lik = gm.build(sizes, seed=seed)
    gm.randomize(model, lik, np.random.default_rng(seed))
    return model, lik


def bench_pred(args: argparse.Namespace, sizes: gm.Sizes) -> dict[str, Any]:
    model, lik = make_gp(sizes, args.seed)
    model.eval()
    lik.eval()
    x, _ = synthetic(args.pred_batch, sizes.dim, sizes.tasks, args.seed + 1)
    xt = torch.as_tensor(x, dtype=DTYPE)
    base = model.base_strategy
    gen = torch.Generator().manual_seed(args.seed)
    with torch.no_grad():
        a_mix = model.variational_strategy.lmc_coefficients.detach()  # [Q, T]
        noise = torch.diag(lik.task_noises + lik.noise) + model.variational_strategy.jitter_val * (
            torch.eye(sizes.tasks, dtype=DTYPE)
        )

    def step() -> torch.Tensor:
        with torch.no_grad():
            lat = base(xt)  # batch [Q], N points
            mu, var = lat.mean, lat.variance  # [Q, N]
            mean = mu.mT @ a_mix  # [N, T]
            cov = torch.einsum("qn,qs,qt->nst", var, a_mix, a_mix) + noise
            return hot_gp_draw(mean, cov, args.q_lo, gen)

    res: dict[str, Any] = {}
    for name, ctx in (("plain", None), ("fast_pred_var", gpytorch.settings.fast_pred_var)):
        if ctx is None:
            times = timed(step, args.repeats, 3)
        else:
            with ctx():
                times = timed(step, args.repeats, 3)
        res[f"gpytorch_pred_tps_{name}"] = args.pred_batch / statistics.median(times)
    res["gpytorch_pred_tps"] = max(
        res["gpytorch_pred_tps_plain"], res["gpytorch_pred_tps_fast_pred_var"]
    )

    # Sanity: the tuned path equals the full LMC model's per-point blocks.
    with torch.no_grad():
        lat = base(xt[:20])
        cov = torch.einsum("qn,qs,qt->nst", lat.variance, a_mix, a_mix) + noise
        _, _, want = gm.predict_blocks(model, lik, xt[:20])
        res["pred_check_max_abs_err"] = float(np.abs(cov.numpy() - want).max())
    return res


def bench_ref(args: argparse.Namespace, sizes: gm.Sizes) -> dict[str, Any]:
    model, lik = make_gp(sizes, args.seed)
    model.eval()
    lik.eval()
    b = args.ref_batch
    x, _ = synthetic(b, sizes.dim, sizes.tasks, args.seed + 2)
    xr = torch.as_tensor(x, dtype=DTYPE)[:, None, None, :].expand(b, sizes.latents, 1, sizes.dim)
    base = model.base_strategy
    gen = torch.Generator().manual_seed(args.seed)

    def step(clear: bool) -> torch.Tensor:
        if clear:
            base._clear_cache()
        with torch.no_grad():
            ydist = lik(model(xr))  # batch [B], event [1, T]
            mean = ydist.mean[:, 0, :]
            cov = ydist.covariance_matrix  # [B, T, T]
            return hot_gp_draw(mean, cov, args.q_lo, gen)

    cold = timed(lambda: step(True), args.repeats, 1)
    warm = timed(lambda: step(False), args.repeats, 1)
    return {
        "reference_layout_tps": b / statistics.median(cold),
        "reference_layout_cached_tps": b / statistics.median(warm),
    }


def gp_train_steps(
    model: gm.LMCSVGP,
    lik: Any,
    x: torch.Tensor,
    y: torch.Tensor,
    batch: int,
    epochs: int,
    lr: float,
    gen: torch.Generator,
    step_times: list[float] | None = None,
) -> float:
    model.train()
    lik.train()
    mll = gpytorch.mlls.VariationalELBO(lik, model, num_data=x.shape[0])
    opt = torch.optim.Adam([*model.parameters(), *lik.parameters()], lr=lr)
    loss_val = math.nan
    for _ in range(epochs):
        perm = torch.randperm(x.shape[0], generator=gen)
        for i in range(0, x.shape[0], batch):
            idx = perm[i : i + batch]
            t0 = time.perf_counter()
            opt.zero_grad()
            loss = -mll(model(x[idx]), y[idx])
            loss.backward()
            opt.step()
            if step_times is not None:
                step_times.append(time.perf_counter() - t0)
            loss_val = float(loss.detach())
    return loss_val


def bench_elbo(args: argparse.Namespace, sizes: gm.Sizes) -> dict[str, Any]:
    model, lik = make_gp(sizes, args.seed)
    x, y = synthetic(args.gp_n, sizes.dim, sizes.tasks, args.seed + 3)
    xt, yt = torch.as_tensor(x, dtype=DTYPE), torch.as_tensor(y, dtype=DTYPE)
    gen = torch.Generator().manual_seed(args.seed)
    times: list[float] = []
    steps_per_epoch = math.ceil(args.gp_n / args.elbo_batch)
    epochs = math.ceil((args.elbo_steps + 3) / steps_per_epoch)
    gp_train_steps(model, lik, xt, yt, args.elbo_batch, epochs, 5e-3, gen, times)
    # Drop 3 warm-up steps and keep full-size minibatches (each epoch's last one is smaller).
    last = args.gp_n - (steps_per_epoch - 1) * args.elbo_batch
    full = [
        t
        for k, t in enumerate(times)
        if k >= 3 and (k % steps_per_epoch != steps_per_epoch - 1 or last == args.elbo_batch)
    ]
    return {"gpytorch_elbo_step_ms": 1e3 * statistics.median(full), "elbo_steps_timed": len(full)}


class GaussianMLP(torch.nn.Module):
    """4 x 200 SiLU trunk, mean and log-variance heads; mbrl-lib's soft log-variance bounds."""

    def __init__(self, d: int, t: int, hidden: int = 200, layers: int = 4) -> None:
        super().__init__()
        mods: list[torch.nn.Module] = []
        width = d
        for _ in range(layers):
            mods += [torch.nn.Linear(width, hidden), torch.nn.SiLU()]
            width = hidden
        self.trunk = torch.nn.Sequential(*mods)
        self.mean = torch.nn.Linear(hidden, t)
        self.logvar = torch.nn.Linear(hidden, t)
        self.min_logvar = torch.nn.Parameter(-10.0 * torch.ones(t))
        self.max_logvar = torch.nn.Parameter(0.5 * torch.ones(t))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.trunk(x)
        lv = self.logvar(h)
        lv = self.max_logvar - torch.nn.functional.softplus(self.max_logvar - lv)
        lv = self.min_logvar + torch.nn.functional.softplus(lv - self.min_logvar)
        return self.mean(h), lv

    def nll(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        mu, lv = self(x)
        loss = (((mu - y) ** 2) * torch.exp(-lv) + lv).mean(-1).sum() / x.shape[0]
        return loss + 0.01 * (self.max_logvar.sum() - self.min_logvar.sum())


def train_nn(
    args: argparse.Namespace, x: torch.Tensor, y: torch.Tensor, gen: torch.Generator
) -> tuple[GaussianMLP, dict[str, Any]]:
    n = x.shape[0]
    perm = torch.randperm(n, generator=gen)
    n_train = int(0.8 * n)
    tr, va = perm[:n_train], perm[n_train:]
    net = GaussianMLP(x.shape[1], y.shape[1]).to(x.dtype)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)

    def val_mse() -> float:
        with torch.no_grad():
            return float(((net(x[va])[0] - y[va]) ** 2).mean())

    best = val_mse()
    best_state = copy.deepcopy(net.state_dict())
    since, epochs = 0, 0
    while epochs < args.nn_max_epochs:
        epochs += 1
        order = tr[torch.randperm(n_train, generator=gen)]
        for i in range(0, n_train, 256):
            idx = order[i : i + 256]
            opt.zero_grad()
            net.nll(x[idx], y[idx]).backward()
            opt.step()
        score = val_mse()
        if (best - score) / abs(best) > 0.01:
            best, since = score, 0
            best_state = copy.deepcopy(net.state_dict())
        else:
            since += 1
            if since >= 5:
                break
    net.load_state_dict(best_state)
    return net, {"nn_epochs": epochs, "nn_best_val_mse": best, "train_idx": tr}


def bench_refit(args: argparse.Namespace, sizes: gm.Sizes) -> dict[str, Any]:
    nn_dtype = {"float32": torch.float32, "float64": torch.float64}[args.nn_dtype]
    x, y = synthetic(args.refit_n, sizes.dim, sizes.tasks, args.seed + 4)
    gen = torch.Generator().manual_seed(args.seed)
    t0, c0 = time.perf_counter(), time.process_time()
    xn, yn = torch.as_tensor(x, dtype=nn_dtype), torch.as_tensor(y, dtype=nn_dtype)
    net, info = train_nn(args, xn, yn, gen)
    t1, c1 = time.perf_counter(), time.process_time()
    tr = info.pop("train_idx")
    sub = tr[torch.randperm(tr.shape[0], generator=gen)[: args.gp_n]]
    with torch.no_grad():
        resid = (yn[sub] - net(xn[sub])[0]).to(DTYPE)
    xg = xn[sub].to(DTYPE)
    model, lik = gm.build(sizes, seed=args.seed)
    with torch.no_grad():  # inducing inputs: random training inputs per latent
        for q in range(sizes.latents):
            pick = torch.randperm(xg.shape[0], generator=gen)[: sizes.inducing]
            model.base_strategy.inducing_points[q].copy_(xg[pick])
    loss = gp_train_steps(model, lik, xg, resid, 256, args.gp_epochs, 5e-3, gen)
    t2, c2 = time.perf_counter(), time.process_time()
    return {
        "refit_nn_s": t1 - t0,
        "refit_gp_s": t2 - t1,
        "refit_total_s": t2 - t0,
        "refit_gp_s_per_epoch": (t2 - t1) / max(args.gp_epochs, 1),
        # CPU seconds of this process (all threads): less sensitive to a shared machine.
        "refit_nn_cpu_s": c1 - c0,
        "refit_gp_cpu_s": c2 - c1,
        "gp_final_neg_elbo": loss,
        "resid_std": float(resid.std()),
        **info,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--parts", default="pred,ref,elbo,refit")
    p.add_argument("--out", type=Path)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--dim", type=int, default=23)
    p.add_argument("--tasks", type=int, default=18)
    p.add_argument("--latents", type=int, default=18)
    p.add_argument("--inducing", type=int, default=100)
    p.add_argument("--pred-batch", type=int, default=1000)
    p.add_argument("--ref-batch", type=int, default=100)
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--q-lo", type=float, default=0.5)
    p.add_argument("--elbo-batch", type=int, default=256)
    p.add_argument("--elbo-steps", type=int, default=24)
    p.add_argument("--gp-n", type=int, default=1000)
    p.add_argument("--gp-epochs", type=int, default=200)
    p.add_argument("--refit-n", type=int, default=20000)
    p.add_argument("--nn-max-epochs", type=int, default=200)
    p.add_argument("--nn-dtype", choices=["float32", "float64"], default="float32")
    args = p.parse_args()

    torch.set_num_threads(args.threads)
    sizes = gm.Sizes(args.dim, args.tasks, args.latents, args.inducing)
    parts = [s.strip() for s in args.parts.split(",") if s.strip()]
    runners = {"pred": bench_pred, "ref": bench_ref, "elbo": bench_elbo, "refit": bench_refit}
    unknown = set(parts) - set(runners)
    if unknown:
        p.error(f"unknown parts: {sorted(unknown)}")
    result: dict[str, Any] = {
        "D": sizes.dim,
        "T": sizes.tasks,
        "Q": sizes.latents,
        "M": sizes.inducing,
        "pred_batch": args.pred_batch,
        "ref_batch": args.ref_batch,
        "elbo_batch": args.elbo_batch,
        "gp_n": args.gp_n,
        "gp_epochs": args.gp_epochs,
        "refit_n": args.refit_n,
        "q_lo": args.q_lo,
        "threads": args.threads,
        "nn_dtype": args.nn_dtype,
        "gp_dtype": "float64",
        "torch": torch.__version__,
        "gpytorch": gpytorch.__version__,
        "machine": platform.processor() or platform.machine(),
        "parts": parts,
        "loadavg_1min_start": os.getloadavg()[0],
    }
    for name in parts:
        t0 = time.perf_counter()
        result.update(runners[name](args, sizes))
        result[f"{name}_wall_s"] = time.perf_counter() - t0
        print(f"[gpytorch_bench] {name} done in {result[f'{name}_wall_s']:.1f}s", file=sys.stderr)
    result["loadavg_1min_end"] = os.getloadavg()[0]
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
