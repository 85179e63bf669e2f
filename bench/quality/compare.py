"""Held-out quality of the Rust HOT-GP model against a skilled GPyTorch user's model.

For each task: random-policy transitions (``collect.py``; the first 5000 train, the next
1000 are held out, so held-out points come from later episodes), three models fit on the
same training set and scored on the same held-out set:

* ``rust``: ``target/release/hotgp-tool fit-predict`` (JSON in/out, default config);
* ``gpytorch``: ``gpytorch_skilled.py`` (NN mean + residual LMC SVGP);
* ``nn-head``: the NN mean's own diagonal Gaussian (mean and variance heads of the
  GPyTorch model's NN).

Metrics (targets y = [s' - s, r], raw units; the functions are in ``hotgp_bench.metrics``):
Every metric is taken over the outputs whose held-out targets are not constant (listed
as ``constant_outputs`` when there are any). An output that never changes (Reacher-v5's
target position: its two state-change components are exactly 0) says nothing about the
dynamics, yet it is covered by any interval of positive width, it adds -log sd per point
to the NLL for whatever small sd a model happens to give it (the Rust model pins it at
1e-9, GPyTorch's predicts ~1e-3), and in the shift metric its residual is divided by an
RMSE of pure model noise. The Gaussian metrics use the marginal over the other outputs
(the sub-block of mu and Sigma).
* ``nll``: mean over points of -log N(y | mu, Sigma) with the full covariance;
* ``cov50``/``cov90``: share of (point, output) pairs with |y - mu| <= z sqrt(Sigma_tt).
  ``mcov50``/``mcov90`` (reported, not a target) are the joint analogue: share of points
  whose squared Mahalanobis distance under the full Sigma is within the chi-square
  quantile;
* optimistic state shift at q_lo = 0.5: model shift_j = mean_n Sigma_{s_j r} / Sigma_rr *
  sigma_r * phi(0) / 0.5; empirical shift_j = mean of (y_sj - mu_sj) over held-out points
  with y_r - mu_r > 0; both over the state-residual RMSE of dim j. Reported: the norm
  ratio model/empirical, their cosine, and the median per-dim ratio over dims whose
  empirical shift exceeds 2 standard errors. To tell a reward-linked shift from
  selection noise and model bias, the same norm is also computed over ``SHIFT_NULL_DRAWS``
  random subsets of the same size that ignore the reward (``null_p95``: its 95th
  percentile; ``null_p``: the share of draws at least as large as the empirical norm).
  When ``null_p`` is large the empirical shift is not evidence of any coupling, and
  the ratio to it measures noise. Those subsets are i.i.d., but a model's errors persist
  along a trajectory, so ``block_null_p95``/``block_null_p`` also permute the reward
  residuals between whole runs of ``SHIFT_NULL_BLOCK`` consecutive points: the null that
  keeps that persistence;
* ``conditional`` (reported, not a target): the slope of the held-out state residuals on
  the model's expected state residual given the observed reward residual, point by point
  (see ``conditional_slope``): 1 when the map HOT-GP conditions with is right in size
  where the shift, an average over inputs, cannot see a coupling whose sign varies;
* supplementary (``long``, not a target): the same fits scored on ``N_LONG_TEST`` held-out
  points (the official ones first, then the transitions after them), and the empirical
  shift of each disjoint ``N_TEST``-point piece against the piece's model shift and
  against the empirical shift of the other points;
* fit wall time (seconds) and its ratio to GPyTorch's.

Run from the repo root:
  .venv/bin/python bench/quality/compare.py            # full (GPyTorch ~minutes per fit)
  .venv/bin/python bench/quality/compare.py --quick    # smoke run (50 GP epochs)
  .venv/bin/python bench/quality/compare.py --skip-rust --tasks Reacher-v5
Writes ``bench/quality/out/results.md`` and ``results.json``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import collect
import gpytorch_skilled
import numpy as np
import torch

from hotgp_bench.metrics import (
    Q_LO,
    SHIFT_NULL_BLOCK,
    conditional_slope,
    coverage,
    empirical_shift,
    gaussian_nll,
    joint_coverage,
    optimistic_shift,
    reward_state_correlations,
    varying_outputs,
)

HERE = Path(__file__).resolve().parent
REPO = HERE.parent.parent
OUT_DIR = HERE / "out"
RUST_TOOL = REPO / "target" / "release" / "hotgp-tool"
N_TRAIN = 5000
N_TEST = 1000
# The official held-out set is the first N_TEST of these; the whole LONG_TEST (the
# N_TEST plus the transitions after them) measures the shift with 10x less noise.
N_LONG_TEST = 10000
COVERAGE_LEVELS = (0.5, 0.9)
COVERAGE_TOLERANCE = 0.07
SHIFT_RATIO_BAND = (0.5, 2.0)
MAX_TIME_RATIO = 0.2
# NN weight decay per task (reference configs: 1e-5 on HalfCheetah, 5e-5 elsewhere).
NN_WEIGHT_DECAY = {"HalfCheetah-v5": 1e-5}
DEFAULT_WEIGHT_DECAY = 5e-5
QUICK_GP_EPOCHS = 50


@dataclass
class Prediction:
    mean: np.ndarray  # N x T
    cov: np.ndarray  # N x T x T
    fit_seconds: float
    extra: dict[str, Any]


def targets(data: dict[str, np.ndarray]) -> np.ndarray:
    return np.concatenate([data["next_states"] - data["states"], data["rewards"][:, None]], axis=1)


def split(
    data: dict[str, np.ndarray], n_test: int = N_TEST
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    train = {k: v[:N_TRAIN] for k, v in data.items()}
    test = {k: v[N_TRAIN : N_TRAIN + n_test] for k, v in data.items()}
    return train, test


def first_rows(pred: Prediction, n: int) -> Prediction:
    """The first ``n`` held-out rows of a prediction."""
    return Prediction(pred.mean[:n], pred.cov[:n], pred.fit_seconds, pred.extra)


# --- scoring ---------------------------------------------------------------------------


def evaluate(y: np.ndarray, pred: Prediction, keep: np.ndarray | None = None) -> dict[str, Any]:
    """Every metric of the module doc on held-out targets ``y`` (rows of ``pred``)."""
    keep = varying_outputs(y) if keep is None else keep
    if keep[-1] != y.shape[1] - 1:
        raise ValueError("the held-out reward is constant: the shift metric is undefined")
    # The marginal over the varying outputs (see the module doc); the reward stays last.
    y, mean, cov = y[:, keep], pred.mean[:, keep], pred.cov[:, keep][:, :, keep]
    metrics: dict[str, Any] = {
        "nll": float(gaussian_nll(y, mean, cov).mean()),
        "rmse": float(np.sqrt(((y - mean) ** 2).mean())),
        "fit_seconds": pred.fit_seconds,
    }
    for level in COVERAGE_LEVELS:
        metrics[f"cov{round(100 * level)}"] = coverage(y, mean, cov, level)
        metrics[f"mcov{round(100 * level)}"] = joint_coverage(y, mean, cov, level)
    metrics["constant_outputs"] = sorted(set(range(pred.mean.shape[1])) - set(keep.tolist()))
    metrics["shift"] = optimistic_shift(y, mean, cov)
    metrics["conditional"] = conditional_slope(y, mean, cov)
    metrics["reward_state_corr"] = reward_state_correlations(y, mean, cov)
    metrics["extra"] = pred.extra
    return metrics


def evaluate_long(y: np.ndarray, pred: Prediction) -> dict[str, Any]:
    """The Gaussian and shift metrics on the whole long held-out set, plus the spread of
    the empirical shift over its disjoint N_TEST-point pieces (the official set is the
    first piece): how much of the official figure is noise."""
    keep = varying_outputs(y[:N_TEST])  # the official set's outputs, so the sets agree
    full = evaluate(y, pred, keep)
    y, mean, cov = y[:, keep], pred.mean[:, keep], pred.cov[:, keep][:, :, keep]
    pieces = []
    for start in range(0, len(y) - N_TEST + 1, N_TEST):
        rows = np.arange(start, start + N_TEST)
        rest = np.setdiff1d(np.arange(len(y)), rows)
        sh = optimistic_shift(y[rows], mean[rows], cov[rows])
        piece = {
            k: sh[k]
            for k in (
                "empirical_norm",
                "model_norm",
                "norm_ratio",
                "cosine",
                "block_null_p95",
                "block_null_p",
            )
        }
        # The same held-out data as an oracle: how well one piece's empirical shift
        # predicts that of the other points (same model, same kind of episodes).
        here, there = (empirical_shift(y[r], mean[r]) for r in (rows, rest))
        piece["vs_rest_norm_ratio"] = float(np.linalg.norm(here) / np.linalg.norm(there))
        piece["vs_rest_cosine"] = float(
            here @ there / (np.linalg.norm(here) * np.linalg.norm(there))
        )
        pieces.append(piece)
    return {k: full[k] for k in ("nll", "rmse", "cov50", "cov90", "shift", "conditional")} | {
        "n": len(y),
        "pieces": pieces,
    }


# --- models ----------------------------------------------------------------------------


def fit_gpytorch(
    task: str,
    train: dict[str, np.ndarray],
    test: dict[str, np.ndarray],
    seed: int,
    gp_epochs: int,
    gp_lr: float,
) -> tuple[Prediction, Prediction]:
    cfg = gpytorch_skilled.Config(
        gp_epochs=gp_epochs,
        gp_lr=gp_lr,
        nn_weight_decay=NN_WEIGHT_DECAY.get(task, DEFAULT_WEIGHT_DECAY),
        verbose=True,
    )
    model = gpytorch_skilled.fit(train, cfg, seed)
    mean, cov, nn_mean, nn_var = model.predict(test["states"], test["actions"])
    check = model.check_against_gpytorch(test["states"][:4], test["actions"][:4])
    times = model.times
    extra = {
        "nn_seconds": times.nn_seconds,
        "gp_seconds": times.gp_seconds,
        "nn_epochs": times.nn_epochs,
        "gp_epochs": gp_epochs,
        "gp_lr": gp_lr,
        "gp_final_loss": times.gp_final_loss,
        "gp_loss_trace": times.gp_loss_trace,
        "max_abs_diff_vs_gpytorch_predictive": check,
        **times.extra,
    }
    gp = Prediction(mean, cov, times.total_seconds, extra)
    head = Prediction(nn_mean, np.stack([np.diag(v) for v in nn_var]), times.nn_seconds, {})
    return gp, head


def fit_rust(
    train: dict[str, np.ndarray],
    test: dict[str, np.ndarray],
    seed: int,
    tool: Path,
    config: dict[str, Any] | None = None,
) -> tuple[Prediction, Prediction]:
    """Run ``hotgp-tool fit-predict``; returns (full model, its NN's own diagonal head)."""
    request = {
        "train": {k: train[k].tolist() for k in ("states", "actions", "next_states", "rewards")},
        "test": {k: test[k].tolist() for k in ("states", "actions")},
        "seed": seed,
        "config": config or {},
    }
    with tempfile.TemporaryDirectory() as tmp:
        src, dst = Path(tmp) / "in.json", Path(tmp) / "out.json"
        src.write_text(json.dumps(request))
        t0 = time.perf_counter()
        proc = subprocess.run(
            [str(tool), "fit-predict", "--input", str(src), "--output", str(dst)],
            capture_output=True,
            text=True,
            check=False,
        )
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            raise RuntimeError(
                f"hotgp-tool fit-predict failed ({proc.returncode}):\n{proc.stderr[-4000:]}"
            )
        out = json.loads(dst.read_text())
    mean, cov = np.asarray(out["mean"], dtype=np.float64), np.asarray(out["cov"], dtype=np.float64)
    k, t = len(test["states"]), train["states"].shape[1] + 1
    if mean.shape != (k, t) or cov.shape != (k, t, t):
        raise RuntimeError(
            f"hotgp-tool returned mean {mean.shape}, cov {cov.shape}; "
            f"expected ({k}, {t}) and ({k}, {t}, {t})"
        )
    if not (np.isfinite(mean).all() and np.isfinite(cov).all()):
        raise RuntimeError("hotgp-tool returned non-finite values")
    extra = {
        "process_wall_seconds": wall,
        "stderr_tail": proc.stderr[-2000:],
        "report": out.get("report", {}),
    }
    nn_mean = np.asarray(out["nn_mean"], dtype=np.float64)
    nn_var = np.asarray(out["nn_var"], dtype=np.float64)
    fit_seconds = float(out.get("fit_seconds", wall))
    head = Prediction(nn_mean, np.stack([np.diag(v) for v in nn_var]), fit_seconds, {})
    return Prediction(mean, cov, fit_seconds, extra), head


# --- report ----------------------------------------------------------------------------


def pass_fail(res: dict[str, dict[str, Any]]) -> dict[str, bool]:
    """Targets for the Rust model (only meaningful when it ran)."""
    rust, gp, head = res["rust"], res["gpytorch"], res["nn-head"]
    checks = {
        "nll_better_than_gpytorch": rust["nll"] < gp["nll"],
        "nll_better_than_nn_head": rust["nll"] < head["nll"],
    }
    for level in COVERAGE_LEVELS:
        key = f"cov{round(100 * level)}"
        checks[f"{key}_within_7pts"] = abs(rust[key] - level) <= COVERAGE_TOLERANCE
    lo, hi = SHIFT_RATIO_BAND
    checks["shift_norm_ratio_in_band"] = lo <= rust["shift"]["norm_ratio"] <= hi
    checks["fit_time_under_fifth"] = rust["fit_seconds"] < MAX_TIME_RATIO * gp["fit_seconds"]
    return checks


def spread(values: list[float]) -> str:
    return f"{np.median(values):.2f} ({min(values):.2f}–{max(values):.2f})"


def conditional_cell(c: dict[str, Any]) -> str:
    if math.isnan(c["slope"]):
        return "— (no coupling)"
    return f"{c['slope']:.2f} [{c['slope_lo']:.2f}, {c['slope_hi']:.2f}], {c['r2_gain']:+.3f}"


def markdown(results: dict[str, Any]) -> str:
    lines = [
        (
            "| task | model | NLL/pt | RMSE | cov50 | cov90 | joint cov50/90 | shift ‖m‖/‖e‖ | cos "
            "| median ratio (sig dims) | max\\|corr\\| pred / emp | ‖e‖ (null p95, p; block) "
            "| centred (null p95, p) | conditional slope [95%], R² gain | fit s "
            "| fit ratio vs GPyTorch |"
        ),
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for task, res in results["tasks"].items():
        gp_time = res["models"]["gpytorch"]["fit_seconds"]
        for name, m in res["models"].items():
            sh, rc = m["shift"], m["reward_state_corr"]
            ratio = m["fit_seconds"] / gp_time if name in ("rust", "gpytorch") else float("nan")
            cells = [
                task,
                name,
                f"{m['nll']:.3f}",
                f"{m['rmse']:.3f}",
                f"{m['cov50']:.3f}",
                f"{m['cov90']:.3f}",
                f"{m['mcov50']:.2f} / {m['mcov90']:.2f}",
                f"{sh['norm_ratio']:.2f}",
                f"{sh['cosine']:.2f}",
                f"{sh['median_ratio_significant']:.2f} ({sh['n_significant']})",
                f"{rc['max_abs_predicted']:.2f} / {rc['max_abs_empirical']:.2f}",
                (
                    f"{sh['empirical_norm']:.3f} ({sh['null_p95']:.3f}, {sh['null_p']:.2f}; "
                    f"{sh['block_null_p95']:.3f}, {sh['block_null_p']:.2f})"
                ),
                f"{sh['centred_norm']:.3f} ({sh['null_centred_p95']:.3f}, {sh['null_centred_p']:.2f})",
                conditional_cell(m["conditional"]),
                f"{m['fit_seconds']:.1f}",
                "" if math.isnan(ratio) else f"{ratio:.3f}",
            ]
            lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    lines.append(
        "nn-head: the GPyTorch model's NN mean with its own variance head (fit s = NN only); "
        "rust-nn-head: the same for the Rust model's NN (fit s = whole Rust fit). "
        "Their shift is 0 by construction (diagonal). Fit s of rust/gpytorch = NN + GP. "
        "Every metric leaves out the outputs constant on the held-out set (see the module doc). "
        "‖e‖: the empirical shift's norm; null p95 and p: the same norm over random subsets "
        "of the same size that ignore the reward (p = share of subsets at least as large); "
        f"block: the same with the reward residuals of whole runs of {SHIFT_NULL_BLOCK} "
        "consecutive points permuted, which keeps the errors' persistence along a trajectory; "
        "centred: with the mean residual (bias) subtracted first. Conditional slope: the "
        "least-squares slope of the held-out state residuals on the model's expected ones "
        "given the observed reward residual (Sigma_sr / Sigma_rr * e_r), 1 when the model's "
        f"reward-to-state map is right point by point (95% interval: runs of {SHIFT_NULL_BLOCK} "
        "points resampled); R² gain: the share of the state residuals' square it removes."
    )
    lines += [
        "",
        (
            f"Long held-out set: the official {N_TEST} points and the {N_LONG_TEST - N_TEST} after "
            f"them ({N_LONG_TEST} in all, same fits). Supplementary, not a target: the shift on "
            f"{N_LONG_TEST} points has ~{math.sqrt(N_LONG_TEST / N_TEST):.0f}x less noise, and the "
            f"{N_LONG_TEST // N_TEST} disjoint {N_TEST}-point pieces show how far the official "
            "figure moves with the choice of held-out episodes. Piece vs rest: one piece's "
            "empirical shift against that of the other points, for the same model: what a model "
            "that knew the empirical shift of one held-out set exactly would score on another. "
            "Debiased: the centred shift's norm with the noise's share taken out, "
            "sqrt(‖c‖² − E‖n‖²), E‖n‖² from the block null (reliable with many runs, as here; "
            "not on 1000 points)."
        ),
        "",
        (
            "| task | model | NLL/pt | cov50 | cov90 | ‖e‖ (block null p95, p) | ‖m‖ | ratio | cos "
            "| debiased centred ‖e‖, ratio | conditional slope [95%], R² gain "
            f"| per-{N_TEST} ‖e‖ min–max | per-{N_TEST} ratio min–max | pieces with block p < 0.05 "
            "| piece vs rest: ‖e‖ ratio, cos (median, min–max) |"
        ),
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for task, res in results["tasks"].items():
        for name, m in res.get("long", {}).items():
            sh, pc = m["shift"], m["pieces"]
            emp = [p["empirical_norm"] for p in pc]
            rat = [p["norm_ratio"] for p in pc]
            cells = [
                task,
                name,
                f"{m['nll']:.3f}",
                f"{m['cov50']:.3f}",
                f"{m['cov90']:.3f}",
                f"{sh['empirical_norm']:.3f} ({sh['block_null_p95']:.3f}, {sh['block_null_p']:.3f})",
                f"{sh['model_norm']:.3f}",
                f"{sh['norm_ratio']:.2f}",
                f"{sh['cosine']:.2f}",
                f"{sh['debiased_centred_norm']:.3f}, {sh['norm_ratio_debiased']:.2f}",
                conditional_cell(m["conditional"]),
                f"{min(emp):.3f}–{max(emp):.3f}",
                f"{min(rat):.2f}–{max(rat):.2f}",
                f"{sum(p['block_null_p'] < 0.05 for p in pc)} of {len(pc)}",
                spread([p["vs_rest_norm_ratio"] for p in pc])
                + "; "
                + spread([p["vs_rest_cosine"] for p in pc]),
            ]
            lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    for task, res in results["tasks"].items():
        const = next(iter(res["models"].values()), {}).get("constant_outputs", [])
        if const:
            lines.append(f"- {task}: constant outputs left out of every metric: {const}")
    for task, res in results["tasks"].items():
        if "pass_fail" in res:
            items = ", ".join(
                f"{k}: {'PASS' if v else 'FAIL'}" for k, v in res["pass_fail"].items()
            )
            lines.append(f"- {task} (rust): {items}")
        if "rust_error" in res:
            lines.append(f"- {task}: Rust model not run: {res['rust_error']}")
    return "\n".join(lines) + "\n"


def tool_digest(tool: Path) -> str | None:
    """SHA-256 of the Rust binary used (it is rebuilt often), or None if absent."""
    try:
        return hashlib.sha256(tool.read_bytes()).hexdigest()
    except OSError:
        return None


def save_part(
    out_dir: Path, task: str, part: str, key: dict[str, Any], preds: dict[str, Prediction]
) -> None:
    """Cache one part's predictions (npz) and fit info (json) for ``--resume``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    arrays = {
        f"{name}__{k}": v
        for name, p in preds.items()
        for k, v in (("mean", p.mean), ("cov", p.cov))
    }
    np.savez_compressed(out_dir / f"cache_{task}_{part}.npz", **arrays)
    info = {
        "key": key,
        "models": {n: {"fit_seconds": p.fit_seconds, "extra": p.extra} for n, p in preds.items()},
    }
    (out_dir / f"cache_{task}_{part}.json").write_text(json.dumps(info))


def load_part(
    out_dir: Path, task: str, part: str, key: dict[str, Any]
) -> dict[str, Prediction] | None:
    """A cached part whose key equals ``key``, or None."""
    meta, arrays = out_dir / f"cache_{task}_{part}.json", out_dir / f"cache_{task}_{part}.npz"
    if not (meta.exists() and arrays.exists()):
        return None
    info = json.loads(meta.read_text())
    if info["key"] != key:
        return None
    with np.load(arrays) as f:
        return {
            n: Prediction(f[f"{n}__mean"], f[f"{n}__cov"], m["fit_seconds"], m["extra"])
            for n, m in info["models"].items()
        }


def run_task(task: str, args: argparse.Namespace, gp_epochs: int, tool_sha: str | None) -> dict:
    """Fit (or reload with ``--resume``) every model on one task and score it."""
    data = collect.load_or_collect(task, N_TRAIN + N_LONG_TEST, args.data_seed)
    # Every model predicts the long set; the official metrics use its first N_TEST rows.
    train, test = split(data, N_LONG_TEST)
    y_long = targets(test)
    y = y_long[:N_TEST]
    res: dict[str, Any] = {"models": {}}
    preds: dict[str, Prediction] = {}
    common = {"seed": args.seed, "data_seed": args.data_seed, "n_long_test": N_LONG_TEST}
    if not args.skip_rust:
        key = {**common, "rust_tool_sha256": tool_sha}
        if args.rust_config:
            key["rust_config"] = args.rust_config
        cached = load_part(args.out_dir, task, "rust", key) if args.resume else None
        if cached is not None:
            print(f"[{task}] Rust model: reusing cached fit", flush=True)
            preds.update(cached)
        else:
            try:
                print(f"[{task}] fitting Rust model ...", flush=True)
                load = os.getloadavg()[0]
                rust, rust_head = fit_rust(train, test, args.seed, args.tool, args.rust_config)
                rust.extra["load_average_1min_before"] = load
                preds["rust"], preds["rust-nn-head"] = rust, rust_head
                save_part(
                    args.out_dir, task, "rust", key, {"rust": rust, "rust-nn-head": rust_head}
                )
            except (OSError, RuntimeError, json.JSONDecodeError, KeyError) as err:
                res["rust_error"] = str(err).splitlines()[0] if str(err) else type(err).__name__
                print(f"[{task}] Rust model failed: {err}", flush=True)
    key = {**common, "gp_epochs": gp_epochs, "gp_lr": args.gp_lr, "threads": args.threads}
    cached = load_part(args.out_dir, task, "gpytorch", key) if args.resume else None
    if cached is not None:
        print(f"[{task}] GPyTorch model: reusing cached fit", flush=True)
        preds.update(cached)
    else:
        print(f"[{task}] fitting GPyTorch model ({gp_epochs} GP epochs) ...", flush=True)
        load = os.getloadavg()[0]
        gp, head = fit_gpytorch(task, train, test, args.seed, gp_epochs, args.gp_lr)
        gp.extra["load_average_1min"] = {"before": load, "after": os.getloadavg()[0]}
        preds["gpytorch"], preds["nn-head"] = gp, head
        save_part(args.out_dir, task, "gpytorch", key, {"gpytorch": gp, "nn-head": head})
    res["long"] = {}
    for name, pred in preds.items():
        res["models"][name] = evaluate(y, first_rows(pred, N_TEST))
        if name in ("rust", "gpytorch"):
            res["long"][name] = evaluate_long(y_long, pred)
    if "rust" in res["models"]:
        res["pass_fail"] = pass_fail(res["models"])
    arrays = {
        f"{name}_{k}": v for name, p in preds.items() for k, v in (("mean", p.mean), ("cov", p.cov))
    }
    np.savez_compressed(args.out_dir / f"predictions_{task}.npz", y=y_long, **arrays)
    summary = ", ".join(f"{k} nll {v['nll']:.3f}" for k, v in res["models"].items())
    print(f"[{task}] done: {summary}", flush=True)
    return res


def main() -> None:
    parser = argparse.ArgumentParser(
        description="Held-out quality: Rust HOT-GP vs GPyTorch vs NN head."
    )
    parser.add_argument("--tasks", nargs="+", default=list(collect.DEFAULT_TASKS))
    parser.add_argument("--seed", type=int, default=0, help="model seed (both models)")
    parser.add_argument(
        "--data-seed", type=int, default=collect.DEFAULT_SEED, help="environment/policy seed"
    )
    parser.add_argument(
        "--quick", action="store_true", help=f"{QUICK_GP_EPOCHS} GP epochs for GPyTorch (smoke run)"
    )
    parser.add_argument("--gp-lr", type=float, default=gpytorch_skilled.Config.gp_lr)
    parser.add_argument(
        "--skip-rust", action="store_true", help="score only GPyTorch and the NN head"
    )
    parser.add_argument(
        "--build", action="store_true", help="cargo build --release -p hotgp-tool first"
    )
    parser.add_argument(
        "--resume",
        action="store_true",
        help="reuse cached fits in --out-dir with the same settings (Rust: same binary hash)",
    )
    parser.add_argument("--tool", type=Path, default=RUST_TOOL)
    parser.add_argument(
        "--rust-config",
        type=json.loads,
        default=None,
        help='JSON ModelConfig overrides for the Rust model, e.g. \'{"gp": {"max_iters": 200}}\'',
    )
    parser.add_argument("--out-dir", type=Path, default=OUT_DIR, help="where results go")
    parser.add_argument("--threads", type=int, default=2, help="torch threads")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    gp_epochs = QUICK_GP_EPOCHS if args.quick else gpytorch_skilled.Config.gp_epochs
    if args.build and not args.skip_rust:
        subprocess.run(["cargo", "build", "--release", "-p", "hotgp-tool"], cwd=REPO, check=True)
    tool_sha = None if args.skip_rust else tool_digest(args.tool)
    results: dict[str, Any] = {
        "settings": {
            "n_train": N_TRAIN,
            "n_test": N_TEST,
            "seed": args.seed,
            "data_seed": args.data_seed,
            "gp_epochs": gp_epochs,
            "gp_lr": args.gp_lr,
            "quick": args.quick,
            "torch_threads": args.threads,
            "q_lo": Q_LO,
            "rust_tool_sha256": tool_sha,
            "rust_config": args.rust_config,
        },
        "tasks": {},
    }
    args.out_dir.mkdir(parents=True, exist_ok=True)
    for task in args.tasks:
        results["tasks"][task] = run_task(task, args, gp_epochs, tool_sha)
        # Written after every task, so a crash keeps what finished.
        table = markdown(results)
        (args.out_dir / "results.md").write_text(table)
        (args.out_dir / "results.json").write_text(json.dumps(results, indent=2))
    print(table)


if __name__ == "__main__":
    main()
