"""The MBPO-style training loop against a served model, and the model-free baselines.

One run = one task, one method, one seed, one run directory. Model-based methods keep the
model in hotgpd: every ``refit_every`` real steps the loop pushes the new transitions,
asks for a refit, draws ``rollouts_per_refit`` start states uniformly from the real data,
rolls them ``horizon`` steps through ``<model>/rollout`` with the policy's stochastic
actions, and trains SB3 SAC with ``sac_updates_per_step`` gradient steps per real step on
those imagined transitions (plus a ``real_data_ratio`` share of real ones). Model-free
``sac`` runs the same loop on real data only; ``ppo`` is SB3's own ``learn``. Every method
is evaluated the same way: deterministic episodes on a separate environment.

Departure from the reference (a knob, on by default): the refit and its rollouts run in a
background thread while SAC keeps training on the previous model's imagined data, so the
model costs wall time only when it is slower than ``refit_every`` real steps of SAC (the
reference stops everything during each refit). ``async_model=False`` restores the
reference's order exactly; the very first refit is always waited for.

Each run directory gets ``config.json`` (the resolved config), ``metrics.csv`` (one row per
evaluation: returns, losses, timings, model version), ``refits.csv`` (one row per refit:
``requested_at_step`` is the real step whose data it was fit to, ``step`` the later one at
which its imagined data reached SAC's buffer; ``imagined_reward_mean`` is the reward of
those rollouts, ``start_reward_mean`` the real reward recorded at their start states),
TensorBoard events under ``tb/``, and ``learning_curve.png``.
"""

from __future__ import annotations

import copy
import csv
import json
import math
import time
from collections.abc import Callable, Iterator, Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import gymnasium as gym
import numpy as np
import torch
from numpy.typing import NDArray
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.logger import Logger as Sb3Logger
from stable_baselines3.common.type_aliases import ReplayBufferSamples

from hotgp import tasks
from hotgp.config import TrainConfig, rollout_requests_per_refit, rule_params

Array = NDArray[np.float64]


class ModelClient(Protocol):
    """What the loop needs of :class:`hotgp.Client` (a fake can stand in for tests)."""

    def create(
        self, state_dim: int, action_dim: int, config: dict[str, Any] | None = None
    ) -> Any: ...
    def push_transitions(
        self, states: Array, actions: Array, next_states: Array, rewards: Array
    ) -> Any: ...
    def fit(self, from_scratch: bool = False, timeout: float | None = None) -> Any: ...
    def rollout(self, states: Array, actions: Array, rule: str | None = None, **kw: Any) -> Any: ...


# ---- run options that are not part of the experiment's config -------------------------


@dataclass(frozen=True, kw_only=True)
class RunOptions:
    """How a run executes (none of it changes what is learned, except ``async_model``)."""

    run_dir: Path
    async_model: bool = True
    """Refit and roll out in the background while SAC trains on the previous model."""
    torch_threads: int = 1
    """Torch threads for SAC (the server uses the other cores)."""
    progress: bool = True
    """Show a progress bar with ETA and the last evaluation return."""
    tensorboard: bool = True
    model_overrides: dict[str, Any] = field(default_factory=dict)
    """Merged into the server's ModelConfig JSON (e.g. ``{"mlp": {"hidden": 64}}``)."""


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
    mlp = {"lr": cfg.model_lr, "weight_decay": cfg.model_weight_decay}
    if cfg.model_kind == "ensemble":
        return {
            "kind": "ensemble",
            "ensemble": {"members": cfg.ensemble_size, "elites": cfg.num_elites, "mlp": mlp},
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


# ---- buffers -----------------------------------------------------------------------------


class ImaginedBuffer(ReplayBuffer):
    """SB3's replay buffer with a vectorized ``extend`` and a count of sampled rows."""

    drawn: int = 0
    """Rows handed to the learner so far (shows which data SAC actually trained on)."""

    def sample(self, batch_size: int, env: Any = None) -> ReplayBufferSamples:
        self.drawn += batch_size
        return super().sample(batch_size, env)

    def extend(
        self,
        obs: Array,
        next_obs: Array,
        scaled_actions: Array,
        rewards: Array,
        dones: NDArray[np.bool_],
    ) -> None:
        n = len(obs)
        if n == 0:
            return
        if n > self.buffer_size:  # only the newest rows survive a FIFO anyway
            obs, next_obs, scaled_actions, rewards, dones = (
                x[-self.buffer_size :] for x in (obs, next_obs, scaled_actions, rewards, dones)
            )
            n = self.buffer_size
        idx = (self.pos + np.arange(n)) % self.buffer_size
        self.observations[idx, 0] = obs
        self.next_observations[idx, 0] = next_obs
        self.actions[idx, 0] = scaled_actions
        self.rewards[idx, 0] = rewards
        self.dones[idx, 0] = dones
        self.timeouts[idx, 0] = 0.0
        if self.pos + n >= self.buffer_size:
            self.full = True
        self.pos = (self.pos + n) % self.buffer_size


class MixedBuffer(ReplayBuffer):
    """Samples a fixed share of each batch from real data and the rest from imagination."""

    def __init__(self, imagined: ImaginedBuffer, real: ImaginedBuffer, real_ratio: float):
        # No storage of its own: it only routes ``sample``.
        self.imagined, self.real, self.real_ratio = imagined, real, real_ratio
        self.device = imagined.device

    def size(self) -> int:
        return self.imagined.size()

    def sample(self, batch_size: int, env: Any = None) -> ReplayBufferSamples:
        n_real = round(batch_size * self.real_ratio) if self.real.size() else 0
        parts = []
        if n_real:
            parts.append(self.real.sample(n_real, env))
        if batch_size - n_real:
            parts.append(self.imagined.sample(batch_size - n_real, env))
        if len(parts) == 1:
            return parts[0]
        # Optional fields (e.g. n-step ``discounts``) are None in both parts.
        return ReplayBufferSamples(
            *(
                None if any(x is None for x in xs) else torch.cat(xs)
                for xs in zip(*parts, strict=True)
            )
        )


class RealData:
    """Every real transition, plus which ones the server has not acknowledged yet."""

    def __init__(self, obs_dim: int, act_dim: int, capacity: int) -> None:
        self.s = np.zeros((capacity, obs_dim))
        self.a = np.zeros((capacity, act_dim))
        self.s2 = np.zeros((capacity, obs_dim))
        self.r = np.zeros(capacity)
        self.n = 0
        self.sent = 0

    def add(self, s: Array, a: Array, r: float, s2: Array) -> None:
        if self.n == len(self.s):  # grow: the real buffer keeps everything
            for name in ("s", "a", "s2", "r"):
                x = getattr(self, name)
                setattr(self, name, np.concatenate([x, np.zeros_like(x)]))
        self.s[self.n], self.a[self.n], self.r[self.n], self.s2[self.n] = s, a, r, s2
        self.n += 1

    def unsent(self) -> tuple[Array, Array, Array, Array]:
        sl = slice(self.sent, self.n)
        return self.s[sl].copy(), self.a[sl].copy(), self.s2[sl].copy(), self.r[sl].copy()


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
    fit: Any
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


def _request_seed(seed: int, *path: int) -> int:
    """A 64-bit seed for one rollout request, distinct per run, refit, chunk and step."""
    return int(np.random.SeedSequence([seed, *path]).generate_state(2, np.uint64)[0])


def model_update(
    client: ModelClient,
    cfg: TrainConfig,
    spec: tasks.TaskSpec,
    refit_index: int,
    step: int,
    batch: tuple[Array, Array, Array, Array],
    start_states: Array,
    start_rewards: Array,
    actor: torch.nn.Module,
    unscale: Callable[[Array], Array],
) -> ModelUpdate:
    """Push ``batch`` (the real steps up to ``step``), refit, and roll ``start_states`` out
    ``cfg.horizon`` steps.

    ``start_rewards`` are the real rewards recorded at ``start_states`` (for the log).
    ``actor`` is a private copy of the policy (the learner keeps training the original in
    the main thread), ``unscale`` maps its [-1, 1] actions to the environment's bounds.
    """
    t0 = time.perf_counter()
    if len(batch[0]):
        client.push_transitions(*batch)
    t1 = time.perf_counter()
    report = client.fit()
    t2 = time.perf_counter()
    params = rule_params(cfg, refit_index)
    out: dict[str, list[Array]] = {k: [] for k in ("s", "a", "r", "s2", "d")}
    version = int(getattr(report, "version", 0))
    chunks = rollout_requests_per_refit(cfg)
    bs = cfg.rollout_batch_size
    for c in range(chunks):
        s = start_states[c * bs : (c + 1) * bs]
        for k in range(cfg.horizon):
            if len(s) == 0:
                break
            with torch.no_grad():
                scaled = actor(torch.as_tensor(s, dtype=torch.float32)).numpy()
            scaled = scaled.astype(np.float64)
            # With hallucinated control the policy's last d outputs are H-UCRL's eta.
            a = unscale(scaled)[:, : spec.act_dim]
            extra = {"eta": scaled[:, spec.act_dim :]} if cfg.rule == "hucrl" else {}
            res = client.rollout(
                s,
                a,
                cfg.rule,
                seed=_request_seed(cfg.seed, refit_index, c, k),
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
    return ModelUpdate(
        refit_index=refit_index,
        step=step,
        version=version,
        fit=report,
        q_lo=params.get("q_lo"),
        obs=cat["s"],
        scaled_actions=cat["a"],
        rewards=cat["r"],
        next_obs=cat["s2"],
        dones=cat["d"].astype(bool),
        seconds_push=t1 - t0,
        seconds_fit=t2 - t1,
        seconds_rollout=t3 - t2,
        real_reward_mean=float(np.mean(batch[3])) if len(batch[3]) else float("nan"),
        start_reward_mean=float(np.mean(start_rewards)) if len(start_rewards) else float("nan"),
    )


# ---- evaluation and logging ---------------------------------------------------------------


def evaluate(
    act: Callable[[Array], Array], env: gym.Env, episodes: int, seed: int
) -> tuple[float, float, float]:
    """Mean return, success rate and the mean's standard error over deterministic episodes.

    Episode ``ep`` always resets with ``seed + ep``, so every evaluation of a run faces the
    same starts (targets, on Reacher) and the curve compares like with like.
    """
    returns, successes = [], []
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep)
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


@dataclass
class Timings:
    """Wall seconds per phase of the main thread (the model thread is timed separately)."""

    env: float = 0.0
    learner: float = 0.0
    model_wait: float = 0.0
    imagine_insert: float = 0.0
    evaluation: float = 0.0
    model_thread_fit: float = 0.0
    model_thread_rollout: float = 0.0
    model_thread_push: float = 0.0

    def as_dict(self) -> dict[str, float]:
        return {k: round(v, 4) for k, v in self.__dict__.items()}


@contextmanager
def _timed(t: Timings, name: str) -> Iterator[None]:
    t0 = time.perf_counter()
    try:
        yield
    finally:
        setattr(t, name, getattr(t, name) + time.perf_counter() - t0)


@dataclass
class RunLog:
    """CSV, TensorBoard and the learning-curve plot of one run."""

    run_dir: Path
    tensorboard: bool = True
    rows: list[dict[str, Any]] = field(default_factory=list)
    refit_rows: list[dict[str, Any]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.writer: Any = None
        if self.tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(str(self.run_dir / "tb"))

    def eval_row(self, row: dict[str, Any]) -> None:
        self.rows.append(row)
        _write_csv(self.run_dir / "metrics.csv", self.rows)
        if self.writer is not None:
            for k, v in row.items():
                if isinstance(v, int | float) and k != "step" and math.isfinite(float(v)):
                    self.writer.add_scalar(k, v, row["step"])
            self.writer.flush()

    def refit_row(self, row: dict[str, Any]) -> None:
        self.refit_rows.append(row)
        _write_csv(self.run_dir / "refits.csv", self.refit_rows)
        if self.writer is not None:
            for k in ("seconds_fit", "seconds_rollout", "imagined_reward_mean", "real_reward_mean"):
                if k in row and math.isfinite(float(row[k])):
                    self.writer.add_scalar(f"refit/{k}", row[k], row["step"])

    def close(self, title: str) -> None:
        if self.writer is not None:
            self.writer.close()
        from hotgp.plots import plot_run

        plot_run(self.rows, self.refit_rows, self.run_dir / "learning_curve.png", title)


def _write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    keys: list[str] = []
    for row in rows:
        keys += [k for k in row if k not in keys]
    tmp = path.with_suffix(".tmp")
    with tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    tmp.replace(path)  # atomic: a crash never leaves a half-written CSV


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
    """Rows of real data SAC's updates sampled."""
    sac_rows_imagined: int = 0
    """Rows of imagined data SAC's updates sampled."""


def _make_sac(cfg: TrainConfig, env: gym.Env) -> SAC:
    sac = SAC(
        "MlpPolicy",
        env,
        learning_rate=cfg.sac_lr,
        buffer_size=1,  # replaced below: SAC trains from our buffers
        learning_starts=0,
        batch_size=cfg.sac_batch_size,
        tau=cfg.sac_tau,
        gamma=cfg.sac_gamma,
        ent_coef=f"auto_{cfg.sac_initial_alpha}",
        target_update_interval=cfg.sac_target_update_interval,
        target_entropy=cfg.sac_target_entropy,
        policy_kwargs={"net_arch": [cfg.sac_hidden_size, cfg.sac_hidden_size]},
        seed=cfg.seed,
        device="cpu",
        verbose=0,
    )
    # SB3's configure() makes a /tmp/SB3-<date> folder per call even with no outputs.
    sac.set_logger(Sb3Logger(folder=None, output_formats=[]))
    return sac


def train(
    cfg: TrainConfig,
    opts: RunOptions,
    client: ModelClient | None = None,
) -> RunResult:
    """Run ``cfg`` (model-based methods need ``client``, a model of their own)."""
    if cfg.method == "ppo":
        return train_ppo(cfg, opts)
    if (cfg.model_kind is not None) != (client is not None):
        raise ValueError(
            f"method {cfg.method!r} {'needs' if cfg.model_kind else 'takes no'} model client"
        )
    torch.set_num_threads(opts.torch_threads)
    spec = tasks.TASKS[cfg.task]
    env = tasks.make(cfg.task, seed=cfg.seed)
    eval_env = tasks.make(cfg.task, seed=cfg.seed + 10_000)
    if cfg.rule == "hucrl":  # the policy also outputs eta (H-UCRL's hallucinated control)
        env = HallucinatedControl(env, spec.obs_dim)
        eval_env = HallucinatedControl(eval_env, spec.obs_dim)
    env.action_space.seed(cfg.seed + 2)
    rng = np.random.default_rng(cfg.seed)
    (opts.run_dir).mkdir(parents=True, exist_ok=True)
    (opts.run_dir / "config.json").write_text(
        json.dumps(
            {"train": cfg.to_dict(), "options": {**opts.__dict__, "run_dir": str(opts.run_dir)}},
            indent=2,
        )
    )
    log = RunLog(opts.run_dir, tensorboard=opts.tensorboard)
    sac = _make_sac(cfg, env)
    obs_space, act_space = env.observation_space, env.action_space
    real_rb = ImaginedBuffer(
        cfg.total_steps + cfg.initial_exploration_steps, obs_space, act_space, device="cpu"
    )
    imagined = ImaginedBuffer(cfg.sac_buffer_size, obs_space, act_space, device="cpu")
    if client is None:
        sac.replay_buffer = real_rb
    elif cfg.real_data_ratio > 0:
        sac.replay_buffer = MixedBuffer(imagined, real_rb, cfg.real_data_ratio)
    else:
        sac.replay_buffer = imagined
    data = RealData(spec.obs_dim, spec.act_dim, 1024)
    timings = Timings()
    started = time.perf_counter()

    def act(o: Array, deterministic: bool) -> Array:
        a, _ = sac.predict(o, deterministic=deterministic)
        return np.asarray(a, dtype=np.float64)

    def env_step(o: Array, a: Array) -> tuple[Array, bool]:
        o2, r, term, trunc, _ = env.step(a)
        data.add(o, a[: spec.act_dim], float(r), o2)
        real_rb.extend(
            o[None], o2[None], sac.policy.scale_action(a)[None], np.array([r]), np.array([term])
        )
        return o2, bool(term or trunc)

    # Initial exploration (not counted in total_steps).
    obs, _ = env.reset(seed=cfg.seed)
    with _timed(timings, "env"):
        for _ in range(cfg.initial_exploration_steps):
            if cfg.initial_exploration == "random":
                a = env.action_space.sample().astype(np.float64)
            else:
                a = act(obs, deterministic=False)
            obs, done = env_step(obs, a)
            if done:
                obs, _ = env.reset()

    executor = ThreadPoolExecutor(max_workers=1) if client is not None else None
    pending: Future[ModelUpdate] | None = None
    refits = 0
    version = 0
    q_lo: float | None = None
    last: dict[str, float] = {}

    def submit(step: int) -> Future[ModelUpdate]:
        nonlocal refits
        assert executor is not None and client is not None
        batch = data.unsent()
        data.sent = data.n
        idx = rng.integers(0, data.n, size=cfg.rollouts_per_refit)
        actor = copy.deepcopy(sac.actor)
        actor.eval()
        fut = executor.submit(
            model_update,
            client,
            cfg,
            spec,
            refits,
            step,
            batch,
            data.s[idx].copy(),
            data.r[idx].copy(),
            actor,
            sac.policy.unscale_action,
        )
        refits += 1
        return fut

    def absorb(up: ModelUpdate, step: int) -> None:
        nonlocal version, q_lo
        with _timed(timings, "imagine_insert"):
            imagined.extend(up.obs, up.next_obs, up.scaled_actions, up.rewards, up.dones)
        version, q_lo = up.version, up.q_lo
        timings.model_thread_fit += up.seconds_fit
        timings.model_thread_rollout += up.seconds_rollout
        timings.model_thread_push += up.seconds_push
        log.refit_row(
            {
                "step": step,
                "refit": up.refit_index,
                "requested_at_step": up.step,
                "version": up.version,
                "q_lo": up.q_lo if up.q_lo is not None else float("nan"),
                "num_transitions": int(getattr(up.fit, "num_transitions", 0)),
                "seconds_push": round(up.seconds_push, 4),
                "seconds_fit": round(up.seconds_fit, 4),
                "seconds_fit_server": float(getattr(up.fit, "seconds", float("nan"))),
                "seconds_rollout": round(up.seconds_rollout, 4),
                "imagined": len(up.rewards),
                "imagined_reward_mean": float(np.mean(up.rewards)) if len(up.rewards) else 0.0,
                "real_reward_mean": up.real_reward_mean,
                "start_reward_mean": up.start_reward_mean,
            }
        )

    if client is not None:
        client.create(spec.obs_dim, spec.act_dim, model_config(cfg, opts.model_overrides))
        with _timed(timings, "model_wait"):
            absorb(submit(0).result(), 0)

    def do_eval(step: int) -> None:
        with _timed(timings, "evaluation"):
            ret, succ, se = evaluate(
                lambda o: act(o, deterministic=True), eval_env, cfg.eval_episodes, cfg.seed
            )
        wall = time.perf_counter() - started
        row = {
            "step": step,
            "wall_seconds": round(wall, 3),
            "eval_return": ret,
            "eval_return_se": se,
            "eval_success": succ,
            "model_version": version,
            "refits": refits,
            "q_lo": q_lo if q_lo is not None else float("nan"),
            "sac_updates": int(sac._n_updates),
            **last,
            **{f"t_{k}": v for k, v in timings.as_dict().items()},
        }
        log.eval_row(row)
        if bar is not None:
            bar.set_postfix(ret=f"{ret:.2f}", v=version)

    bar = None
    if opts.progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=cfg.total_steps, desc=f"{cfg.method} {cfg.task} s{cfg.seed}", unit="step")
    sb3_logger = sac.logger
    try:
        do_eval(0)
        step = 0
        while step < cfg.total_steps:
            obs, _ = env.reset()  # the reference resets at every iteration start
            for _ in range(cfg.epoch_length):
                if step >= cfg.total_steps:
                    break
                with _timed(timings, "env"):
                    obs, done = env_step(obs, act(obs, deterministic=cfg.real_actions == "mean"))
                    if done:
                        obs, _ = env.reset()
                step += 1
                if client is not None and step % cfg.refit_every == 0:
                    if pending is not None:  # the previous refit must land first
                        with _timed(timings, "model_wait"):
                            absorb(pending.result(), step)
                    pending = submit(step)
                    if not opts.async_model:
                        with _timed(timings, "model_wait"):
                            absorb(pending.result(), step)
                        pending = None
                if pending is not None and pending.done():
                    absorb(pending.result(), step)
                    pending = None
                if sac.replay_buffer.size() >= cfg.sac_batch_size:
                    with _timed(timings, "learner"):
                        sac.train(cfg.sac_updates_per_step, cfg.sac_batch_size)
                    vals = sb3_logger.name_to_value
                    last = {
                        k.split("/")[1]: float(vals[k])
                        for k in ("train/critic_loss", "train/actor_loss", "train/ent_coef")
                        if k in vals
                    }
                if bar is not None:
                    bar.update(1)
                if step % cfg.eval_every == 0 or step == cfg.total_steps:
                    do_eval(step)
        if pending is not None:
            absorb(pending.result(), step)
            pending = None
    finally:
        if bar is not None:
            bar.close()
        if executor is not None:
            executor.shutdown(wait=True, cancel_futures=True)
        log.close(f"{cfg.method} on {cfg.task} (seed {cfg.seed})")
        env.close()
        eval_env.close()
    result = _result(
        cfg,
        opts,
        log,
        started,
        timings,
        version,
        steps=cfg.total_steps + cfg.initial_exploration_steps,
        sac_rows_real=real_rb.drawn,
        sac_rows_imagined=imagined.drawn,
    )
    return result


def _result(
    cfg: TrainConfig,
    opts: RunOptions,
    log: RunLog,
    started: float,
    timings: Timings,
    version: int,
    steps: int,
    **rows: int,
) -> RunResult:
    """The run's summary (also written to ``summary.json``)."""
    wall = time.perf_counter() - started
    returns = [r["eval_return"] for r in log.rows]
    result = RunResult(
        run_dir=opts.run_dir,
        initial_return=float(returns[0]),
        final_return=float(returns[-1]),
        best_return=float(max(returns)),
        final_success=float(log.rows[-1]["eval_success"]),
        real_steps=cfg.total_steps,
        wall_seconds=wall,
        # Evaluation episodes are not part of the loop's cost.
        seconds_per_real_step=(wall - timings.evaluation) / max(steps, 1),
        model_version=version,
        timings=timings.as_dict(),
        **rows,
    )
    (opts.run_dir / "summary.json").write_text(
        json.dumps({**result.__dict__, "run_dir": str(result.run_dir)}, indent=2)
    )
    return result


def train_ppo(cfg: TrainConfig, opts: RunOptions) -> RunResult:
    """Model-free PPO (SB3's own loop) with the same evaluation schedule."""
    from stable_baselines3.common.callbacks import BaseCallback

    torch.set_num_threads(opts.torch_threads)
    env = tasks.make(cfg.task, seed=cfg.seed)
    eval_env = tasks.make(cfg.task, seed=cfg.seed + 10_000)
    opts.run_dir.mkdir(parents=True, exist_ok=True)
    (opts.run_dir / "config.json").write_text(json.dumps({"train": cfg.to_dict()}, indent=2))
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
    ppo.set_logger(Sb3Logger(folder=None, output_formats=[]))  # see _make_sac
    started = time.perf_counter()
    timings = Timings()

    def act(o: Array) -> Array:
        a, _ = ppo.predict(o, deterministic=True)
        return np.asarray(a)

    def do_eval(step: int) -> None:
        with _timed(timings, "evaluation"):
            ret, succ, se = evaluate(act, eval_env, cfg.eval_episodes, cfg.seed)
        log.eval_row(
            {
                "step": step,
                "wall_seconds": round(time.perf_counter() - started, 3),
                "eval_return": ret,
                "eval_return_se": se,
                "eval_success": succ,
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
                    bar.set_postfix(ret=f"{log.rows[-1]['eval_return']:.2f}")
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
    return _result(cfg, opts, log, started, timings, 0, steps=cfg.total_steps)
