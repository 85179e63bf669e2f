"""Sampling rules: names, parameters, defaults, and their ``hotgp.v1.Rule`` messages.

| rule | parameters (default) |
|---|---|
| ``mean`` | none |
| ``sample`` | none |
| ``hot_gp`` | ``q_lo`` (0.5), ``q_hi`` (1.0), ``sample_state`` (False), ``reward_scale`` ("std_dev") |
| ``optimistic_independent`` | ``q_lo`` (0.5), ``q_hi`` (1.0), ``reward_scale`` ("std_dev") |
| ``hucrl`` | ``beta`` (1.0); the rollout also needs ``eta`` (n x d in [-1, 1]) |
| ``hucrl_search`` | ``beta`` (0.001), ``num_samples`` (5), ``clip`` (0.025) |

The ``hucrl_search`` defaults are the reference code's; ``hucrl``'s beta = 1 makes
``eta = +-1`` one standard deviation (along the Cholesky factor of the state covariance).
``reward_scale="variance"`` reproduces the reference code's bug; compatibility only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from hotgp._proto import hotgp_pb2 as pb

RULES: dict[str, dict[str, Any]] = {
    "mean": {},
    "sample": {},
    "hot_gp": {"q_lo": 0.5, "q_hi": 1.0, "sample_state": False, "reward_scale": "std_dev"},
    "optimistic_independent": {"q_lo": 0.5, "q_hi": 1.0, "reward_scale": "std_dev"},
    "hucrl": {"beta": 1.0},
    "hucrl_search": {"beta": 0.001, "num_samples": 5, "clip": 0.025},
}
"""Every rule name with its parameters and their defaults."""

REWARD_SCALES = {"std_dev": pb.STD_DEV, "variance": pb.VARIANCE}


@dataclass(frozen=True)
class Rule:
    """A rule name with every parameter resolved (defaults filled in)."""

    name: str
    params: dict[str, Any] = field(default_factory=dict)

    def to_proto(self) -> pb.Rule:
        """The ``hotgp.v1.Rule`` message."""
        p = dict(self.params)
        if "reward_scale" in p:
            p["reward_scale"] = REWARD_SCALES[p["reward_scale"]]
        msg = pb.Rule()
        getattr(msg, self.name).SetInParent()
        for key, value in p.items():
            setattr(getattr(msg, self.name), key, value)
        return msg

    @classmethod
    def from_proto(cls, msg: pb.Rule) -> Rule | None:
        """The rule in ``msg``; None when no rule is set."""
        name = msg.WhichOneof("rule")
        if name is None:
            return None
        inner = getattr(msg, name)
        params: dict[str, Any] = {key: getattr(inner, key) for key in RULES[name]}
        if "reward_scale" in params:
            params["reward_scale"] = pb.RewardScale.Name(params["reward_scale"]).lower()
        return cls(name, params)


def _check_percentiles(q_lo: float, q_hi: float) -> None:
    if not (0.0 <= q_lo < 1.0):
        raise ValueError(f"q_lo must be in [0, 1), got {q_lo}")
    if not (q_lo < q_hi <= 1.0):
        raise ValueError(f"q_hi must be in (q_lo, 1] = ({q_lo}, 1], got {q_hi}")


def make_rule(name: str, **params: Any) -> Rule:
    """Validate ``params`` for rule ``name`` (None = default) and fill in the defaults.

    ValueError for an unknown rule, a parameter that does not belong to it, or a value
    out of its range.
    """
    if name not in RULES:
        raise ValueError(f"unknown rule {name!r}; expected one of {', '.join(RULES)}")
    allowed = RULES[name]
    given = {k: v for k, v in params.items() if v is not None}
    extra = sorted(set(given) - set(allowed))
    if extra:
        accepted = ", ".join(allowed) or "no parameters"
        raise ValueError(f"rule {name!r} takes {accepted}; got {', '.join(extra)}")
    resolved = {**allowed, **given}
    for key in ("q_lo", "q_hi", "beta", "clip"):
        if key in resolved:
            resolved[key] = float(resolved[key])
    if "q_lo" in resolved:
        _check_percentiles(resolved["q_lo"], resolved["q_hi"])
    if "sample_state" in resolved:
        resolved["sample_state"] = bool(resolved["sample_state"])
    if "reward_scale" in resolved and resolved["reward_scale"] not in REWARD_SCALES:
        raise ValueError(
            f"reward_scale must be one of {', '.join(REWARD_SCALES)}, "
            f"got {resolved['reward_scale']!r}"
        )
    if "beta" in resolved and not (math.isfinite(resolved["beta"]) and resolved["beta"] >= 0):
        raise ValueError(f"beta must be finite and >= 0, got {resolved['beta']}")
    if "clip" in resolved and not resolved["clip"] >= 0:  # +inf disables clipping
        raise ValueError(f"clip must be >= 0 (inf = no clipping), got {resolved['clip']}")
    if "num_samples" in resolved:
        n = resolved["num_samples"]
        if isinstance(n, bool) or int(n) != n or not (0 <= int(n) < 2**32):
            raise ValueError(f"num_samples must be an integer in [0, 2^32), got {n}")
        resolved["num_samples"] = int(n)
    return Rule(name, resolved)
