"""A one-minute soak (issue 19, item 5; the ten-minute one is ``make bench-soak``): 16
worker processes mix creates, pushes, fits, rollouts, status and deletes of their own
models against one hotgpd, and every reply must match its request (``hotgp_bench.soak``
lists the checks): no lost, duplicated or crossed reply, no unexpected error, and the
server still alive and answering at the end. Latencies and RSS are recorded, never
asserted (speed and memory claims come from the benchmark)."""

from __future__ import annotations

from collections.abc import Callable

from hotgp.server import Hotgpd
from hotgp_bench import soak

SECONDS = 60.0
WORKERS = 16


def test_sixteen_workers_for_a_minute_get_every_reply_right(
    hotgpd_factory: Callable[..., Hotgpd],
) -> None:
    server = hotgpd_factory(log="warn")
    assert server.pid is not None
    result = soak.run_soak(server.endpoint, server.pid, SECONDS, workers=WORKERS, seed=1)
    summary = soak.summarize(result)
    assert not result.violations, (
        f"{len(result.violations)} replies did not match their request:\n"
        + "\n".join(result.violations[:30])
        + f"\nserver log:\n{server.log_tail()}"
    )
    assert len(result.results) == WORKERS, "every worker reports back"
    # The mix ran: every op was served, many times, by every worker.
    for op in soak.OPS:
        assert summary["ops"].get(op, {}).get("requests", 0) >= 5, (op, summary["ops"])
    for r in result.results:
        ops = {o for _, o, _ in r.samples}
        assert {"push", "fit", "rollout", "status"} <= ops, (r.index, ops)
    # Requests the workers made to get an error got that error (NOT_FITTED, UNKNOWN_MODEL).
    assert sum(summary["expected_error_replies"].values()) > 0
    assert result.rss and all(v > 0 for _, v in result.rss), "RSS was sampled"
    assert server.running(), f"hotgpd died:\n{server.log_tail()}"
    # Still answering, and holding exactly what the workers left: each model with the
    # rows its worker pushed since its last create and the version of its last fit.
    with server.client("soak-w00-m0") as client:
        listed = {m.model: (m.num_transitions, m.version) for m in client.list_models()}
    expected = {
        name: final for r in result.results for name, final in r.final.items() if final is not None
    }
    assert listed == expected
