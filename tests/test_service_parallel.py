"""Eight workers in parallel, each with its own model, for a bounded time: every query gets
its own reply (right model, version, shape and data-dependent content), none is lost."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import numpy as np
from hotgp import Client
from hotgp.server import Hotgpd
from service_helpers import SMALL_CONFIG, FloatArray, synthetic

WORKERS = 8
DURATION_S = 20.0
REWARD_GAP = 10.0
"""Worker i's rewards are centred on REWARD_GAP * i, so a reply from another worker's model
is told apart by its rewards alone; the dims differ too."""


@dataclass
class Worker:
    index: int
    state_dim: int
    action_dim: int
    model: str = ""
    count: int = 0
    """Transitions acknowledged for this worker's model."""
    ops: dict[str, int] = field(default_factory=lambda: {"rollout": 0, "push": 0, "status": 0})
    failures: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.model = f"worker{self.index}"


def setup_model(client: Client, w: Worker) -> tuple[int, int, FloatArray, FloatArray, FloatArray]:
    """Create, push, fit; returns (version, count, probe states, probe actions, expected
    next states of the mean rule on the probes)."""
    client.create(w.state_dim, w.action_dim, config=SMALL_CONFIG)
    data = synthetic(
        300, w.state_dim, w.action_dim, seed=w.index, reward_offset=REWARD_GAP * w.index
    )
    client.push_transitions(*data)
    version = client.fit().version
    s, a, _, _ = synthetic(40, w.state_dim, w.action_dim, seed=100 + w.index)
    expected = client.rollout(s, a, "mean").next_states
    return version, 300, s, a, expected


def run_worker(server: Hotgpd, w: Worker, start: threading.Barrier, deadline_box: list) -> None:
    rng = np.random.default_rng(w.index)
    try:
        with server.client(w.model, timeout=20.0, fit_timeout=120.0) as client:
            version, w.count, probe_s, probe_a, expected = setup_model(client, w)
            start.wait(120.0)
            deadline = deadline_box[0]
            while time.monotonic() < deadline:
                op = rng.choice(["rollout", "rollout", "rollout", "push", "status"])
                if op == "rollout":
                    rows = rng.choice(len(probe_s), size=int(rng.integers(1, 40)), replace=False)
                    out = client.rollout(probe_s[rows], probe_a[rows], "mean")
                    ok = (
                        out.version == version
                        and out.next_states.shape == (len(rows), w.state_dim)
                        and np.allclose(out.next_states, expected[rows], rtol=1e-9, atol=1e-12)
                        and np.all(np.abs(out.rewards - REWARD_GAP * w.index) < REWARD_GAP / 2)
                    )
                    if not ok:
                        w.failures.append(
                            f"rollout mismatch: version {out.version}, shape "
                            f"{out.next_states.shape}, rewards {out.rewards[:3]}"
                        )
                elif op == "push":
                    n = int(rng.integers(1, 30))
                    batch = synthetic(
                        n,
                        w.state_dim,
                        w.action_dim,
                        seed=int(rng.integers(1 << 30)),
                        reward_offset=REWARD_GAP * w.index,
                    )
                    ack = client.push_transitions(*batch)
                    w.count += n
                    if (ack.accepted, ack.num_transitions, ack.version) != (n, w.count, version):
                        w.failures.append(f"push mismatch: {ack} (expected {n}, {w.count})")
                else:
                    st = client.status()
                    if (st.model, st.state_dim, st.action_dim, st.num_transitions, st.version) != (
                        w.model,
                        w.state_dim,
                        w.action_dim,
                        w.count,
                        version,
                    ):
                        w.failures.append(f"status mismatch: {st.model} {st.num_transitions}")
                w.ops[str(op)] += 1
    except BaseException as exc:  # noqa: BLE001 (reported by the test)
        w.failures.append(f"{type(exc).__name__}: {exc}")
        start.abort()


def test_eight_workers_each_get_their_own_replies(hotgpd: Hotgpd) -> None:
    workers = [Worker(i, 2 + i % 3, 1 + i % 2) for i in range(WORKERS)]
    deadline_box = [0.0]

    def set_deadline() -> None:
        deadline_box[0] = time.monotonic() + DURATION_S

    start = threading.Barrier(WORKERS, action=set_deadline)
    threads = [
        threading.Thread(target=run_worker, args=(hotgpd, w, start, deadline_box), daemon=True)
        for w in workers
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join(DURATION_S + 180.0)
    assert not any(t.is_alive() for t in threads), "a worker hung (a lost reply?)"
    problems = {w.model: w.failures[:3] for w in workers if w.failures}
    assert not problems, problems
    for w in workers:
        assert sum(w.ops.values()) >= 20, f"{w.model} did only {w.ops} in {DURATION_S} s"
        assert all(n > 0 for n in w.ops.values()), w.ops
    # Nothing crossed over: each model holds exactly its own worker's pushes.
    for w in workers:
        with hotgpd.client(w.model) as client:
            st = client.status()
        assert (st.num_transitions, st.state_dim, st.action_dim) == (
            w.count,
            w.state_dim,
            w.action_dim,
        ), w.model
