"""One SAC interface over stable-baselines3 (PyTorch) and SBX (JAX).

The training loop owns the replay buffers and the schedule; a :class:`Learner` only takes
gradient steps on whatever buffer it is handed, acts, and saves and restores its state.
:func:`make_learner` builds either backend from the same ``TrainConfig`` fields: learning
rate, batch size, tau, gamma, automatic entropy tuning from ``sac_initial_alpha``, the
target entropy, the target-update interval, two ReLU hidden layers of ``sac_hidden_size``
for the actor and each of the two critics, ``cfg.seed``, CPU, and a logger with no
outputs. :meth:`Learner.train` reports SB3's own statistics (means over the call's
gradient steps) for both backends, since SB3 exposes nothing per step.

Randomness, and what a checkpoint must hold besides :meth:`Learner.state_dict`:

* Building a learner calls SB3's ``set_random_seed(cfg.seed)`` (SBX inherits it), which
  reseeds Python's ``random``, **numpy's global RNG**, torch's global RNG and
  ``env.action_space``.
* SB3's ``ReplayBuffer.sample`` draws its rows with ``np.random.randint`` (numpy's global
  RNG), for both backends here. The learner's state does not include that RNG: a resumable
  loop saves ``np.random.get_state()`` next to the buffers.
* SB3 draws its policy noise from torch's global RNG (saved in the sb3 state); SBX from JAX
  PRNG keys held by the algorithm and its policy (saved in the sbx state).
* :meth:`Learner.policy_snapshot` draws from a generator of its own, seeded from
  ``cfg.seed`` and the snapshot's index, so imagined rollouts never touch the training
  RNGs and are reproducible.

SBX runs its updates through :func:`_sbx_updates` (built from SBX's own ``update_critic``,
``update_actor_and_temperature`` and ``soft_update``) instead of ``sbx.SAC.train``, for two
reasons: SBX has no ``target_update_interval``, and its ``train`` draws all
``batch_size * gradient_steps`` rows in one ``sample`` call and slices them in order, which
would give every gradient step of a :class:`hotgp.train.MixedBuffer` either only real or
only imagined rows. Here each gradient step gets its own ``sample(batch_size)`` call, in
the same order and with the same numpy draws as SB3.

JAX fixes its CPU thread pool when it is first imported: set ``XLA_FLAGS`` (see
:func:`xla_cpu_flags`) in the environment before anything imports ``jax``.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import threading
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Protocol

import gymnasium as gym
import numpy as np
import torch
from numpy.typing import NDArray

if TYPE_CHECKING:
    from hotgp.config import TrainConfig

Array = NDArray[np.float64]

LOSS_KEYS = ("critic_loss", "actor_loss", "ent_coef")
"""What :meth:`Learner.train` reports, each the mean over that call's gradient steps."""

_SNAPSHOT_STREAM = 0x5EED_5A4
"""Tags the seeds of policy snapshots so they never coincide with another use of cfg.seed."""


class Learner(Protocol):
    """SAC that trains on a buffer the caller owns (``backend`` is "sb3" or "sbx")."""

    backend: str
    replay_buffer: Any
    """Where :meth:`train` samples from: an SB3 ``ReplayBuffer`` or anything with
    ``sample(batch_size, env)`` and ``size()``; assign the loop's buffer here."""

    @property
    def n_updates(self) -> int:
        """Gradient steps taken so far."""
        ...

    def train(self, gradient_steps: int) -> dict[str, float]:
        """Take ``gradient_steps`` SAC updates at ``cfg.sac_batch_size``; return
        ``critic_loss``, ``actor_loss`` and ``ent_coef``, each the mean over these steps."""
        ...

    def predict(self, obs: Array, deterministic: bool) -> Array:
        """Action(s) in the environment's bounds: ``[d] -> [m]``, ``[n, d] -> [n, m]``."""
        ...

    def policy_snapshot(self) -> Callable[[Array], Array]:
        """A frozen copy of the current policy: ``[n, d]`` observations to stochastic
        ``[n, m]`` actions in [-1, 1]; safe to call from another thread while :meth:`train`
        runs."""
        ...

    def scale_action(self, a: Array) -> Array:
        """Environment bounds to [-1, 1] (what the replay buffer stores)."""
        ...

    def unscale_action(self, a: Array) -> Array:
        """[-1, 1] to the environment's bounds."""
        ...

    def state_dict(self) -> dict[str, Any]:
        """Everything a resumed learner needs to continue exactly, as numpy and Python
        objects (picklable); numpy's global RNG is not included (see the module doc)."""
        ...

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`state_dict` returned (from a learner built the same way)."""
        ...


def make_learner(cfg: TrainConfig, env: gym.Env) -> Learner:
    """The SAC learner ``cfg.learner`` names, for ``env``'s spaces (``env.action_space``
    as it is, e.g. widened by ``HallucinatedControl``)."""
    if cfg.learner == "sb3":
        return Sb3Learner(cfg, env)
    if cfg.learner == "sbx":
        return SbxLearner(cfg, env)
    raise ValueError(f"unknown learner {cfg.learner!r}; choose 'sb3' or 'sbx'")


def xla_cpu_flags(threads: int) -> str:
    """``XLA_FLAGS`` that cap XLA's CPU compute at ``threads`` threads (set before importing
    jax; 1 turns Eigen's multithreading off). The cap covers XLA's compute pool only: an SBX
    learner with ``threads=1`` was measured keeping 1.5–1.7 cores busy, the rest being
    JAX's and Python's own threads (``docs/benchmarks.md``)."""
    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    if threads == 1:
        return "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
    return f"--xla_cpu_multi_thread_eigen=true intra_op_parallelism_threads={threads}"


def _snapshot_seed(seed: int, index: int) -> int:
    """A 31-bit seed for snapshot ``index`` of a run seeded ``seed``."""
    state = np.random.SeedSequence([seed, _SNAPSHOT_STREAM, index]).generate_state(1)
    return int(state[0] >> 1)


def _no_output_logger() -> Any:
    from stable_baselines3.common.logger import Logger

    # SB3's configure() makes a /tmp/SB3-<date> folder per call even with no outputs.
    return Logger(folder=None, output_formats=[])


class _Bounds:
    """Affine map between a Box action space and [-1, 1], in float64."""

    def __init__(self, space: gym.Space[Any]) -> None:
        if not isinstance(space, gym.spaces.Box):
            raise TypeError(f"SAC needs a Box action space, got {space}")
        self.low = np.asarray(space.low, dtype=np.float64)
        self.high = np.asarray(space.high, dtype=np.float64)

    def scale(self, a: Array) -> Array:
        return 2.0 * (np.asarray(a, dtype=np.float64) - self.low) / (self.high - self.low) - 1.0

    def unscale(self, a: Array) -> Array:
        return self.low + 0.5 * (np.asarray(a, dtype=np.float64) + 1.0) * (self.high - self.low)


def _sac_kwargs(cfg: TrainConfig) -> dict[str, Any]:
    """Constructor arguments SB3's and SBX's SAC share (``_make_sac`` in hotgp.train)."""
    return {
        "learning_rate": cfg.sac_lr,
        "buffer_size": 1,  # never used: train() samples from the loop's buffer
        "learning_starts": 0,
        "batch_size": cfg.sac_batch_size,
        "tau": cfg.sac_tau,
        "gamma": cfg.sac_gamma,
        "ent_coef": f"auto_{cfg.sac_initial_alpha}",
        "target_entropy": cfg.sac_target_entropy,
        "seed": cfg.seed,
        "device": "cpu",
        "verbose": 0,
    }


# ---- stable-baselines3 ---------------------------------------------------------------------


def _to_numpy(tree: Any) -> Any:
    """Tensors to numpy copies (never views of live parameters), containers kept."""
    if isinstance(tree, torch.Tensor):
        return tree.detach().cpu().numpy().copy()
    if isinstance(tree, dict):
        return {k: _to_numpy(v) for k, v in tree.items()}
    if isinstance(tree, list | tuple):
        return type(tree)(_to_numpy(v) for v in tree)
    return tree


def _to_torch(tree: Any) -> Any:
    """Inverse of :func:`_to_numpy`."""
    if isinstance(tree, np.ndarray):
        return torch.from_numpy(tree.copy())
    if isinstance(tree, dict):
        return {k: _to_torch(v) for k, v in tree.items()}
    if isinstance(tree, list | tuple):
        return type(tree)(_to_torch(v) for v in tree)
    return tree


class Sb3Learner:
    """stable-baselines3's SAC (PyTorch), the reference learner."""

    backend = "sb3"

    def __init__(self, cfg: TrainConfig, env: gym.Env) -> None:
        from stable_baselines3 import SAC

        self.cfg = cfg
        self.algorithm = SAC(
            "MlpPolicy",
            env,
            **_sac_kwargs(cfg),
            target_update_interval=cfg.sac_target_update_interval,
            # SB3's defaults: ReLU, two critics, separate actor and critic networks.
            policy_kwargs={"net_arch": [cfg.sac_hidden_size, cfg.sac_hidden_size]},
        )
        self.algorithm.set_logger(_no_output_logger())
        self._bounds = _Bounds(env.action_space)
        self._snapshots = 0

    @property
    def replay_buffer(self) -> Any:
        return self.algorithm.replay_buffer

    @replay_buffer.setter
    def replay_buffer(self, buffer: Any) -> None:
        self.algorithm.replay_buffer = buffer

    @property
    def n_updates(self) -> int:
        return int(self.algorithm._n_updates)

    def train(self, gradient_steps: int) -> dict[str, float]:
        self.algorithm.train(gradient_steps, self.cfg.sac_batch_size)
        # SB3 logs each of these as the mean over the call's gradient steps.
        vals = self.algorithm.logger.name_to_value
        return {k: float(vals[f"train/{k}"]) for k in LOSS_KEYS}

    def predict(self, obs: Array, deterministic: bool) -> Array:
        a, _ = self.algorithm.predict(np.asarray(obs), deterministic=deterministic)
        return np.asarray(a, dtype=np.float64)

    def policy_snapshot(self) -> Callable[[Array], Array]:
        actor = copy.deepcopy(self.algorithm.actor)
        actor.eval()
        gen = torch.Generator().manual_seed(_snapshot_seed(self.cfg.seed, self._snapshots))
        self._snapshots += 1
        lock = threading.Lock()

        def act(obs: Array) -> Array:
            # SB3's squashed Gaussian, with noise from this snapshot's own generator.
            with torch.no_grad(), lock:
                mean, log_std, _ = actor.get_action_dist_params(
                    torch.as_tensor(obs, dtype=torch.float32)
                )
                noise = torch.randn(mean.shape, generator=gen)
                a = torch.tanh(mean + log_std.exp() * noise)
            return np.clip(a.numpy().astype(np.float64), -1.0, 1.0)

        return act

    def scale_action(self, a: Array) -> Array:
        return self._bounds.scale(a)

    def unscale_action(self, a: Array) -> Array:
        return self._bounds.unscale(a)

    def _entropy(self) -> tuple[torch.Tensor, torch.optim.Optimizer]:
        """SAC's log entropy coefficient and its optimizer, both set because the
        coefficient is learned (``ent_coef="auto_<alpha>"`` in ``_sac_kwargs``)."""
        sac = self.algorithm
        assert sac.log_ent_coef is not None and sac.ent_coef_optimizer is not None
        return sac.log_ent_coef, sac.ent_coef_optimizer

    def state_dict(self) -> dict[str, Any]:
        sac = self.algorithm
        log_ent_coef, ent_coef_optimizer = self._entropy()
        return {
            "backend": self.backend,
            # actor, critics and target critics
            "policy": _to_numpy(dict(sac.policy.state_dict())),
            "actor_optimizer": _to_numpy(sac.actor.optimizer.state_dict()),
            "critic_optimizer": _to_numpy(sac.critic.optimizer.state_dict()),
            "log_ent_coef": _to_numpy(log_ent_coef),
            "ent_coef_optimizer": _to_numpy(ent_coef_optimizer.state_dict()),
            "torch_rng": torch.get_rng_state().numpy().copy(),
            "n_updates": self.n_updates,
            "snapshots": self._snapshots,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        _check_backend(state, self.backend)
        sac = self.algorithm
        log_ent_coef, ent_coef_optimizer = self._entropy()
        sac.policy.load_state_dict(_to_torch(state["policy"]))  # in place: optimizers keep refs
        sac.actor.optimizer.load_state_dict(_to_torch(state["actor_optimizer"]))
        sac.critic.optimizer.load_state_dict(_to_torch(state["critic_optimizer"]))
        with torch.no_grad():
            log_ent_coef.copy_(torch.from_numpy(state["log_ent_coef"]))
        ent_coef_optimizer.load_state_dict(_to_torch(state["ent_coef_optimizer"]))
        torch.set_rng_state(torch.from_numpy(state["torch_rng"].copy()))
        sac._n_updates = int(state["n_updates"])
        self._snapshots = int(state["snapshots"])


def _check_backend(state: dict[str, Any], backend: str) -> None:
    if state.get("backend") != backend:
        raise ValueError(f"state is from learner {state.get('backend')!r}, not {backend!r}")


# ---- SBX ---------------------------------------------------------------------------------


@functools.cache
def _sbx_updates() -> Callable[..., Any]:
    """The jitted update loop (built on first use, so importing this module needs no jax).

    Per gradient step, SB3's order of effects: critic step with the target critics, actor
    and entropy-coefficient step, then the soft target update when the step's index *in
    this call* is a multiple of ``target_update_interval`` (SB3's ``gradient_step``
    counter, which restarts at every ``train`` call).
    """
    import jax
    import jax.numpy as jnp
    from sbx import SAC

    @functools.partial(jax.jit, static_argnames=("gradient_steps", "target_update_interval"))
    def updates(
        tau: float,
        target_entropy: float,
        gradient_steps: int,
        target_update_interval: int,
        batches: Any,
        qf_state: Any,
        actor_state: Any,
        ent_coef_state: Any,
        key: Any,
    ) -> tuple[Any, Any, Any, Any, Any]:
        def one(i: Any, carry: tuple[Any, ...]) -> tuple[Any, ...]:
            qf_state, actor_state, ent_coef_state, key, sums = carry
            b = jax.tree_util.tree_map(lambda x: x[i], batches)
            qf_state, (qf_loss, ent_coef), key = SAC.update_critic(
                actor_state,
                qf_state,
                ent_coef_state,
                b.observations,
                b.actions,
                b.next_observations,
                b.rewards,
                b.dones,
                b.discounts,
                key,
            )
            actor_state, qf_state, ent_coef_state, actor_loss, _, key = (
                SAC.update_actor_and_temperature(
                    actor_state, qf_state, ent_coef_state, b.observations, target_entropy, key
                )
            )
            if target_update_interval == 1:
                qf_state = SAC.soft_update(tau, qf_state)
            else:
                qf_state = jax.lax.cond(
                    i % target_update_interval == 0,
                    lambda q: SAC.soft_update(tau, q),
                    lambda q: q,
                    qf_state,
                )
            sums = sums + jnp.stack([qf_loss, actor_loss, ent_coef])
            return qf_state, actor_state, ent_coef_state, key, sums

        init = (qf_state, actor_state, ent_coef_state, key, jnp.zeros(3))
        qf_state, actor_state, ent_coef_state, key, sums = jax.lax.fori_loop(
            0, gradient_steps, one, init
        )
        return qf_state, actor_state, ent_coef_state, key, sums / gradient_steps

    return updates


@functools.cache
def _torch_init_networks() -> tuple[type, type]:
    """SBX's actor and twin critic with torch's ``nn.Linear`` initialization.

    Same layers as SBX's ``SquashedGaussianActor`` and ``VectorCritic`` (and SB3's
    networks); only the initial weights and biases differ from flax's defaults: both drawn
    from U(-1/sqrt(fan_in), 1/sqrt(fan_in)) as torch does, where flax draws LeCun-normal
    weights (3x the variance) and zero biases. Measured on sparse Reacher's random-action
    states (hidden 32, batch 64), flax's init starts the policy saturated (entropy -2.3
    against SB3's 1.1, so the entropy coefficient first rises instead of falling) and the
    critic loss over the first 10 updates 30x above SB3's; with this init both match.
    """
    import flax.linen as nn
    import jax
    import jax.numpy as jnp
    import tensorflow_probability.substrates.jax as tfp
    from sbx.common.distributions import TanhTransformedDistribution
    from sbx.common.policies import SquashedGaussianActor, VectorCritic

    def dense(features: int, fan_in: int) -> nn.Dense:
        bound = 1.0 / np.sqrt(fan_in)

        def init(key: Any, shape: Any, dtype: Any = jnp.float32) -> Any:
            return jax.random.uniform(key, shape, dtype, -bound, bound)

        return nn.Dense(features, kernel_init=init, bias_init=init)

    class TorchInitActor(SquashedGaussianActor):
        @nn.compact
        def __call__(self, x: Any) -> Any:
            x = x.reshape((x.shape[0], -1))
            for n_units in self.net_arch:
                x = self.activation_fn(dense(n_units, x.shape[-1])(x))
            mean = dense(self.action_dim, x.shape[-1])(x)
            log_std = dense(self.action_dim, x.shape[-1])(x)
            log_std = jnp.clip(log_std, self.log_std_min, self.log_std_max)
            return TanhTransformedDistribution(
                tfp.distributions.MultivariateNormalDiag(loc=mean, scale_diag=jnp.exp(log_std))
            )

    class TorchInitCritic(nn.Module):
        net_arch: Any
        activation_fn: Callable[[Any], Any] = nn.relu

        @nn.compact
        def __call__(self, x: Any, action: Any) -> Any:
            x = jnp.concatenate([x.reshape((x.shape[0], -1)), action], -1)
            for n_units in self.net_arch:
                x = self.activation_fn(dense(n_units, x.shape[-1])(x))
            return dense(1, x.shape[-1])(x)

    class TorchInitVectorCritic(VectorCritic):
        @nn.compact
        def __call__(self, obs: Any, action: Any) -> Any:
            # As SBX's VectorCritic: independent critics stacked on a leading axis.
            critics = nn.vmap(
                TorchInitCritic,
                variable_axes={"params": 0},
                split_rngs={"params": True, "dropout": True},
                in_axes=None,
                out_axes=0,
                axis_size=self.n_critics,
            )
            return critics(net_arch=self.net_arch, activation_fn=self.activation_fn)(obs, action)

    return TorchInitActor, TorchInitVectorCritic


def _hashable(x: Any) -> Any:
    return tuple(_hashable(v) for v in x) if isinstance(x, list | tuple) else x


@functools.cache
def _module(cls: type, fields: tuple[tuple[str, Any], ...]) -> Any:
    return cls(**dict(fields))


def _shared_apply(module: Any) -> Callable[..., Any]:
    """``module.apply`` of one module object shared by every equal module.

    A train state's ``apply_fn`` is static to ``jax.jit``: per-learner modules (unhashable,
    with list fields) would make every new learner in a process compile its updates anew.
    """
    fields = tuple(
        (f.name, _hashable(getattr(module, f.name)))
        for f in dataclasses.fields(module)
        if f.name not in ("parent", "name")
    )
    cls: type = type(module)
    apply: Callable[..., Any] = _module(cls, fields).apply
    return apply


@functools.cache
def _adam(learning_rate: float, injected: bool) -> Any:
    """The Adam transforms SBX builds (``inject_hyperparams`` for actor and critics, so
    their learning rate lives in the optimizer state), one object per setting."""
    import optax

    if injected:
        return optax.inject_hyperparams(optax.adam)(learning_rate=learning_rate)
    return optax.adam(learning_rate=learning_rate)


def _strong(tree: Any) -> Any:
    """``tree`` with every leaf a strongly typed JAX array of the dtype it has now."""
    import jax
    import jax.numpy as jnp

    return jax.tree_util.tree_map(lambda x: jnp.array(x, dtype=jnp.asarray(x).dtype), tree)


class SbxLearner:
    """SBX's SAC (JAX): SB3's algorithm and API with jitted updates.

    Same hyperparameters and networks as :class:`Sb3Learner`. Where SBX's defaults differ
    from SB3's and what this class does about it:

    * ``net_arch``: a list sets both actor and critics, as in SB3; ``n_critics=2`` and ReLU
      are SBX's defaults too, passed explicitly here; dropout and layer norm stay off.
    * initialization: flax's LeCun-normal weights and zero biases, where torch draws both
      uniformly in ±1/sqrt(fan_in). Replaced by torch's (:func:`_torch_init_networks`,
      through SBX's ``actor_class`` / ``vector_critic_class`` options), so both backends
      start from the same distribution of networks.
    * tanh log-density: TFP's exact bijector where SB3 adds 1e-6 inside the log; kept.
    * ``target_update_interval`` and per-step sampling: see :func:`_sbx_updates` and the
      module doc.
    * RNG: JAX keys instead of torch's global RNG, so the two backends never draw the
      same noise; buffer rows are the same given the same numpy state.
    """

    backend = "sbx"

    def __init__(self, cfg: TrainConfig, env: gym.Env) -> None:
        import flax.linen as nn
        from sbx import SAC

        actor_class, critic_class = _torch_init_networks()
        self.cfg = cfg
        self.algorithm = SAC(
            "MlpPolicy",
            env,
            **_sac_kwargs(cfg),
            policy_kwargs={
                "net_arch": [cfg.sac_hidden_size, cfg.sac_hidden_size],
                "n_critics": 2,
                "activation_fn": nn.relu,
                "actor_class": actor_class,
                "vector_critic_class": critic_class,
            },
        )
        self.algorithm.set_logger(_no_output_logger())
        self._bounds = _Bounds(env.action_space)
        self._snapshots = 0
        # The initial states hold weakly typed scalars (Python ints, jnp.log of a float)
        # that come back strongly typed from the first update: make them strong now, or
        # the update loop compiles twice. A state's apply_fn and tx are static to jit:
        # share them, or each new learner in a process compiles everything anew.
        sac, policy = self.algorithm, self.algorithm.policy
        policy.actor_state = _strong(policy.actor_state).replace(
            apply_fn=_shared_apply(policy.actor), tx=_adam(cfg.sac_lr, injected=True)
        )
        policy.qf_state = _strong(policy.qf_state).replace(
            apply_fn=_shared_apply(policy.qf), tx=_adam(cfg.sac_lr, injected=True)
        )
        sac.ent_coef_state = _strong(sac.ent_coef_state).replace(
            apply_fn=_shared_apply(sac.ent_coef), tx=_adam(cfg.sac_lr, injected=False)
        )

    @property
    def replay_buffer(self) -> Any:
        return self.algorithm.replay_buffer

    @replay_buffer.setter
    def replay_buffer(self, buffer: Any) -> None:
        self.algorithm.replay_buffer = buffer

    @property
    def n_updates(self) -> int:
        return int(self.algorithm._n_updates)

    def _batches(self, gradient_steps: int) -> Any:
        """``gradient_steps`` batches stacked on a leading axis, one ``sample`` each."""
        from sbx.common.type_aliases import ReplayBufferSamplesNp

        bs = self.cfg.sac_batch_size
        cols: dict[str, list[NDArray[np.float32]]] = {f: [] for f in ReplayBufferSamplesNp._fields}
        for _ in range(gradient_steps):
            s = self.replay_buffer.sample(bs, env=None)
            cols["observations"].append(s.observations.numpy())
            cols["actions"].append(s.actions.numpy())
            cols["next_observations"].append(s.next_observations.numpy())
            cols["dones"].append(s.dones.numpy().reshape(bs))
            cols["rewards"].append(s.rewards.numpy().reshape(bs))
            # n-step buffers give per-row discounts; the loop's one-step buffers give None.
            disc = s.discounts if s.discounts is not None else torch.full((bs,), self.cfg.sac_gamma)
            cols["discounts"].append(disc.numpy().reshape(bs))
        return ReplayBufferSamplesNp(**{k: np.stack(v).astype(np.float32) for k, v in cols.items()})

    def train(self, gradient_steps: int) -> dict[str, float]:
        sac, policy = self.algorithm, self.algorithm.policy
        # Learning rates stay at their initial values: cfg.sac_lr is a constant.
        qf, actor, ent, key, means = _sbx_updates()(
            sac.tau,
            sac.target_entropy,
            gradient_steps,
            self.cfg.sac_target_update_interval,
            self._batches(gradient_steps),
            policy.qf_state,
            policy.actor_state,
            sac.ent_coef_state,
            sac.key,
        )
        policy.qf_state, policy.actor_state, sac.ent_coef_state, sac.key = qf, actor, ent, key
        sac._n_updates += gradient_steps
        return dict(zip(LOSS_KEYS, np.asarray(means, dtype=np.float64).tolist(), strict=True))

    def predict(self, obs: Array, deterministic: bool) -> Array:
        a, _ = self.algorithm.predict(np.asarray(obs), deterministic=deterministic)
        return np.asarray(a, dtype=np.float64)

    def policy_snapshot(self) -> Callable[[Array], Array]:
        import jax
        from sbx.common.policies import BaseJaxPolicy

        # JAX arrays are immutable and train() swaps in new states, so holding on to the
        # current actor state is a frozen copy.
        actor_state = self.algorithm.policy.actor_state
        key = jax.random.PRNGKey(_snapshot_seed(self.cfg.seed, self._snapshots))
        self._snapshots += 1
        lock = threading.Lock()

        def act(obs: Array) -> Array:
            nonlocal key
            with lock:
                key, sub = jax.random.split(key)
                a = BaseJaxPolicy.sample_action(actor_state, np.asarray(obs, dtype=np.float32), sub)
            return np.clip(np.asarray(a, dtype=np.float64), -1.0, 1.0)

        return act

    def scale_action(self, a: Array) -> Array:
        return self._bounds.scale(a)

    def unscale_action(self, a: Array) -> Array:
        return self._bounds.unscale(a)

    def state_dict(self) -> dict[str, Any]:
        import jax
        from flax import serialization

        sac, policy = self.algorithm, self.algorithm.policy

        def tree(x: Any) -> Any:
            # params, target params, optimizer states (incl. the step counts)
            return jax.tree_util.tree_map(np.array, serialization.to_state_dict(x))

        return {
            "backend": self.backend,
            "actor_state": tree(policy.actor_state),
            "qf_state": tree(policy.qf_state),
            "ent_coef_state": tree(sac.ent_coef_state),
            "key": np.array(sac.key),  # update noise
            "policy_key": np.array(policy.key),  # predict()'s noise ...
            "policy_noise_key": np.array(policy.noise_key),  # ... and its current subkey
            "n_updates": self.n_updates,
            "snapshots": self._snapshots,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        import jax
        import jax.numpy as jnp
        from flax import serialization

        _check_backend(state, self.backend)
        sac, policy = self.algorithm, self.algorithm.policy

        def restore(target: Any, saved: Any) -> Any:
            # Each leaf back in the dtype it has now (numpy would widen int32 counts).
            like = serialization.to_state_dict(target)
            leaves = jax.tree_util.tree_map(
                lambda t, x: jnp.asarray(x, dtype=jnp.asarray(t).dtype), like, saved
            )
            return serialization.from_state_dict(target, leaves)

        policy.actor_state = restore(policy.actor_state, state["actor_state"])
        policy.qf_state = restore(policy.qf_state, state["qf_state"])
        sac.ent_coef_state = restore(sac.ent_coef_state, state["ent_coef_state"])
        sac.key = jnp.asarray(state["key"])
        policy.key = jnp.asarray(state["policy_key"])
        policy.noise_key = jnp.asarray(state["policy_noise_key"])
        sac._n_updates = int(state["n_updates"])
        self._snapshots = int(state["snapshots"])
