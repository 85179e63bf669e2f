"""Reacher-v5 diagnostic: the Rust model's state prediction with the *exact* reward.

Reacher-v5's reward is ``-|d'| - |a|^2`` with ``d'`` the fingertip-minus-target vector
of the next state (state dims 8 and 9; checked on the data to 1e-6). This script takes a
``compare.py`` run's Rust predictions, keeps their state-change mean and covariance, and
replaces the reward's mean, variance and reward-state covariance by their delta-method
values under that exact function (second order in the mean and variance, first order in
the cross-covariance: ``Sigma_sr = Sigma_ss J^T``). It then scores the result with the
same metrics as ``compare.py``.

It answers one question: could any model meet the shift target on Reacher? Such a model
has no reward error of its own, so its reward residual is the trace of its state error
and its reward-state coupling is as right as its state covariance. It is not a model the
service can serve (the service is not told the reward function).

  .venv/bin/python bench/quality/reward_oracle.py --out-dir runs/quality9
  .venv/bin/python bench/quality/reward_oracle.py --out-dir runs/quality9 --learned-reward

``--learned-reward`` also fits MLPs to the reward as a function of (s, a, s' - s) on the
training split (true next states; the last 20% for early stopping) and prints their
held-out RMSE with the true and with the Rust model's predicted next state: how close a
learned reward of the next state gets to the exact one (a few minutes).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import collect
import compare
import numpy as np
import torch

from hotgp_bench.reacher_reward import exact_reward_prediction, reward_weights

TASK = "Reacher-v5"


def learned_reward_rmse(
    train: dict[str, np.ndarray],
    test: dict[str, np.ndarray],
    predicted_change: np.ndarray,
    width: int,
    depth: int,
    seed: int = 0,
    patience: int = 50,
) -> tuple[float, float]:
    """Held-out reward RMSE of an MLP r(s, a, s' - s): with the true and the predicted s'."""
    torch.manual_seed(seed)

    def inputs(d: dict[str, np.ndarray], change: np.ndarray) -> np.ndarray:
        return np.column_stack([d["states"], d["actions"], change])

    x = inputs(train, train["next_states"] - train["states"])
    mu, sd = x.mean(0), x.std(0) + 1e-8
    r_mu, r_sd = train["rewards"].mean(), train["rewards"].std()

    def z(a: np.ndarray) -> torch.Tensor:
        return torch.tensor((a - mu) / sd, dtype=torch.float64)

    layers: list[torch.nn.Module] = []
    width_in = x.shape[1]
    for _ in range(depth):
        layers += [torch.nn.Linear(width_in, width), torch.nn.SiLU()]
        width_in = width
    net = torch.nn.Sequential(*layers, torch.nn.Linear(width_in, 1)).double()
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    cut = int(0.8 * len(x))
    xt = z(x[:cut])
    yt = torch.tensor((train["rewards"][:cut] - r_mu) / r_sd)
    xv, yv = z(x[cut:]), train["rewards"][cut:]
    best, bad, state = math.inf, 0, None
    while bad < patience:
        for b in torch.randperm(cut).split(256):
            opt.zero_grad()
            ((net(xt[b])[:, 0] - yt[b]) ** 2).mean().backward()
            opt.step()
        with torch.no_grad():
            v = float(np.sqrt(((net(xv)[:, 0].numpy() * r_sd + r_mu - yv) ** 2).mean()))
        if v < 0.999 * best:
            best, bad = v, 0
            state = {k: t.clone() for k, t in net.state_dict().items()}
        else:
            bad += 1
    assert state is not None
    net.load_state_dict(state)
    out = []
    for change in (test["next_states"] - test["states"], predicted_change):
        with torch.no_grad():
            r = net(z(inputs(test, change)))[:, 0].numpy() * r_sd + r_mu
        out.append(float(np.sqrt(((r - test["rewards"]) ** 2).mean())))
    return out[0], out[1]


def row(name: str, ev: dict) -> str:
    sh = ev["shift"]
    cells = [
        name,
        f"{ev['nll']:.2f}",
        f"{ev['cov50']:.3f} / {ev['cov90']:.3f}",
        f"{sh['norm_ratio']:.2f} ({sh['cosine']:.2f})",
        f"{sh['empirical_norm']:.3f} ({sh['block_null_p95']:.3f}, {sh['block_null_p']:.3f})",
        compare.conditional_cell(ev["conditional"]),
    ]
    return "| " + " | ".join(cells) + " |"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out-dir", type=Path, default=compare.OUT_DIR)
    parser.add_argument("--data-seed", type=int, default=collect.DEFAULT_SEED)
    parser.add_argument(
        "--learned-reward", action="store_true", help="also fit r(s, a, s') MLPs (minutes)"
    )
    args = parser.parse_args()
    pred_file = args.out_dir / f"predictions_{TASK}.npz"
    if not pred_file.exists():
        raise SystemExit(f"{pred_file} not found: run compare.py --out-dir {args.out_dir} first")
    data = collect.load_or_collect(TASK, compare.N_TRAIN + compare.N_LONG_TEST, args.data_seed)
    train, test = compare.split(data, compare.N_LONG_TEST)
    w, misfit = reward_weights(train)
    if misfit > 1e-6:
        raise SystemExit(f"the reward is not -w0|d'| - w1|a|^2 here (misfit {misfit:.2e})")
    with np.load(pred_file) as f:
        y, mean, cov = f["y"], f["rust_mean"], f["rust_cov"]
    if len(y) != len(test["states"]):
        raise SystemExit(f"{pred_file} holds {len(y)} points, the data {len(test['states'])}")
    o_mean, o_cov = exact_reward_prediction(test["states"], test["actions"], mean, cov, w)
    print(f"reward = -{w[0]:.4f} |d'| - {w[1]:.4f} |a|^2 (largest misfit {misfit:.1e})")
    head = (
        "| model | NLL/pt | cov50 / cov90 | shift ratio (cos) | ‖e‖ (block null p95, p) "
        "| conditional slope [95%], R² gain |\n|---|---|---|---|---|---|"
    )
    for label, n in (("official", compare.N_TEST), ("long", len(y))):
        print(f"\n{label} held-out set ({n} points)\n{head}")
        for name, (mu, c) in (("Rust model", (mean, cov)), ("exact reward", (o_mean, o_cov))):
            ev = compare.evaluate(y[:n], compare.Prediction(mu[:n], c[:n], 0.0, {}))
            print(row(name, ev))
        rmse = [np.sqrt(((y[:n, -1] - m[:n, -1]) ** 2).mean()) for m in (mean, o_mean)]
        print(f"reward RMSE: Rust model {rmse[0]:.5f}, exact reward {rmse[1]:.5f}")
    pieces = compare.evaluate_long(y, compare.Prediction(o_mean, o_cov, 0.0, {}))["pieces"]
    print(f"\nexact reward, each {compare.N_TEST}-point piece of the long set:")
    for key in ("norm_ratio", "cosine", "empirical_norm", "block_null_p"):
        print(f"  {key:15s}", " ".join(f"{p[key]:6.2f}" for p in pieces))
    if args.learned_reward:
        print("\nreward learned as a function of (s, a, s' - s), held-out RMSE (long set):")
        for width, depth in ((64, 3), (200, 4)):
            true_rmse, pred_rmse = learned_reward_rmse(train, test, mean[:, :-1], width, depth)
            print(
                f"  {depth}x{width} SiLU: {true_rmse:.5f} with the true s', "
                f"{pred_rmse:.5f} with the Rust model's predicted s'"
            )


if __name__ == "__main__":
    main()
