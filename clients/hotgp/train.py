"""The MBPO-style training loop against a served model, and the model-free baselines.

One run = one task, one method, one seed, one run directory. :class:`Trainer` is the loop,
one method per phase, in the order SB3's and CleanRL's off-policy loops use:

* :meth:`Trainer.collect` steps the real environment (the env is reset at every iteration
  start, as in the reference);
* :meth:`Trainer.refit` pushes the real steps the server has not acknowledged, asks for a
  refit and rolls ``rollouts_per_refit`` start states ``horizon`` steps through
  ``<model>/rollout`` with the policy's stochastic actions (in a background thread while the
  learner keeps training on the previous model's data, unless ``async_model=False``);
* :meth:`Trainer.absorb` moves a finished refit's imagined transitions into the learner's
  buffer;
* :meth:`Trainer.update` runs ``sac_updates_per_step`` gradient steps of the learner
  (SB3 or SBX SAC, :mod:`hotgp.learners`);
* :meth:`Trainer.evaluate` runs deterministic episodes from the fixed start states of
  :func:`evaluate` (the same for every method and seed);
* :meth:`Trainer.checkpoint` writes everything a resumed run needs, atomically.

Model-free ``sac`` runs the same loop on real data only; ``ppo`` is SB3's own ``learn``.

Checkpoints. A model-based run checkpoints at every refit, just before it pushes the new
real steps: the server never holds data the checkpoint lacks, so a resumed run pushes
only what the server has not acknowledged and its model versions continue where they
would have. Model-free runs checkpoint every ``checkpoint_every`` steps. A resumed run
starts a fresh episode where the checkpoint was taken (the cut is like the reference's
iteration-start reset); everything else (learner, buffers, RNG states, counters,
evaluation history) continues as it was.

Each run directory gets ``config.json`` (the resolved config, the run options and the
commit it ran at), ``metrics.csv`` (one row per evaluation), ``refits.csv`` (one row per
refit), TensorBoard events under ``tb/``, ``learning_curve.png``, a ``checkpoint/`` while
it runs and ``summary.json`` when it finished. Metric names are namespaced:

* ``eval/return``, ``eval/return_se``, ``eval/success``: deterministic evaluation;
* ``train/updates``, ``train/critic_loss``, ``train/actor_loss``, ``train/ent_coef``;
* ``model/version``, ``model/refits``, ``model/q_lo`` in metrics.csv; in refits.csv
  ``model/requested_at_step`` (the real step whose data the refit was fit to; ``step`` is
  the later one at which its imagined data reached the learner), ``model/num_transitions``,
  ``model/imagined`` (rows), ``model/imagined_reward_mean`` (reward of those rollouts),
  ``model/real_reward_mean`` (of the real steps pushed with it), ``model/start_reward_mean``
  (real reward recorded at the rollouts' start states) and the ``time/…`` of the refit;
* ``time/wall`` and ``time/<phase>``: cumulative wall seconds of each phase.
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
import time
import warnings
from collections.abc import Callable, Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import gymnasium as gym
import numpy as np
import torch
from numpy.typing import NDArray
from stable_baselines3 import PPO
from stable_baselines3.common.logger import Logger as Sb3Logger

from hotgp import tasks
from hotgp.buffers import ImaginedBuffer, MixedBuffer, RealData
from hotgp.config import TrainConfig, rollout_requests_per_refit, rule_params
from hotgp.errors import HotGpError
from hotgp.learners import Learner, make_learner, xla_cpu_flags
from hotgp.runlog import RunLog, Timings, atomic_pickle, provenance, timed

Array = NDArray[np.float64]

EVAL_SEED_BASE = 1_000_003
"""Evaluation episode ``ep`` resets with ``EVAL_SEED_BASE + ep`` in every run, so every
method and seed is scored on the same fixed set of start states (targets, on Reacher)."""

CHECKPOINT_FORMAT = 1
"""Bumped when the checkpoint's contents change; older checkpoints are refused."""

PUSH_ROWS = 50_000
"""Most transitions per push: under hotgpd's default ``max_batch`` (100 000 rows) and its
request-size limit at any MuJoCo task's dims, so rebuilding a lost server model from a
long run's data goes in several requests instead of one BATCH_TOO_LARGE."""


class ModelClient(Protocol):
    """What the loop needs of :class:`hotgp.Client` (a fake can stand in for tests)."""

    model: str

    def create(
        self, state_dim: int, action_dim: int, config: dict[str, Any] | None = None
    ) -> Any: ...
    def push_transitions(
        self, states: Array, actions: Array, next_states: Array, rewards: Array
    ) -> Any: ...
    def fit(self, from_scratch: bool = False, timeout: float | None = None) -> Any: ...
    def rollout(self, states: Array, actions: Array, rule: str | None = None, **kw: Any) -> Any: ...
    def status(self) -> Any: ...


def push_in_parts(client: ModelClient, batch: tuple[Array, ...]) -> None:
    """Push ``batch`` (states, actions, next states, rewards) in parts of ``PUSH_ROWS``."""
    n = len(batch[0])
    for start in range(0, n, PUSH_ROWS):
        client.push_transitions(*(x[start : start + PUSH_ROWS] for x in batch))


# ---- run options that are not part of the experiment's config -------------------------


@dataclass(frozen=True, kw_only=True)
class RunOptions:
    """How a run executes (none of it changes what is learned, except ``async_model``)."""

    run_dir: Path
    async_model: bool = True
    """Refit and roll out in the background while the learner trains on the previous model."""
    torch_threads: int = 1
    """Torch threads for SB3 SAC (the server uses the other cores)."""
    progress: bool = True
    """Show a progress bar with ETA and the last evaluation return."""
    tensorboard: bool = True
    model_overrides: dict[str, Any] = field(default_factory=dict)
    """Merged into the server's ModelConfig JSON (e.g. ``{"mlp": {"hidden": 64}}``)."""
    checkpoint_every: int | None = None
    """Real steps between checkpoints of a model-free run (default: ``refit_every``);
    model-based runs checkpoint at every refit. 0 turns checkpoints off."""
    delete_model_at_end: bool = False
    """Delete the server's model when the run finished (off: finished runs stay
    inspectable on the server)."""
    server_build: str | None = None
    """What the run's hotgpd was (recorded in ``config.json``), where the caller knows."""


def _merge(base: dict[str, Any], extra: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in extra.items():
        out[k] = _merge(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), dict) else v
    return out


def model_config(cfg: TrainConfig, overrides: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The server's ``ModelConfig`` JSON for this run: what the loop config sets, then
    ``overrides`` (nested keys merge)."""
    return _merge(_model_config(cfg), overrides or {})


def _model_config(cfg: TrainConfig) -> dict[str, Any]:
    mlp: dict[str, Any] = {"lr": cfg.model_lr, "weight_decay": cfg.model_weight_decay}
    if cfg.model_kind == "ensemble":
        # MBPO's ensemble is trained with the plain Gaussian NLL (reference; the server's
        # MLP default is the β-NLL with β = 0.5, chosen for the GP model's NN mean).
        return {
            "kind": "ensemble",
            "ensemble": {
                "members": cfg.ensemble_size,
                "elites": cfg.num_elites,
                "mlp": {**mlp, "nll_beta": 0.0},
            },
            "seed": cfg.seed,
        }
    gp: dict[str, Any] = {"max_epochs": cfg.gp_epochs, "num_inducing": cfg.num_inducing}
    if cfg.gp_lr is not None:
        gp["lr"] = cfg.gp_lr
    return {
        "kind": "gp",
        "mlp": mlp,
        "gp": gp,
        "gp_subsample": cfg.gp_subsample,
        "seed": cfg.seed,
    }


class HallucinatedControl(gym.ActionWrapper):
    """H-UCRL's augmented action space: the real action plus ``eta`` in [-1, 1]^d.

    The environment sees only the real part; imagined rollouts send ``eta`` to the model's
    ``hucrl`` rule, so the learner picks which plausible next state it wants.
    """

    def __init__(self, env: gym.Env, state_dim: int) -> None:
        super().__init__(env)
        box = env.action_space
        assert isinstance(box, gym.spaces.Box)
        self.real_dim = box.shape[0]
        self.action_space = gym.spaces.Box(
            low=np.concatenate([box.low, -np.ones(state_dim)]).astype(box.dtype),
            high=np.concatenate([box.high, np.ones(state_dim)]).astype(box.dtype),
            dtype=box.dtype,
        )

    def action(self, action: Array) -> Array:
        return np.asarray(action)[: self.real_dim]


# ---- the model side (runs in a worker thread when async) -------------------------------


@dataclass
class ModelUpdate:
    """One refit and its imagined transitions."""

    refit_index: int
    step: int
    """The real step at which the refit was requested (its data ends there)."""
    version: int
    num_transitions: int
    seconds_fit_server: float
    q_lo: float | None
    obs: Array
    scaled_actions: Array
    rewards: Array
    next_obs: Array
    dones: NDArray[np.bool_]
    seconds_push: float
    seconds_fit: float
    seconds_rollout: float
    real_reward_mean: float
    """Mean reward of the real steps pushed with this refit (NaN when none were)."""
    start_reward_mean: float
    """Mean real reward recorded at the rollouts' start states (drawn from all real data,
    so this, not ``real_reward_mean``, is what the imagined reward compares with)."""


@dataclass(frozen=True)
class RefitJob:
    """What one refit needs, captured in the main thread when it is requested."""

    refit_index: int
    step: int
    batch: tuple[Array, Array, Array, Array]
    """Real rows the server has not acknowledged yet."""
    start_states: Array
    start_rewards: Array
    policy: Callable[[Array], Array]
    """A frozen copy of the policy: observations → stochastic actions in [-1, 1]."""
    fit_done: Any = None
    """A fit report the server already made for this job before a crash (resume only)."""


def _request_seed(seed: int, *path: int) -> int:
    """A 64-bit seed for one rollout request, distinct per run, refit, chunk and step."""
    return int(np.random.SeedSequence([seed, *path]).generate_state(2, np.uint64)[0])


def model_update(
    client: ModelClient,
    cfg: TrainConfig,
    spec: tasks.TaskSpec,
    job: RefitJob,
    unscale: Callable[[Array], Array],
) -> ModelUpdate:
    """Push ``job.batch`` (the real steps up to ``job.step``), refit, and roll the start
    states out ``cfg.horizon`` steps with ``job.policy``; ``unscale`` maps its [-1, 1]
    actions to the environment's bounds."""
    t0 = time.perf_counter()
    push_in_parts(client, job.batch)
    t1 = time.perf_counter()
    report = job.fit_done if job.fit_done is not None else client.fit()
    t2 = time.perf_counter()
    params = rule_params(cfg, job.refit_index)
    out: dict[str, list[Array]] = {k: [] for k in ("s", "a", "r", "s2", "d")}
    version = int(getattr(report, "version", 0))
    bs = cfg.rollout_batch_size
    for c in range(rollout_requests_per_refit(cfg)):
        s = job.start_states[c * bs : (c + 1) * bs]
        for k in range(cfg.horizon):
            if len(s) == 0:
                break
            scaled = job.policy(s)
            # With hallucinated control the policy's last d outputs are H-UCRL's eta.
            a = unscale(scaled)[:, : spec.act_dim]
            extra = {"eta": scaled[:, spec.act_dim :]} if cfg.rule == "hucrl" else {}
            res = client.rollout(
                s,
                a,
                cfg.rule,
                seed=_request_seed(cfg.seed, job.refit_index, c, k),
                **params,
                **extra,
            )
            version = int(res.version)
            done = np.asarray(spec.termination_fn(s, a, res.next_states), dtype=bool)
            for key, val in zip(
                ("s", "a", "r", "s2", "d"),
                (s, scaled, res.rewards, res.next_states, done),
                strict=True,
            ):
                out[key].append(val)
            s = res.next_states[~done]
    t3 = time.perf_counter()
    cat = {k: np.concatenate(v) if v else np.zeros((0,)) for k, v in out.items()}
    r_batch, r_start = job.batch[3], job.start_rewards
    return ModelUpdate(
        refit_index=job.refit_index,
        step=job.step,
        version=version,
        num_transitions=int(getattr(report, "num_transitions", 0)),
        seconds_fit_server=float(getattr(report, "seconds", float("nan"))),
        q_lo=params.get("q_lo"),
        obs=cat["s"],
        scaled_actions=cat["a"],
        rewards=cat["r"],
        next_obs=cat["s2"],
        dones=cat["d"].astype(bool),
        seconds_push=t1 - t0,
        seconds_fit=t2 - t1,
        seconds_rollout=t3 - t2,
        real_reward_mean=float(np.mean(r_batch)) if len(r_batch) else float("nan"),
        start_reward_mean=float(np.mean(r_start)) if len(r_start) else float("nan"),
    )


# ---- evaluation, timings and logging -------------------------------------------------------


def evaluate(
    act: Callable[[Array], Array], env: gym.Env, episodes: int
) -> tuple[float, float, float]:
    """Mean return, success rate and the mean's standard error over deterministic episodes.

    Episode ``ep`` resets with ``EVAL_SEED_BASE + ep`` in every run: all methods and seeds
    face the same fixed start states, and every evaluation of a run compares like with like.
    """
    returns, successes = [], []
    for ep in range(episodes):
        obs, _ = env.reset(seed=EVAL_SEED_BASE + ep)
        total, success, done = 0.0, False, False
        while not done:
            obs, r, term, trunc, info = env.step(act(obs))
            total += float(r)
            success = success or bool(info.get("is_success", info.get("success", False)))
            done = term or trunc
        returns.append(total)
        successes.append(success)
    se = float(np.std(returns, ddof=1) / np.sqrt(episodes)) if episodes > 1 else 0.0
    return float(np.mean(returns)), float(np.mean(successes)), se


# ---- the loop -----------------------------------------------------------------------------


@dataclass
class RunResult:
    """Summary of a finished run."""

    run_dir: Path
    initial_return: float
    """Evaluation return at step 0 (the untrained policy), to read the others against."""
    final_return: float
    best_return: float
    final_success: float
    real_steps: int
    wall_seconds: float
    seconds_per_real_step: float
    model_version: int
    timings: dict[str, float]
    sac_rows_real: int = 0
    """Rows of real data the learner's updates sampled."""
    sac_rows_imagined: int = 0
    """Rows of imagined data the learner's updates sampled."""
    initial_return_se: float = 0.0
    """Standard error of ``initial_return`` over the evaluation episodes."""
    final_return_se: float = 0.0
    """Standard error of ``final_return`` over the evaluation episodes."""


class CheckpointError(RuntimeError):
    """A run that cannot go on from where it is: a checkpoint of another config or format,
    or a server model whose state does not match the run's."""


class Trainer:
    """One run of the MBPO-style loop (model-based when ``client`` is given) or of
    model-free SAC; see the module docstring for the phases."""

    def __init__(self, cfg: TrainConfig, opts: RunOptions, client: ModelClient | None = None):
        if (cfg.model_kind is not None) != (client is not None):
            need = "needs" if cfg.model_kind else "takes no"
            raise ValueError(f"method {cfg.method!r} {need} model client")
        self.cfg, self.opts, self.client = cfg, opts, client
        torch.set_num_threads(opts.torch_threads)
        self.spec = tasks.TASKS[cfg.task]
        self.env = tasks.make(cfg.task, seed=cfg.seed)
        self.eval_env = tasks.make(cfg.task, seed=cfg.seed + 10_000)
        if cfg.rule == "hucrl":  # the policy also outputs eta (H-UCRL's hallucinated control)
            self.env = HallucinatedControl(self.env, self.spec.obs_dim)
            self.eval_env = HallucinatedControl(self.eval_env, self.spec.obs_dim)
        # SBX's XLA threads match SB3's torch threads (JAX fixes them at its first import).
        os.environ.setdefault("XLA_FLAGS", xla_cpu_flags(opts.torch_threads))
        self.learner: Learner = make_learner(cfg, self.env)
        # After make_learner, which reseeds the action space with cfg.seed (SB3's seeding).
        self.env.action_space.seed(cfg.seed + 2)
        self.rng = np.random.default_rng(cfg.seed)
        obs_space, act_space = self.env.observation_space, self.env.action_space
        self.real_rb = ImaginedBuffer(
            cfg.total_steps + cfg.initial_exploration_steps, obs_space, act_space, device="cpu"
        )
        self.imagined = ImaginedBuffer(cfg.sac_buffer_size, obs_space, act_space, device="cpu")
        if client is None:
            self.learner.replay_buffer = self.real_rb
        elif cfg.real_data_ratio > 0:
            self.learner.replay_buffer = MixedBuffer(
                self.imagined, self.real_rb, cfg.real_data_ratio
            )
        else:
            self.learner.replay_buffer = self.imagined
        self.data = RealData(
            self.spec.obs_dim, self.spec.act_dim, cfg.total_steps + cfg.initial_exploration_steps
        )
        self.timings = Timings()
        self.step = 0
        """Real steps taken after the initial exploration."""
        self.refits = 0
        self.version = 0
        self.q_lo: float | None = None
        self.server_acked = 0
        """Real rows the server has acknowledged (or been sent in a running refit)."""
        self.losses: dict[str, float] = {}
        self.obs: Array = np.zeros(self.spec.obs_dim)
        self.pending: Future[ModelUpdate] | None = None
        self.executor = ThreadPoolExecutor(max_workers=1) if client is not None else None
        self.wall_before = 0.0
        """Wall seconds of earlier sessions of a resumed run."""
        self.started = time.perf_counter()
        self.ckpt_dir = opts.run_dir / "checkpoint"
        self.log: RunLog
        self.bar: Any = None

    # ---- phases ----------------------------------------------------------------------

    def collect(self, deterministic: bool) -> bool:
        """One real step with the learner's policy; True when the episode ended."""
        with timed(self.timings, "env"):
            a = self.learner.predict(self.obs, deterministic=deterministic)
            return self._env_step(a)

    def _env_step(self, a: Array) -> bool:
        o2, r, term, trunc, _ = self.env.step(a)
        self.data.add(self.obs, a[: self.spec.act_dim], float(r), o2)
        scaled = self.learner.scale_action(a)
        self.real_rb.extend(self.obs[None], o2[None], scaled[None], np.array([r]), np.array([term]))
        self.obs = o2
        if term or trunc:
            self.obs, _ = self.env.reset()
        return bool(term or trunc)

    def explore(self) -> None:
        """The initial exploration steps (not counted in ``total_steps``)."""
        self.obs, _ = self.env.reset(seed=self.cfg.seed)
        with timed(self.timings, "env"):
            for _ in range(self.cfg.initial_exploration_steps):
                if self.cfg.initial_exploration == "random":
                    a = self.env.action_space.sample().astype(np.float64)
                else:
                    a = self.learner.predict(self.obs, deterministic=False)
                self._env_step(a)

    def refit(self, fit_done: Any = None) -> Future[ModelUpdate]:
        """Start a refit on the real data up to now and its imagined rollouts."""
        assert self.executor is not None and self.client is not None
        idx = self.rng.integers(0, self.data.n, size=self.cfg.rollouts_per_refit)
        job = RefitJob(
            refit_index=self.refits,
            step=self.step,
            batch=self.data.rows(self.server_acked),
            start_states=self.data.s[idx].copy(),
            start_rewards=self.data.r[idx].copy(),
            policy=self.learner.policy_snapshot(),
            fit_done=fit_done,
        )
        self.server_acked = self.data.n
        self.refits += 1
        return self.executor.submit(
            model_update, self.client, self.cfg, self.spec, job, self.learner.unscale_action
        )

    def absorb(self, up: ModelUpdate) -> None:
        """Move a finished refit's imagined transitions into the learner's buffer."""
        with timed(self.timings, "imagine_insert"):
            self.imagined.extend(up.obs, up.next_obs, up.scaled_actions, up.rewards, up.dones)
        self.version, self.q_lo = up.version, up.q_lo
        self.timings.fit += up.seconds_fit
        self.timings.rollout += up.seconds_rollout
        self.timings.push += up.seconds_push
        self.log.refit_row(
            {
                "step": self.step,
                "refit": up.refit_index,
                "model/requested_at_step": up.step,
                "model/version": up.version,
                "model/q_lo": up.q_lo if up.q_lo is not None else float("nan"),
                "model/num_transitions": up.num_transitions,
                "model/imagined": len(up.rewards),
                "model/imagined_reward_mean": float(np.mean(up.rewards))
                if len(up.rewards)
                else 0.0,
                "model/real_reward_mean": up.real_reward_mean,
                "model/start_reward_mean": up.start_reward_mean,
                "time/push": round(up.seconds_push, 4),
                "time/fit": round(up.seconds_fit, 4),
                "time/fit_server": up.seconds_fit_server,
                "time/rollout": round(up.seconds_rollout, 4),
            }
        )

    def wait_for_model(self) -> None:
        """Absorb the running refit, waiting for it if needed."""
        if self.pending is not None:
            with timed(self.timings, "model_wait"):
                up = self.pending.result()
            self.pending = None
            self.absorb(up)

    def flush(self) -> None:
        """Push the real steps no refit has sent (the final step's refit is skipped, but
        the server keeps every real step the run took)."""
        if self.client is not None and self.server_acked < self.data.n:
            with timed(self.timings, "push"):
                push_in_parts(self.client, self.data.rows(self.server_acked))
            self.server_acked = self.data.n

    def update(self) -> None:
        """``sac_updates_per_step`` gradient steps, once the buffer holds a batch."""
        if self.learner.replay_buffer.size() >= self.cfg.sac_batch_size:
            with timed(self.timings, "learner"):
                self.losses = self.learner.train(self.cfg.sac_updates_per_step)

    def evaluate(self) -> None:
        """Deterministic episodes from the fixed start states; one metrics.csv row."""
        with timed(self.timings, "evaluation"):
            ret, succ, se = evaluate(
                lambda o: self.learner.predict(o, deterministic=True),
                self.eval_env,
                self.cfg.eval_episodes,
            )
        row = {
            "step": self.step,
            "eval/return": ret,
            "eval/return_se": se,
            "eval/success": succ,
            "model/version": self.version,
            "model/refits": self.refits,
            "model/q_lo": self.q_lo if self.q_lo is not None else float("nan"),
            "train/updates": int(self.learner.n_updates),
            **{f"train/{k}": v for k, v in self.losses.items()},
            "time/wall": round(self.wall(), 3),
            **{f"time/{k}": v for k, v in self.timings.as_dict().items()},
        }
        self.log.eval_row(row)
        if self.bar is not None:
            self.bar.set_postfix(ret=f"{ret:.2f}", v=self.version)

    def checkpoint(self) -> None:
        """Everything a resumed run needs, written atomically (``checkpoint/state.pkl``)."""
        if self.pending is not None:
            raise RuntimeError("checkpoint with a refit in flight")  # the loop never does
        with timed(self.timings, "checkpoint"):
            self.ckpt_dir.mkdir(parents=True, exist_ok=True)
            state = {
                "format": CHECKPOINT_FORMAT,
                "train": self.cfg.to_dict(),
                "model_name": getattr(self.client, "model", None),
                "step": self.step,
                "refits": self.refits,
                "version": self.version,
                "q_lo": self.q_lo,
                "server_acked": self.server_acked,
                "losses": self.losses,
                "data": self.data.state(),
                "real_rb": self.real_rb.state(),
                "imagined": self.imagined.state(),
                "learner": self.learner.state_dict(),
                "rng": self.rng.bit_generator.state,
                # SB3's replay buffers sample with numpy's global RNG.
                "np_global": np.random.get_state(),
                "timings": asdict(self.timings),
                "wall": self.wall(),
                "rows": self.log.rows,
                "refit_rows": self.log.refit_rows,
            }
            atomic_pickle(self.ckpt_dir / "state.pkl", state)

    # ---- driving the phases ------------------------------------------------------------

    def wall(self) -> float:
        return self.wall_before + time.perf_counter() - self.started

    def _at_refit(self) -> bool:
        c = self.cfg
        return self.client is not None and self.step % c.refit_every == 0

    def _checkpoints(self) -> bool:
        return self.opts.checkpoint_every != 0

    def after_step(self, resumed_fit: Any = None, resuming: bool = False) -> None:
        """Everything the loop does at ``self.step`` after its real step: refit (the last
        step's is skipped: no update would use its rollouts), checkpoint, absorb, update,
        evaluate. ``resuming``: this step's checkpoint was just loaded."""
        c = self.cfg
        last = self.step >= c.total_steps
        if self._at_refit():
            if not resuming:
                self.wait_for_model()  # the previous refit must land first
                if self._checkpoints():
                    self.checkpoint()
            if not last:
                self.pending = self.refit(resumed_fit)
                if not self.opts.async_model or self.step == 0:
                    self.wait_for_model()  # the very first refit is always waited for
        elif self.client is None and self._checkpoints() and not resuming:
            every = self.opts.checkpoint_every or c.refit_every
            if self.step % every == 0:
                self.checkpoint()
        if self.pending is not None and self.pending.done():
            self.absorb(self.pending.result())
            self.pending = None
        if self.step > 0:
            self.update()
        if self.step % c.eval_every == 0 or last:
            self.evaluate()

    def run(self, resume: bool = False) -> RunResult:
        """The loop from the start, or from the checkpoint in the run directory."""
        c, opts = self.cfg, self.opts
        state = self._load_checkpoint() if resume else None
        opts.run_dir.mkdir(parents=True, exist_ok=True)
        if state is None:
            shutil.rmtree(opts.run_dir / "tb", ignore_errors=True)  # a fresh start's events only
            (opts.run_dir / "refits.csv").unlink(missing_ok=True)
            self._write_config()
        self.log = RunLog(
            opts.run_dir, tensorboard=opts.tensorboard, purge_step=state["step"] if state else None
        )
        try:
            if state is None:
                self.explore()
                if self.client is not None:
                    status = self.client.create(
                        self.spec.obs_dim, self.spec.act_dim, model_config(c, opts.model_overrides)
                    )
                    self._record_server(getattr(status, "server_build", "") or None)
                    if getattr(status, "num_transitions", 0):
                        raise CheckpointError(
                            f"server model {self.client.model!r} already holds "
                            f"{status.num_transitions} transitions and this run starts afresh: "
                            "name another model, or delete this one (hotgp models delete)"
                        )
                self._open_bar()
                self.after_step()  # step 0: the first refit, the first evaluation
            else:
                self._restore(state)
                self._record_resume()
                self._open_bar()
                self.after_step(resumed_fit=self._server_fit_since(state), resuming=True)
            while self.step < c.total_steps:
                if self.step % c.epoch_length == 0:
                    self.obs, _ = self.env.reset()  # the reference resets at iteration start
                self.collect(deterministic=c.real_actions == "mean")
                self.step += 1
                if self.bar is not None:
                    self.bar.update(1)
                self.after_step()
            self.wait_for_model()
            self.flush()
        finally:
            if self.bar is not None:
                self.bar.close()
            if self.executor is not None:
                self.executor.shutdown(wait=True, cancel_futures=True)
            self.log.close(f"{c.method} on {c.task} (seed {c.seed}, {c.learner})")
            self.env.close()
            self.eval_env.close()
        result = self._finish()
        if opts.delete_model_at_end and self.client is not None:
            delete = getattr(self.client, "delete", None)
            if delete is None:
                raise RuntimeError("this client cannot delete models")
            delete()
        return result

    def _open_bar(self) -> None:
        if self.opts.progress:
            from tqdm.auto import tqdm

            c = self.cfg
            self.bar = tqdm(
                total=c.total_steps,
                initial=self.step,
                desc=f"{c.method} {c.task} s{c.seed}",
                unit="step",
            )

    # ---- resume --------------------------------------------------------------------------

    def _write_config(self) -> None:
        opts = {k: v for k, v in self.opts.__dict__.items() if k != "run_dir"}
        doc = {
            "train": self.cfg.to_dict(),
            "options": {**opts, "run_dir": str(self.opts.run_dir)},
            "model_name": getattr(self.client, "model", None),
            "provenance": {**provenance(), "server_build": self.opts.server_build},
        }
        (self.opts.run_dir / "config.json").write_text(json.dumps(doc, indent=2))

    def _update_config(self, update: Callable[[dict[str, Any]], None]) -> None:
        path = self.opts.run_dir / "config.json"
        try:
            doc = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            return  # a run directory from before config.json: nothing to annotate
        update(doc)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(doc, indent=2))
        tmp.replace(path)

    def _record_server(self, build: str | None) -> None:
        """Put the server's build (from its status reply) into ``config.json``."""
        if build is None or build == self.opts.server_build:
            return

        def update(doc: dict[str, Any]) -> None:
            doc.setdefault("provenance", {})["server_build"] = build

        self._update_config(update)

    def _record_resume(self) -> None:
        """Append this resume's commit and server build to ``config.json`` (``resumes``), so
        a run continued at another commit or against another server says so."""
        build = None
        if self.client is not None:
            try:
                build = getattr(self.client.status(), "server_build", "") or None
            except HotGpError:
                build = None  # no model on the server: the resume re-creates it
        entry = {"step": self.step, **provenance(), "server_build": build}

        def update(doc: dict[str, Any]) -> None:
            doc.setdefault("resumes", []).append(entry)

        self._update_config(update)

    def _load_checkpoint(self) -> dict[str, Any]:
        path = self.ckpt_dir / "state.pkl"
        try:
            with path.open("rb") as f:
                state: dict[str, Any] = pickle.load(f)
        except FileNotFoundError as exc:
            raise CheckpointError(f"no checkpoint at {path}") from exc
        if state.get("format") != CHECKPOINT_FORMAT:
            raise CheckpointError(f"{path}: checkpoint format {state.get('format')!r} unknown")
        if state["train"] != self.cfg.to_dict():
            diff = sorted(
                k for k in state["train"] if state["train"][k] != self.cfg.to_dict().get(k)
            )
            raise CheckpointError(f"{path} was written with another config (differs in {diff})")
        name = getattr(self.client, "model", None)
        if state["model_name"] != name:
            raise CheckpointError(
                f"{path} trained server model {state['model_name']!r}, this run names {name!r}"
            )
        return state

    def _restore(self, st: Mapping[str, Any]) -> None:
        self.step, self.refits, self.version = st["step"], st["refits"], st["version"]
        self.q_lo, self.losses = st["q_lo"], dict(st["losses"])
        self.data.load_state(st["data"])
        self.real_rb.load_state(st["real_rb"])
        self.imagined.load_state(st["imagined"])
        self.learner.load_state_dict(st["learner"])
        self.rng.bit_generator.state = st["rng"]
        np.random.set_state(st["np_global"])
        self.timings = Timings(**st["timings"])
        self.wall_before = float(st["wall"])
        self.started = time.perf_counter()
        self.log.restore(st["rows"], st["refit_rows"])
        self.server_acked = st["server_acked"]
        # The episode in progress at the checkpoint is cut; a fresh one starts here.
        reset_seed = int(np.random.SeedSequence([self.cfg.seed, 7, self.step]).generate_state(1)[0])
        self.obs, _ = self.env.reset(seed=reset_seed)

    def _server_fit_since(self, st: Mapping[str, Any]) -> Any:
        """What the server did after the checkpoint, for the refit that follows it: how
        many of the rows it has (``server_acked``), and the fit report if that refit's fit
        had finished before the crash (None: fit again)."""
        if self.client is None or st["step"] >= self.cfg.total_steps:
            return None
        try:
            status = self.client.status()
        except HotGpError as exc:
            if exc.code != "UNKNOWN_MODEL":
                raise
            # The server lost the model (a new data dir): rebuild it from the run's own copy
            # of the real data. Its versions restart, which the refit log will show.
            warnings.warn(
                f"server has no model {self.client.model!r}: re-creating it from the "
                f"checkpoint's {self.data.n} real transitions",
                stacklevel=2,
            )
            spec, c = self.spec, self.cfg
            self.client.create(
                spec.obs_dim, spec.act_dim, model_config(c, self.opts.model_overrides)
            )
            self.server_acked = 0
            self.version = 0
            return None
        while getattr(status, "fitting", False):  # a fit started before the crash
            time.sleep(0.5)
            status = self.client.status()
        have = int(getattr(status, "num_received", None) or status.num_transitions)
        if have not in (self.data.n, self.server_acked):
            raise CheckpointError(
                f"the server holds {have} transitions of model {self.client.model!r}, the "
                f"checkpoint at step {self.step} has {self.server_acked} acknowledged and "
                f"{self.data.n} in all: not the run this checkpoint belongs to"
            )
        self.server_acked = have
        if status.version == self.version:
            return None
        if status.version == self.version + 1 and have == self.data.n:
            return status.last_fit  # the refit's fit finished; only its rollouts are redone
        raise CheckpointError(
            f"server model {self.client.model!r} is at version {status.version}, the checkpoint "
            f"at step {self.step} expects {self.version} or {self.version + 1}"
        )

    def _finish(self) -> RunResult:
        c = self.cfg
        returns = [r["eval/return"] for r in self.log.rows]
        steps = c.total_steps + c.initial_exploration_steps
        wall = self.wall()
        t = self.timings.as_dict()
        result = RunResult(
            run_dir=self.opts.run_dir,
            initial_return=float(returns[0]),
            final_return=float(returns[-1]),
            best_return=float(max(returns)),
            final_success=float(self.log.rows[-1]["eval/success"]),
            initial_return_se=float(self.log.rows[0]["eval/return_se"]),
            final_return_se=float(self.log.rows[-1]["eval/return_se"]),
            real_steps=c.total_steps,
            wall_seconds=wall,
            # Evaluation episodes are not part of the loop's cost.
            seconds_per_real_step=(wall - t["evaluation"]) / max(steps, 1),
            model_version=self.version,
            timings=t,
            sac_rows_real=self.real_rb.drawn,
            sac_rows_imagined=self.imagined.drawn,
        )
        write_summary(c, result)
        shutil.rmtree(self.ckpt_dir, ignore_errors=True)  # finished: summary.json says so
        return result


def write_summary(cfg: TrainConfig, result: RunResult) -> None:
    """``summary.json``: the result, per-step timings and the commit (marks a finished run)."""
    steps = cfg.total_steps + cfg.initial_exploration_steps
    doc = {
        **result.__dict__,
        "run_dir": str(result.run_dir),
        "task": cfg.task,
        "method": cfg.method,
        "seed": cfg.seed,
        "learner": cfg.learner,
        "timings_per_step": {k: v / max(steps, 1) for k, v in result.timings.items()},
        **provenance(),
    }
    tmp = result.run_dir / "summary.json.tmp"
    tmp.write_text(json.dumps(doc, indent=2))
    tmp.replace(result.run_dir / "summary.json")


def has_checkpoint(run_dir: Path) -> bool:
    """A resumable checkpoint exists in ``run_dir``."""
    return (run_dir / "checkpoint" / "state.pkl").is_file()


def train(
    cfg: TrainConfig,
    opts: RunOptions,
    client: ModelClient | None = None,
    resume: bool = False,
) -> RunResult:
    """Run ``cfg`` (model-based methods need ``client``, a model of their own);
    ``resume`` continues from the checkpoint in ``opts.run_dir``."""
    if cfg.method == "ppo":
        if resume:
            raise CheckpointError("ppo runs do not checkpoint: start it again")
        return train_ppo(cfg, opts)
    return Trainer(cfg, opts, client).run(resume=resume)


def train_ppo(cfg: TrainConfig, opts: RunOptions) -> RunResult:
    """Model-free PPO (SB3's own loop) with the same evaluation schedule."""
    from stable_baselines3.common.callbacks import BaseCallback

    torch.set_num_threads(opts.torch_threads)
    env = tasks.make(cfg.task, seed=cfg.seed)
    eval_env = tasks.make(cfg.task, seed=cfg.seed + 10_000)
    opts.run_dir.mkdir(parents=True, exist_ok=True)
    (opts.run_dir / "config.json").write_text(
        json.dumps({"train": cfg.to_dict(), "provenance": provenance()}, indent=2)
    )
    log = RunLog(opts.run_dir, tensorboard=opts.tensorboard)
    # SB3's default rollout of 2048 steps would overrun short budgets.
    n_steps = min(2048, max(64, cfg.total_steps))
    ppo = PPO(
        "MlpPolicy",
        env,
        n_steps=n_steps,
        batch_size=min(64, n_steps),
        seed=cfg.seed,
        device="cpu",
        verbose=0,
    )
    # SB3's configure() makes a /tmp/SB3-<date> folder per call even with no outputs.
    ppo.set_logger(Sb3Logger(folder=None, output_formats=[]))
    started = time.perf_counter()
    timings = Timings()

    def act(o: Array) -> Array:
        a, _ = ppo.predict(o, deterministic=True)
        return np.asarray(a)

    def do_eval(step: int) -> None:
        with timed(timings, "evaluation"):
            ret, succ, se = evaluate(act, eval_env, cfg.eval_episodes)
        log.eval_row(
            {
                "step": step,
                "eval/return": ret,
                "eval/return_se": se,
                "eval/success": succ,
                "time/wall": round(time.perf_counter() - started, 3),
            }
        )

    bar = None
    if opts.progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=cfg.total_steps, desc=f"ppo {cfg.task} s{cfg.seed}", unit="step")

    class EvalEvery(BaseCallback):
        def _on_step(self) -> bool:
            if bar is not None:
                bar.update(1)
            if self.num_timesteps % cfg.eval_every == 0:
                do_eval(self.num_timesteps)
                if bar is not None:
                    bar.set_postfix(ret=f"{log.rows[-1]['eval/return']:.2f}")
            return self.num_timesteps < cfg.total_steps  # stop at the budget

    do_eval(0)
    try:
        ppo.learn(total_timesteps=cfg.total_steps, callback=EvalEvery())
        if log.rows[-1]["step"] != cfg.total_steps:
            do_eval(cfg.total_steps)
    finally:
        if bar is not None:
            bar.close()
        log.close(f"ppo on {cfg.task} (seed {cfg.seed})")
    wall = time.perf_counter() - started
    returns = [r["eval/return"] for r in log.rows]
    result = RunResult(
        run_dir=opts.run_dir,
        initial_return=float(returns[0]),
        final_return=float(returns[-1]),
        best_return=float(max(returns)),
        final_success=float(log.rows[-1]["eval/success"]),
        initial_return_se=float(log.rows[0]["eval/return_se"]),
        final_return_se=float(log.rows[-1]["eval/return_se"]),
        real_steps=cfg.total_steps,
        wall_seconds=wall,
        seconds_per_real_step=(wall - timings.evaluation) / max(cfg.total_steps, 1),
        model_version=0,
        timings=timings.as_dict(),
    )
    write_summary(cfg, result)
    return result
