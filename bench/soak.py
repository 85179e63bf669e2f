"""Load and soak of one hotgpd (issue 19, item 5).

    .venv/bin/python bench/soak.py [--seconds 600] [--workers 16] [--window 30]
                                   [--out-dir runs/soak] [--hotgpd PATH]

Starts hotgpd on a free loopback port with a fresh data dir, runs ``--workers`` worker
processes (``hotgp.Client``) mixing creates, pushes, fits, rollouts, status and deletes of
their own models for ``--seconds`` (``hotgp_bench.soak``: what each reply is checked
against), samples the server's VmRSS every second, and writes to ``--out-dir``:

* ``soak.csv``: per window of ``--window`` s and op, requests, p50 and p99 latency (ms)
  and the server's VmRSS at the window's end;
* ``soak.png``: the same as a plot (latency per op above, RSS below);
* ``summary.json``: requests, p50 and p99 per op over the run, RSS at the start, middle
  and end, and every violation (a lost, crossed or wrong reply).

Prints the summary and exits 1 if there was any violation.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

from hotgp.server import Hotgpd

from hotgp_bench import soak


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--seconds", type=float, default=600.0)
    ap.add_argument("--workers", type=int, default=16)
    ap.add_argument("--window", type=float, default=30.0, help="seconds per window")
    ap.add_argument("--out-dir", type=Path, default=Path("runs/soak"))
    ap.add_argument("--hotgpd", default=None, help="binary (default: $HOTGPD, target/release)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    args.out_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="hotgpd-soak-") as tmp:
        server = Hotgpd(args.hotgpd, data_dir=Path(tmp) / "data", log="warn")
        with server:
            assert server.pid is not None
            started = time.time()
            result = soak.run_soak(
                server.endpoint, server.pid, args.seconds, workers=args.workers, seed=args.seed
            )
            alive = server.running()
            log_tail = server.log_tail()
    rows = soak.windows(result, args.window)
    soak.write_csv(args.out_dir / "soak.csv", rows)
    soak.plot(args.out_dir / "soak.png", result, rows)
    summary = soak.summarize(result)
    summary.update(
        started_unix=started,
        window_s=args.window,
        server_alive_at_end=alive,
        machine=f"{platform.node()} {platform.processor() or platform.machine()}",
        binary=str(server.binary),
    )
    (args.out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(
        f"{summary['workers']} workers, {summary['seconds']:.0f} s, {summary['requests']} requests"
    )
    print(f"{'op':8} {'requests':>9} {'p50 ms':>9} {'p99 ms':>9}")
    for op, v in summary["ops"].items():
        print(f"{op:8} {v['requests']:9d} {v['p50_ms']:9.1f} {v['p99_ms']:9.1f}")
    print(f"expected error replies: {summary['expected_error_replies']}")
    r = summary["rss"]
    print(
        f"hotgpd VmRSS: start {r['start_mib']:.1f} MiB, middle {r['middle_mib']:.1f}, "
        f"end {r['end_mib']:.1f}, max {r['max_mib']:.1f}"
    )
    print(f"wrote {args.out_dir}/soak.csv, soak.png, summary.json")
    if summary["violations"] or not alive:
        print(f"{len(summary['violations'])} violations:", file=sys.stderr)
        for v in summary["violations"][:50]:
            print(f"  {v}", file=sys.stderr)
        if not alive:
            print(f"hotgpd died:\n{log_tail}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
