"""Diagnostic: how well the GP model and MBPO's ensemble predict a sparse reward, fit to
the same real transitions of a training run.

It reads the real transitions from a run's checkpoint (``checkpoint/state.pkl``, what the
run had pushed to hotgpd), fits three models with the configs the loop sends on that
run's task (``compare.fit_rust``, i.e. ``hotgp-tool fit-predict``): ``hot-gp``'s GP model,
``mbpo``'s ensemble (plain Gaussian NLL, as the reference trains it) and that ensemble
trained with the β-NLL (β = 0.5, the loss of the GP model's NN mean). Each is fit to all
but the last ``--n-test`` transitions and scored on those last ones (the most recent
policy's, what the next refit's rollouts start near):

- reward RMSE of the mean, Gaussian NLL of the reward marginal, state-change RMSE over
  the state-change RMSE of predicting zero change;
- on held-out steps that touched the goal (real reward > 0.5) and on the others: mean
  predicted reward and mean P(r > 0.5) under the reward marginal (the share of such
  steps a Thompson draw would call a success);
- the AUC of the predicted mean reward for telling goal steps from the others.

  .venv/bin/python bench/quality/sparse_reward_probe.py \
      runs/studies/sparse-reacher-main/runs/sparse-reacher-c0.1/mbpo/seed2 --tool <hotgp-tool>
  .venv/bin/python bench/quality/sparse_reward_probe.py --table docs/experiments/mbpo-sparse-reward.json

Written for docs/results.md's MBPO finding: does the ensemble see the goal at all?
"""

from __future__ import annotations

import argparse
import json
import pickle
from pathlib import Path
from typing import Any

import compare
import numpy as np
from hotgp.config import resolve
from hotgp.train import model_config
from scipy.stats import mannwhitneyu, norm

from hotgp_bench.metrics import gaussian_nll

ROOT = Path(__file__).resolve().parents[2]
GOAL = 0.5  # a sparse-reward step counts as a goal step above this
# (label, method whose model config is sent, ModelConfig overrides)
MODELS: list[tuple[str, str, dict[str, Any]]] = [
    ("gp", "hot-gp", {}),
    ("ensemble", "mbpo", {}),
    ("ensemble-bnll", "mbpo", {"ensemble": {"mlp": {"nll_beta": 0.5}}}),
]


def load(run_dir: Path) -> tuple[str, dict[str, np.ndarray]]:
    """The run's task and its real transitions, in push order."""
    ckpt = run_dir / "checkpoint" / "state.pkl"
    try:
        with ckpt.open("rb") as f:
            state: dict[str, Any] = pickle.load(f)  # the run's own checkpoint
        data = state["data"]
        task = str(state["train"]["task"])
    except (OSError, KeyError, pickle.UnpicklingError) as err:
        raise SystemExit(f"{ckpt}: not a model-based run's checkpoint ({err})") from err
    return task, {
        "states": np.asarray(data["s"], dtype=np.float64),
        "actions": np.asarray(data["a"], dtype=np.float64),
        "next_states": np.asarray(data["s2"], dtype=np.float64),
        "rewards": np.asarray(data["r"], dtype=np.float64),
    }


def auc(score: np.ndarray, positive: np.ndarray) -> float:
    """Area under the ROC curve: the Mann-Whitney U of the positives over n_pos * n_neg
    (ties count half); nan with one class."""
    n_pos, n_neg = int(positive.sum()), int((~positive).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    return float(mannwhitneyu(score[positive], score[~positive]).statistic / (n_pos * n_neg))


def score(mean: np.ndarray, cov: np.ndarray, test: dict[str, np.ndarray]) -> dict[str, Any]:
    """Reward and state metrics of one model's held-out prediction (targets [s'-s, r])."""
    y = compare.targets(test)
    mu_r, sd_r = mean[:, -1], np.sqrt(np.maximum(cov[:, -1, -1], 1e-300))
    r = y[:, -1]
    goal = r > GOAL
    p_goal = norm.sf((GOAL - mu_r) / sd_r)
    ds_err = np.sqrt(np.mean((y[:, :-1] - mean[:, :-1]) ** 2))
    ds_zero = np.sqrt(np.mean(y[:, :-1] ** 2))

    def part(mask: np.ndarray) -> dict[str, float]:
        if not mask.any():
            return {"n": 0}
        return {
            "n": int(mask.sum()),
            "mean_reward": float(r[mask].mean()),
            "mean_predicted": float(mu_r[mask].mean()),
            "mean_p_goal": float(p_goal[mask].mean()),
            "mean_sd": float(sd_r[mask].mean()),
        }

    return {
        "reward_rmse": float(np.sqrt(np.mean((r - mu_r) ** 2))),
        "reward_nll": float(gaussian_nll(r[:, None], mu_r[:, None], cov[:, -1:, -1:]).mean()),
        "state_rmse_over_zero": float(ds_err / ds_zero),
        "goal_steps": part(goal),
        "other_steps": part(~goal),
        "auc": auc(mu_r, goal),
    }


def table(results: dict[str, Any]) -> str:
    """The results as a markdown table, one row per run and model."""
    head = (
        "| run (held-out goal steps) | model | reward AUC | predicted r: goal / other "
        "| P(r > 0.5): goal / other | state RMSE / zero-change RMSE | epochs |"
    )
    lines = [head, "|---|---|---|---|---|---|---|"]
    for run, row in results.items():
        name = "/".join(Path(run).parts[-2:])
        for label, _, _ in MODELS:
            m = row[label]
            g, o = m["goal_steps"], m["other_steps"]
            lines.append(
                f"| {name} ({g['n']} of {row['test']}) | {label} | {m['auc']:.2f} "
                f"| {g.get('mean_predicted', float('nan')):.3f} / {o['mean_predicted']:.3f} "
                f"| {g.get('mean_p_goal', float('nan')):.3f} / {o['mean_p_goal']:.3f} "
                f"| {m['state_rmse_over_zero']:.2f} | {m['epochs']} |"
            )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("run_dirs", type=Path, nargs="*", help="model-based training run directories")
    ap.add_argument("--n-test", type=int, default=1000, help="held-out: the last N transitions")
    ap.add_argument("--seed", type=int, default=0, help="model seed of every fit")
    ap.add_argument("--tool", type=Path, default=ROOT / "target" / "release" / "hotgp-tool")
    ap.add_argument("--out", type=Path, help="also write the results as JSON here")
    ap.add_argument("--table", type=Path, help="only print the table of a saved --out JSON")
    args = ap.parse_args()
    if args.table is not None:
        print(table(json.loads(args.table.read_text())))
        return
    if not args.run_dirs:
        ap.error("give run directories to fit, or --table with a saved JSON")
    results: dict[str, Any] = {}
    for run_dir in args.run_dirs:
        task, data = load(run_dir)
        n = len(data["rewards"])
        if n <= args.n_test:
            raise SystemExit(f"{run_dir}: {n} transitions, need more than --n-test {args.n_test}")
        train = {k: v[: n - args.n_test] for k, v in data.items()}
        test = {k: v[n - args.n_test :] for k, v in data.items()}
        row: dict[str, Any] = {
            "task": task,
            "train": n - args.n_test,
            "test": args.n_test,
            "train_goal_share": float((train["rewards"] > GOAL).mean()),
        }
        for name, method, overrides in MODELS:
            cfg = model_config(resolve(task, method, seed=args.seed), overrides)
            pred, _ = compare.fit_rust(train, test, args.seed, args.tool, cfg)
            report = pred.extra["report"]["mean"]
            epochs = next(iter(report.values()))["epochs"]  # {"mlp" | "ensemble": {...}}
            row[name] = {
                "fit_seconds": pred.fit_seconds,
                "epochs": epochs,
                **score(pred.mean, pred.cov, test),
            }
            print(f"{run_dir}: {name} fitted in {pred.fit_seconds:.1f} s", flush=True)
        results[str(run_dir)] = row
        print(json.dumps(row, indent=2), flush=True)
    if args.out is not None:
        args.out.write_text(json.dumps(results, indent=2) + "\n")
    print(table(results))


if __name__ == "__main__":
    main()
