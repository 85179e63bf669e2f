"""Training-loop configuration: one typed dataclass, per-task defaults, method mapping.

Sources of every default (numbers from the authors' released configs, see
``reference-code-notes.md`` section 6):

* :class:`TrainConfig` field defaults are the keys shared by every released override
  (section 6.1): refit every 250 real steps, 400 rollouts per real step (so 100 000 per
  refit), rollout batches of 1000, K = 1, 5000 initial exploration steps taken with the
  untrained policy, real-data ratio 0, SAC lr 3e-4 / batch 256 / gamma 0.99 / tau 0.005,
  q_lo starting at 0.1 and q_hi = 1, H-UCRL beta 0.001 with 5 candidates.
* :data:`TASK_HYPERPARAMS` holds what differs per task (section 6.2), written out in full
  for every task so the table reads like the reference table. Tasks the reference has no
  config for say where their values come from in :attr:`TaskHyperparams.source`.
* :data:`METHODS` maps each method name to a server rule, its model kind and its learner.

:func:`resolve` layers them: shared defaults, then the task's row, then the method's
changes (including the few per task × method differences of the reference), then the
caller's overrides. Unknown keys, tasks and methods raise :class:`ValueError` naming the
valid choices; there is no second place where a default lives.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

ModelKind = Literal["gp", "ensemble"]
Algorithm = Literal["sac", "ppo"]
LearnerBackend = Literal["sb3", "sbx"]
RewardScale = Literal["std_dev", "variance"]


@dataclass(frozen=True, kw_only=True)
class TaskHyperparams:
    """The per-task loop settings (reference section 6.2)."""

    total_steps: int
    """Real environment steps after the initial exploration (the reference's ``num_steps``)."""
    epoch_length: int
    """Real steps per loop iteration (the reference resets the env at each iteration start)."""
    sac_updates_per_step: int
    """G: SAC gradient steps per real step."""
    q_lo_end: float
    """q_lo reached after the nominal number of refits (``total_steps / refit_every``)."""
    gp_epochs: int
    """GP epochs per refit in the reference (``num_epochs_train_gp``)."""
    model_weight_decay: float
    """Adam weight decay of the NN mean (``model_wd``)."""
    sac_hidden_size: int
    """Width of the two hidden layers of the SAC actor and critics."""
    sac_target_entropy: float
    """SAC's entropy target (the reference sets it per task instead of −dim(A))."""
    sac_target_update_interval: int
    """Gradient steps between soft target-network updates."""
    sac_buffer_size: int
    """Capacity of SAC's (imagined) replay buffer."""
    source: str = "reference config"
    """Where the row comes from, for the tasks the reference has no config for."""


_MUJOCO_COMMON: dict[str, Any] = {
    "epoch_length": 150,
    "sac_updates_per_step": 20,
    "gp_epochs": 200,
    "model_weight_decay": 5e-5,
    "sac_hidden_size": 256,
    "sac_target_entropy": -0.05,
    "sac_target_update_interval": 4,
    "sac_buffer_size": 100_000,
}

TASK_HYPERPARAMS: dict[str, TaskHyperparams] = {
    "halfcheetah": TaskHyperparams(
        total_steps=250_000,
        epoch_length=1000,
        sac_updates_per_step=10,
        q_lo_end=0.5,
        gp_epochs=100,
        model_weight_decay=1e-5,
        sac_hidden_size=512,
        sac_target_entropy=-1.0,
        sac_target_update_interval=1,
        sac_buffer_size=400_000,
    ),
    # Pusher episodes are 100 steps, iterations 150: as in the reference, each iteration is
    # one episode plus a 50-step fragment cut by the iteration-start reset.
    "pusher": TaskHyperparams(total_steps=20_000, q_lo_end=0.5, **_MUJOCO_COMMON),
    # The reference has no hot_gp config for the dense Reacher; 0.3 is its hucrl_reacher value.
    "reacher": TaskHyperparams(
        total_steps=20_000,
        q_lo_end=0.3,
        source="reference pets_reacher configs (hucrl/sac); q_lo_end from hucrl_reacher",
        **_MUJOCO_COMMON,
    ),
    **{
        name: TaskHyperparams(total_steps=100_000, q_lo_end=0.3, **_MUJOCO_COMMON)
        for name in ("sparse-reacher", "sparse-reacher-c0.1", "sparse-reacher-c0.3")
    },
    "pointmaze-u": TaskHyperparams(total_steps=500_000, q_lo_end=0.5, **_MUJOCO_COMMON),
    # No released config: the U-maze row, with the paper discussion's best schedule on the
    # Medium maze ("higher levels of optimism, from 0.1 to 0.7").
    "pointmaze-medium": TaskHyperparams(
        total_steps=500_000,
        q_lo_end=0.7,
        source="pointmaze-u row; q_lo_end 0.7 from the paper discussion (Medium maze)",
        **_MUJOCO_COMMON,
    ),
    # No released config or code: the shared MuJoCo row; one iteration = one episode.
    "vmas-coverage": TaskHyperparams(
        total_steps=100_000,
        q_lo_end=0.5,
        source="no reference config: the shared sparse-task row, epoch = one 100-step episode",
        **{**_MUJOCO_COMMON, "epoch_length": 100},
    ),
}

# Per task × method differences in the released configs (section 6.2/6.3).
_TASK_METHOD_OVERRIDES: dict[tuple[str, str], dict[str, Any]] = {
    **{
        (name, "hucrl"): {"total_steps": 37_500}
        for name in ("sparse-reacher", "sparse-reacher-c0.1", "sparse-reacher-c0.3")
    },
    ("halfcheetah", "hucrl"): {"q_lo_end": 0.3},
}


@dataclass(frozen=True, kw_only=True)
class MethodSpec:
    """How a method name turns into a learner, a model kind and a server rule."""

    name: str
    algorithm: Algorithm
    model_kind: ModelKind | None
    """None for model-free methods (no server model)."""
    rule: str | None
    """Server rule name (``hotgp.proto`` ``Rule`` oneof field), None for model-free."""
    fixed_params: Mapping[str, Any] = field(default_factory=dict)
    """Config values that define the method (e.g. ``sample_state``); overrides win."""
    uses_q_lo: bool = False
    """Whether the rule takes the q_lo/q_hi percentile band (and so the schedule)."""


METHODS: dict[str, MethodSpec] = {
    m.name: m
    for m in (
        MethodSpec(
            name="hot-gp",
            algorithm="sac",
            model_kind="gp",
            rule="hot_gp",
            fixed_params={"sample_state": False},
            uses_q_lo=True,
        ),
        MethodSpec(
            name="hot-gp-sample-state",
            algorithm="sac",
            model_kind="gp",
            rule="hot_gp",
            fixed_params={"sample_state": True},
            uses_q_lo=True,
        ),
        MethodSpec(name="sample", algorithm="sac", model_kind="gp", rule="sample"),
        MethodSpec(name="mean", algorithm="sac", model_kind="gp", rule="mean"),
        MethodSpec(name="mbpo", algorithm="sac", model_kind="ensemble", rule="sample"),
        MethodSpec(
            name="optimistic-mbpo",
            algorithm="sac",
            model_kind="ensemble",
            rule="optimistic_independent",
            uses_q_lo=True,
        ),
        # "hucrl" resolves to hucrl_search (the reference's approximation) unless
        # hucrl_mode="eta", which needs the learner to output the hallucination eta.
        MethodSpec(name="hucrl", algorithm="sac", model_kind="gp", rule="hucrl_search"),
        # Model-free SAC explores with its stochastic policy, as SAC is defined; the
        # model-based methods keep the reference's mean actions (their exploration is the
        # model's optimism). The reference's own SAC baseline loop is not described.
        MethodSpec(
            name="sac",
            algorithm="sac",
            model_kind=None,
            rule=None,
            fixed_params={"real_actions": "sample"},
        ),
        MethodSpec(name="ppo", algorithm="ppo", model_kind=None, rule=None),
    )
}


@dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """Every knob of the MBPO-style loop. Build it with :func:`resolve`.

    Fields without a default come from the task's row of :data:`TASK_HYPERPARAMS`.
    """

    # ---- run identity ---------------------------------------------------------------
    task: str
    """Task name, a key of ``hotgp.tasks.TASKS``."""
    method: str
    """Method name, a key of :data:`METHODS`."""
    seed: int = 0
    """Seeds the environments, the learner and every rollout request."""

    # ---- real interaction -----------------------------------------------------------
    total_steps: int
    """Real steps after the initial exploration."""
    epoch_length: int
    """Real steps per iteration; the env is reset at each iteration start (reference)."""
    initial_exploration_steps: int = 5000
    """Real steps collected before the loop proper (not counted in ``total_steps``)."""
    initial_exploration: Literal["policy", "random"] = "policy"
    """Reference: the untrained policy's stochastic actions, not uniform random ones."""
    real_actions: Literal["mean", "sample"] = "mean"
    """Reference quirk kept for the model-based methods: the real env is stepped with SAC's
    mean action. Model-free ``sac`` samples (see :data:`METHODS`)."""

    # ---- model refits and imagined rollouts -----------------------------------------
    refit_every: int = 250
    """F: real steps between refits (push the new transitions, then fit)."""
    rollouts_per_refit: int = 100_000
    """R: imagined rollouts started per refit (reference: 400 per real step × 250)."""
    rollout_batch_size: int = 1000
    """Start states per rollout request."""
    horizon: int = 1
    """K: imagined steps per rollout (reference schedule is constant 1)."""
    model_kind: ModelKind | None = None
    """Set from the method: "gp", "ensemble", or None for model-free methods."""
    rule: str | None = None
    """Server rule name, set from the method."""
    q_lo_start: float = 0.1
    """Lower reward percentile at the first refit."""
    q_lo_end: float
    """Lower reward percentile after the nominal number of refits."""
    q_hi: float = 1.0
    """Upper reward percentile; 1 means no upper truncation."""
    sample_state: bool = False
    """hot_gp: draw the state from its reward-conditioned Gaussian instead of its mean."""
    reward_scale: RewardScale = "std_dev"
    """"variance" reproduces the reference code's bug (variance used as std); compat only."""
    hucrl_mode: Literal["search", "eta"] = "search"
    """hucrl: the reference's random-search approximation, or a learned eta output."""
    hucrl_beta: float = 0.001
    """hucrl_search: perturbation scale in state standard deviations (reference value)."""
    hucrl_eta_beta: float = 1.0
    """hucrl with eta: scale of eta along the state covariance's Cholesky factor (1 = 1 std)."""
    hucrl_num_samples: int = 5
    hucrl_clip: float = 0.025
    """Clamp of the hallucinated perturbation in raw delta units (reference)."""
    gp_epochs: int
    """GP epochs per refit (the reference's count; the server's cap, since its fit also stops
    on convergence and warm-starts from the previous refit)."""
    model_weight_decay: float
    """NN-mean Adam weight decay."""
    model_lr: float = 1e-3
    gp_lr: float | None = None
    """GP Adam learning rate; None = the server's default (2e-2 with cosine decay on
    log-scale kernel parameters, measured better than the reference's constant 5e-3)."""
    gp_subsample: int = 1000
    num_inducing: int = 100
    ensemble_size: int = 7
    num_elites: int = 5

    # ---- learner --------------------------------------------------------------------
    learner: LearnerBackend = "sb3"
    """SAC implementation: "sb3" (stable-baselines3, PyTorch) or "sbx" (SBX, JAX)."""
    sac_updates_per_step: int
    """G: gradient steps per real step on imagined data."""
    real_data_ratio: float = 0.0
    """Fraction of each SAC batch drawn from real data (reference: 0)."""
    sac_lr: float = 3e-4
    sac_batch_size: int = 256
    sac_gamma: float = 0.99
    sac_tau: float = 0.005
    sac_initial_alpha: float = 0.2
    """Initial entropy coefficient; automatic entropy tuning is on."""
    sac_target_entropy: float
    sac_target_update_interval: int
    sac_hidden_size: int
    sac_buffer_size: int

    # ---- evaluation -----------------------------------------------------------------
    eval_interval_steps: int | None = None
    """Real steps between deterministic evaluations; None = 20 iterations (reference)."""
    eval_episodes: int = 20
    """Deterministic episodes per evaluation, from the same fixed start states for every
    method and seed (``hotgp.train.EVAL_SEED_BASE``). The reference used 1 for its
    MBPO-family runs and 20 for SAC, which puts methods on different footings."""

    @property
    def nominal_refits(self) -> float:
        """Refits over which q_lo rises (reference: ``num_steps / freq_train_model``)."""
        return self.total_steps / self.refit_every

    @property
    def eval_every(self) -> int:
        """Resolved evaluation interval in real steps."""
        if self.eval_interval_steps is not None:
            return self.eval_interval_steps
        return 20 * self.epoch_length

    def to_dict(self) -> dict[str, Any]:
        """Plain dict of every field (for logging the resolved config)."""
        return dataclasses.asdict(self)


_FIELDS: frozenset[str] = frozenset(f.name for f in dataclasses.fields(TrainConfig))


def _check_keys(keys: Mapping[str, Any], where: str) -> None:
    unknown = sorted(set(keys) - _FIELDS)
    if unknown:
        raise ValueError(
            f"unknown config key(s) {unknown} in {where}; valid keys: {sorted(_FIELDS)}"
        )


def resolve(task: str, method: str, **overrides: Any) -> TrainConfig:
    """The config of ``method`` on ``task``: shared defaults < task < method < overrides.

    >>> cfg = resolve("sparse-reacher", "hot-gp", seed=3)
    >>> (cfg.rule, cfg.model_kind, cfg.sac_updates_per_step, cfg.q_lo_end)
    ('hot_gp', 'gp', 20, 0.3)
    """
    if task not in TASK_HYPERPARAMS:
        raise ValueError(f"unknown task {task!r}; valid tasks: {sorted(TASK_HYPERPARAMS)}")
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; valid methods: {sorted(METHODS)}")
    _check_keys(overrides, "overrides")

    spec = METHODS[method]
    values: dict[str, Any] = {
        f.name: getattr(TASK_HYPERPARAMS[task], f.name)
        for f in dataclasses.fields(TaskHyperparams)
        if f.name != "source"
    }
    values.update(
        model_kind=spec.model_kind,
        rule=spec.rule,
        **{k: v for k, v in spec.fixed_params.items()},
    )
    values.update(_TASK_METHOD_OVERRIDES.get((task, method), {}))
    values.update(overrides)
    if method == "hucrl" and values.get("hucrl_mode", "search") == "eta":
        values["rule"] = "hucrl"
    cfg = TrainConfig(task=task, method=method, **values)
    _validate(cfg)
    return cfg


def _validate(cfg: TrainConfig) -> None:
    if not 0.0 <= cfg.q_lo_start < 1.0 or not 0.0 <= cfg.q_lo_end < 1.0:
        raise ValueError("q_lo_start and q_lo_end must lie in [0, 1)")
    if not 0.0 < cfg.q_hi <= 1.0 or max(cfg.q_lo_start, cfg.q_lo_end) >= cfg.q_hi:
        raise ValueError("need q_lo < q_hi <= 1 over the whole schedule")
    if not 0.0 <= cfg.real_data_ratio <= 1.0:
        raise ValueError("real_data_ratio must lie in [0, 1]")
    for name in ("total_steps", "refit_every", "rollout_batch_size", "horizon", "epoch_length"):
        if getattr(cfg, name) < 1:
            raise ValueError(f"{name} must be >= 1")


def q_lo_at(refit_index: int, cfg: TrainConfig) -> float:
    """q_lo for the rollouts after refit ``refit_index`` (0-based).

    Linear from ``q_lo_start`` at refit 0 to ``q_lo_end`` at ``cfg.nominal_refits``, as in
    the reference; held at ``q_lo_end`` after that (the reference never gets there, since
    its loop makes at most ``nominal_refits`` refits, so the clamp changes nothing there).
    """
    if refit_index < 0:
        raise ValueError("refit_index must be >= 0")
    frac = min(refit_index / cfg.nominal_refits, 1.0)
    return cfg.q_lo_start + (cfg.q_lo_end - cfg.q_lo_start) * frac


def rule_params(cfg: TrainConfig, refit_index: int) -> dict[str, Any]:
    """Keyword parameters of ``cfg.rule`` for a rollout after refit ``refit_index``.

    Names follow the fields of the rule messages in ``proto/hotgp.proto``.
    """
    if cfg.rule is None:
        raise ValueError(f"method {cfg.method!r} is model-free: it sends no rollouts")
    scale = {"reward_scale": cfg.reward_scale}
    band = {"q_lo": q_lo_at(refit_index, cfg), "q_hi": cfg.q_hi}
    if cfg.rule == "hot_gp":
        return {**band, "sample_state": cfg.sample_state, **scale}
    if cfg.rule == "optimistic_independent":
        return {**band, **scale}
    if cfg.rule == "hucrl_search":
        return {
            "beta": cfg.hucrl_beta,
            "num_samples": cfg.hucrl_num_samples,
            "clip": cfg.hucrl_clip,
        }
    if cfg.rule == "hucrl":
        return {"beta": cfg.hucrl_eta_beta}
    if cfg.rule in ("sample", "mean"):
        return {}
    raise ValueError(f"no parameters known for rule {cfg.rule!r}")


def rollout_requests_per_refit(cfg: TrainConfig) -> int:
    """Rollout batches per refit (R / batch size, rounded up)."""
    return math.ceil(cfg.rollouts_per_refit / cfg.rollout_batch_size)
