"""Print the benchmark ratios from one run of ``hotgp-tool bench`` and ``gpytorch_bench.py``.

Usage: ``python bench/report.py RUST.json GPYTORCH.json``. Both files must come from the same
run on the same machine (``make bench`` does that): these machines are noisy, so only ratios
measured side by side mean anything.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def ratio(a: float | None, b: float | None) -> str:
    if a is None or b is None or b == 0:
        return "n/a"
    return f"{a / b:.2f}x"


def fmt(v: float | None, unit: str) -> str:
    return "n/a" if v is None else f"{v:,.1f} {unit}"


def main(rust_path: str, torch_path: str) -> None:
    rust = json.loads(Path(rust_path).read_text())
    torch = json.loads(Path(torch_path).read_text())
    print(f"sizes: D={rust['d']} T={rust['t']} M={rust['m']} batch={rust['batch']}, f64")
    rows = [
        (
            "HOT-GP transitions/s (batch 1000)",
            fmt(rust.get("rust_pred_tps"), "/s"),
            fmt(torch.get("gpytorch_pred_tps"), "/s"),
            ratio(rust.get("rust_pred_tps"), torch.get("gpytorch_pred_tps")),
        ),
        (
            "  vs reference layout (per-point Cholesky)",
            fmt(rust.get("rust_pred_tps"), "/s"),
            fmt(torch.get("reference_layout_tps"), "/s"),
            ratio(rust.get("rust_pred_tps"), torch.get("reference_layout_tps")),
        ),
        (
            "ELBO Adam step, batch 256 (speed-up)",
            fmt(rust.get("rust_elbo_step_ms"), "ms"),
            fmt(torch.get("gpytorch_elbo_step_ms"), "ms"),
            ratio(torch.get("gpytorch_elbo_step_ms"), rust.get("rust_elbo_step_ms")),
        ),
        (
            "whole refit, 20k transitions (speed-up)",
            fmt(rust.get("rust_refit_total_s"), "s"),
            fmt(torch.get("refit_total_s"), "s"),
            ratio(torch.get("refit_total_s"), rust.get("rust_refit_total_s")),
        ),
        (
            "  NN stage",
            fmt(rust.get("rust_refit_nn_s"), "s"),
            fmt(torch.get("refit_nn_s"), "s"),
            ratio(torch.get("refit_nn_s"), rust.get("rust_refit_nn_s")),
        ),
        (
            "  GP stage",
            fmt(rust.get("rust_refit_gp_s"), "s"),
            fmt(torch.get("refit_gp_s"), "s"),
            ratio(torch.get("refit_gp_s"), rust.get("rust_refit_gp_s")),
        ),
    ]
    print(f"{'measure':<44} {'this crate':>14} {'baseline':>14} {'ratio':>8}")
    for name, a, b, r in rows:
        print(f"{name:<44} {a:>14} {b:>14} {r:>8}")
    print(
        f"(Rust reference layout, same run: {fmt(rust.get('rust_reference_layout_tps'), '/s')};"
        f" load at GPyTorch start {torch.get('loadavg_1min_start', 'n/a')})"
    )


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2])
