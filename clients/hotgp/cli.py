"""``hotgp``: train one run, compare methods × seeds, or run the short demo.

    hotgp train --task sparse-reacher --method hot-gp --steps 20000 --seed 0
    hotgp compare --task sparse-reacher --methods hot-gp sac --seeds 0 1 2 --steps 5000
    hotgp demo
    hotgp models list --endpoint tcp/127.0.0.1:7447
    hotgp models delete NAME [NAME ...]      # or: --older-than 7d

Without ``--endpoint`` (or ``--zenoh-config``) the command starts its own hotgpd on a free
loopback port with its data directory inside the run directory, and stops it at the end,
also on Ctrl-C. Any config field can be set with ``--set key=value`` (see
``hotgp.config.TrainConfig``).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
import re
import subprocess
import sys
import time
import typing
import uuid
from collections.abc import Iterator, Sequence
from contextlib import contextmanager, nullcontext
from pathlib import Path
from typing import Any

from hotgp.config import METHODS, TASK_HYPERPARAMS, TrainConfig, resolve
from hotgp.errors import HotGpError
from hotgp.study import add_study_parser

DEMO: dict[str, Any] = {
    # The main study's task and HOT-GP's defaults (5000 exploration steps, G = 20, 100k
    # rollouts per refit every 250 steps), cut to 5000 real steps: ~8 min on 2 quiet cores
    # with SBX, and far enough that the curve rises above the untrained policy on every
    # seed tried (measured: see README).
    "task": "sparse-reacher-c0.1",
    "method": "hot-gp",
    "overrides": {
        "total_steps": 5000,
        "eval_interval_steps": 500,
    },
}


class CliError(Exception):
    """A user mistake: printed without a traceback, exit status 2."""


def _field_types() -> dict[str, Any]:
    return typing.get_type_hints(TrainConfig)


def parse_sets(items: Sequence[str]) -> dict[str, Any]:
    """``key=value`` pairs typed by the ``TrainConfig`` field they set."""
    types = _field_types()
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise CliError(f"--set expects key=value, got {item!r}")
        key, raw = item.split("=", 1)
        key = key.strip().replace("-", "_")
        if key not in types:
            raise CliError(f"unknown config key {key!r}; valid keys: {sorted(types)}")
        out[key] = _coerce(raw.strip(), types[key], key)
    return out


def parse_model_sets(items: Sequence[str]) -> dict[str, Any]:
    """``a.b=value`` pairs as a nested dict merged into the server's ``ModelConfig`` JSON.

    Values are JSON where they parse as JSON (``0.5``, ``true``, ``null``) and strings
    otherwise (``residual_scaling=none``). Key names are checked by the server, which
    rejects unknown fields with a message naming them.
    """
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        path = [part.strip() for part in key.split(".")]
        if not sep or not all(path):
            raise CliError(f"--model-set expects key.sub=value, got {item!r}")
        try:
            value: Any = json.loads(raw)
        except json.JSONDecodeError:
            value = raw.strip()
        node = out
        for part in path[:-1]:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise CliError(f"--model-set {item!r}: {part!r} was already set to a value")
            node = child
        if isinstance(node.get(path[-1]), dict):
            raise CliError(f"--model-set {item!r}: {path[-1]!r} was already set as a section")
        node[path[-1]] = value
    return out


def _coerce(raw: str, tp: Any, key: str) -> Any:
    if typing.get_origin(tp) is typing.Literal:
        if raw in typing.get_args(tp):
            return raw
        raise CliError(f"--set {key}={raw!r}: choose one of {list(typing.get_args(tp))}")
    args = typing.get_args(tp)
    if raw.lower() in ("none", "null") and type(None) in args:
        return None
    base = [a for a in args if a is not type(None)] or [tp]
    for candidate in base:
        if typing.get_origin(candidate) is typing.Literal:
            if raw in typing.get_args(candidate):
                return raw
            continue
        try:
            if candidate is bool:
                if raw.lower() in ("1", "true", "yes", "on"):
                    return True
                if raw.lower() in ("0", "false", "no", "off"):
                    return False
                continue
            if candidate is int:
                return int(raw.replace("_", ""))
            if candidate is float:
                return float(raw)
            if candidate is str:
                return raw
        except ValueError:
            continue
    raise CliError(f"--set {key}={raw!r}: not a valid {tp}")


def _config(
    task: str | None, method: str | None, steps: int | None, seed: int, sets: dict[str, Any]
) -> TrainConfig:
    if task is None or method is None:
        raise CliError("--task and --method are needed (or --resume RUN_DIR)")
    overrides = dict(sets)
    for key in ("task", "method"):
        if key in overrides:
            raise CliError(f"--set {key}=...: give it as --{key}")
    # --set seed=N wins over --seed (the demo has only --set).
    seed = int(overrides.pop("seed", seed))
    if steps is not None:
        overrides["total_steps"] = steps
    try:
        return resolve(task, method, seed=seed, **overrides)
    except ValueError as exc:
        raise CliError(str(exc)) from exc


def _model_name(cfg: TrainConfig) -> str:
    name = f"{cfg.task}.{cfg.method}.s{cfg.seed}.{uuid.uuid4().hex[:8]}"
    return re.sub(r"[^A-Za-z0-9_.-]", "_", name)


@contextmanager
def _server(
    args: argparse.Namespace, run_dir: Path, needed: bool = True
) -> Iterator[tuple[str | None, str | None]]:
    """(endpoint, zenoh_config) of the server to use, starting one if none was given."""
    if args.endpoint or args.zenoh_config or not needed:
        yield args.endpoint, args.zenoh_config
        return
    from hotgp.server import Hotgpd

    with Hotgpd(args.hotgpd, data_dir=run_dir / "hotgpd-data") as server:
        print(f"hotgpd started on {server.endpoint} (data: {server.data_dir})", file=sys.stderr)
        yield server.endpoint, None


def _client(cfg: TrainConfig, endpoint: str | None, zenoh_config: str | None, name: str) -> Any:
    if cfg.model_kind is None:
        return nullcontext(None)
    from hotgp.client import DEFAULT_ENDPOINT, Client

    return Client(
        name,
        endpoint=endpoint or DEFAULT_ENDPOINT,
        zenoh_config=zenoh_config,
        timeout=120.0,
    )


def _resumed_config(run_dir: Path) -> tuple[TrainConfig, dict[str, Any], str | None]:
    """The config, model overrides and model name recorded in ``run_dir/config.json``."""
    path = run_dir / "config.json"
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError as exc:
        raise CliError(f"--resume {run_dir}: no run there ({path} is missing)") from exc
    train = dict(doc["train"])
    task, method = train.pop("task"), train.pop("method")
    try:
        cfg = resolve(task, method, **train)
    except ValueError as exc:
        raise CliError(f"--resume {run_dir}: its config no longer resolves: {exc}") from exc
    overrides = doc.get("options", {}).get("model_overrides", {})
    return cfg, overrides, doc.get("model_name")


def cmd_train(args: argparse.Namespace) -> int:
    from hotgp.train import CheckpointError, RunOptions, has_checkpoint, train

    resume_dir = args.resume if isinstance(args.resume, str) else None
    if resume_dir is not None:
        if args.run_dir and Path(args.run_dir) != Path(resume_dir):
            raise CliError("--resume RUN_DIR and --run-dir name different directories")
        run_dir = Path(resume_dir)
        cfg, model_overrides, recorded_name = _resumed_config(run_dir)
    else:
        cfg = _config(args.task, args.method, args.steps, args.seed, parse_sets(args.set))
        model_overrides = parse_model_sets(args.model_set)
        run_dir = Path(
            args.run_dir
            or f"runs/{cfg.task}/{cfg.method}/seed{cfg.seed}-{time.strftime('%Y%m%d-%H%M%S')}"
        )
        recorded_name = None
        if args.resume and (run_dir / "config.json").exists():
            recorded_name = json.loads((run_dir / "config.json").read_text()).get("model_name")
    if args.resume and (run_dir / "summary.json").exists():
        print(f"{run_dir}: finished already (summary.json), nothing to resume")
        return 0
    resume = bool(args.resume) and has_checkpoint(run_dir)
    if resume_dir is not None and not (run_dir / "checkpoint").exists():
        print(f"{run_dir}: no checkpoint yet, starting the run again", file=sys.stderr)
    name = args.model_name or recorded_name or _model_name(cfg)
    if re.search(r"[^A-Za-z0-9_.-]", name):
        raise CliError(f"--model-name {name!r}: use letters, digits, '_', '.' and '-' only")
    opts = RunOptions(
        run_dir=run_dir,
        async_model=not args.sync_model,
        torch_threads=args.torch_threads,
        progress=not args.no_progress,
        model_overrides=model_overrides,
        checkpoint_every=args.checkpoint_every,
        delete_model_at_end=args.delete_model_at_end,
    )
    needed = cfg.model_kind is not None
    with (
        _server(args, run_dir, needed) as (endpoint, zconf),
        _client(cfg, endpoint, zconf, name) as client,
    ):
        if resume:
            print(f"resuming {run_dir} from its checkpoint", file=sys.stderr)
        try:
            result = train(cfg, opts, client, resume=resume)
        except CheckpointError as exc:
            raise CliError(f"{run_dir}: {exc}") from exc
    # ± 1.96 standard errors over the evaluation episodes: a 95% interval of each mean.
    print(
        f"{cfg.method} on {cfg.task}, seed {cfg.seed}: return {result.initial_return:.3f} "
        f"± {1.96 * result.initial_return_se:.3f} at step 0, final {result.final_return:.3f} "
        f"± {1.96 * result.final_return_se:.3f} (best {result.best_return:.3f}, "
        f"success {result.final_success:.0%}) after "
        f"{result.real_steps} steps in {result.wall_seconds:.0f} s "
        f"({1e3 * result.seconds_per_real_step:.1f} ms/step), model v{result.model_version}; "
        f"plot: {run_dir / 'learning_curve.png'}"
    )
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    args.task, args.method = DEMO["task"], DEMO["method"]
    args.resume, args.model_name, args.checkpoint_every = False, None, None
    args.delete_model_at_end = False
    args.set = [f"{k}={v}" for k, v in DEMO["overrides"].items()] + list(args.set)
    args.steps = None
    args.run_dir = args.run_dir or "runs/demo"
    return cmd_train(args)


def cmd_compare(args: argparse.Namespace) -> int:
    from hotgp.plots import plot_compare

    sets = parse_sets(args.set)
    # Fail before starting anything.
    cfgs = [_config(args.task, method, args.steps, 0, sets) for method in args.methods]
    parse_model_sets(args.model_set)
    needed = any(c.model_kind is not None for c in cfgs)
    base = Path(args.run_dir or f"runs/compare/{args.task}-{time.strftime('%Y%m%d-%H%M%S')}")
    base.mkdir(parents=True, exist_ok=True)
    jobs = [(m, s) for m in args.methods for s in args.seeds]
    with _server(args, base, needed) as (endpoint, zconf):
        procs: dict[tuple[str, int], subprocess.Popen[bytes]] = {}
        queue = list(jobs)
        from tqdm.auto import tqdm

        bar = tqdm(total=len(jobs), desc=f"compare {args.task}", unit="run")
        failed: list[str] = []
        try:
            while queue or procs:
                while queue and len(procs) < args.jobs:
                    method, seed = queue.pop(0)
                    cmd = [
                        sys.executable,
                        "-m",
                        "hotgp",
                        "train",
                        "--task",
                        args.task,
                        "--method",
                        method,
                        "--seed",
                        str(seed),
                        "--no-progress",
                        "--run-dir",
                        str(base / method / f"seed{seed}"),
                        "--torch-threads",
                        str(args.torch_threads),
                    ]
                    if args.steps is not None:
                        cmd += ["--steps", str(args.steps)]
                    if endpoint:
                        cmd += ["--endpoint", endpoint]
                    if zconf:
                        cmd += ["--zenoh-config", zconf]
                    for item in args.set:
                        cmd += ["--set", item]
                    for item in args.model_set:
                        cmd += ["--model-set", item]
                    log = (base / f"{method}-seed{seed}.log").open("wb")
                    procs[(method, seed)] = subprocess.Popen(
                        cmd, stdout=log, stderr=subprocess.STDOUT
                    )
                for key, proc in list(procs.items()):
                    if proc.poll() is not None:
                        del procs[key]
                        bar.update(1)
                        if proc.returncode != 0:
                            failed.append(f"{key[0]} seed {key[1]} (exit {proc.returncode})")
                time.sleep(0.5)
        finally:
            for proc in procs.values():
                proc.terminate()
            bar.close()
    curves: dict[str, list[list[dict[str, Any]]]] = {}
    missing: list[str] = []
    for method, seed in jobs:
        run = base / method / f"seed{seed}"
        if not (run / "summary.json").exists():
            missing.append(f"{method} seed {seed}")
        path = run / "metrics.csv"
        if path.exists():
            with path.open() as f:
                rows = [
                    {"step": int(r["step"]), "eval/return": float(r["eval/return"])}
                    for r in csv.DictReader(f)
                ]
            curves.setdefault(method, []).append(rows)
    summary = plot_compare(curves, base / "learning_curves.png", f"{args.task}: methods × seeds")
    (base / "summary.json").write_text(
        json.dumps({"methods": summary, "unfinished": missing}, indent=2)
    )
    for method, s in summary.items():
        print(
            f"{method:22s} return at step {s['final_step']}: {s['final_mean']:.3f} ± "
            f"{s['final_ci95']:.3f} (95% CI, {s['final_seeds']} of {s['seeds']} seeds)"
        )
    print(f"plot: {base / 'learning_curves.png'}")
    if missing:
        print("unfinished runs: " + ", ".join(missing), file=sys.stderr)
    if failed:
        print("failed runs: " + ", ".join(failed) + f" (logs in {base})", file=sys.stderr)
        return 1
    return 0


DURATION = re.compile(r"^\s*(\d+(?:\.\d+)?)\s*([smhdw])\s*$")
DURATION_UNITS = {"s": 1.0, "m": 60.0, "h": 3600.0, "d": 86400.0, "w": 7 * 86400.0}


def parse_duration(text: str) -> float:
    """Seconds in ``30s``, ``15m``, ``12h``, ``7d`` or ``2w``; CliError otherwise."""
    match = DURATION.match(text)
    if not match:
        raise CliError(f"expected a duration like 30s, 15m, 12h, 7d or 2w, got {text!r}")
    return float(match.group(1)) * DURATION_UNITS[match.group(2)]


def _human_bytes(n: int) -> str:
    size = float(n)
    for unit in ("B", "KiB", "MiB", "GiB"):
        if size < 1024 or unit == "GiB":
            return f"{size:.0f} {unit}" if unit == "B" else f"{size:.1f} {unit}"
        size /= 1024
    return f"{n} B"


def _age(seconds: float) -> str:
    for unit, size in (("d", 86400), ("h", 3600), ("m", 60)):
        if seconds >= size:
            return f"{seconds / size:.1f}{unit}"
    return f"{seconds:.0f}s"


def _models_client(args: argparse.Namespace) -> Any:
    from hotgp.client import DEFAULT_ENDPOINT, Client

    return Client(
        "_models",
        endpoint=args.endpoint or DEFAULT_ENDPOINT,
        zenoh_config=args.zenoh_config,
        key_prefix=args.key_prefix,
        timeout=args.timeout,
    )


def cmd_models_list(args: argparse.Namespace) -> int:
    with _models_client(args) as client:
        models = client.list_models()
    if args.json:
        print(json.dumps([dataclasses.asdict(m) for m in models], indent=2))
        return 0
    now = time.time()
    print(
        f"{'model':40s} {'dims':>7s} {'transitions':>11s} {'version':>7s} {'last used':>9s} "
        f"{'bytes':>10s} loaded"
    )
    for m in models:
        print(
            f"{m.model:40s} {m.state_dim:>3d}x{m.action_dim:<3d} {m.num_transitions:>11d} "
            f"{m.version:>7d} {_age(max(0.0, now - m.last_used)):>9s} "
            f"{_human_bytes(m.bytes):>10s} {'yes' if m.loaded else 'no'}"
        )
    print(f"{len(models)} models, {_human_bytes(sum(m.bytes for m in models))}")
    for m in models:
        if m.recovery:
            print(f"{m.model}: restored with damage: {m.recovery}")
    return 0


def cmd_models_delete(args: argparse.Namespace) -> int:
    if bool(args.names) == (args.older_than is not None):
        raise CliError("give model names or --older-than, not both (and not neither)")
    from hotgp.client import Client

    with _models_client(args) as client:
        if args.older_than is not None:
            cutoff = time.time() - parse_duration(args.older_than)
            names = [m.model for m in client.list_models() if m.last_used < cutoff]
        else:
            names = list(args.names)
        failed = 0
        for name in names:
            if args.dry_run:
                print(f"would delete {name}")
                continue
            with Client(
                name,
                endpoint=client.endpoint,
                zenoh_config=args.zenoh_config,
                key_prefix=args.key_prefix,
                timeout=args.timeout,
            ) as model:
                try:
                    removed = model.delete()
                except HotGpError as exc:
                    print(f"hotgp: cannot delete {name}: {exc}", file=sys.stderr)
                    failed += 1
                    continue
            print(f"deleted {name} ({removed} transitions)")
    if not names:
        print("no model matched")
    return 1 if failed else 0


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--endpoint", help="hotgpd's Zenoh locator (default: start one here)")
    p.add_argument("--zenoh-config", help="Zenoh config file for the client (router setups)")
    p.add_argument("--hotgpd", help="hotgpd binary to start (default: $HOTGPD or target/release)")
    p.add_argument("--run-dir", help="output directory of the run")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config field (repeatable)",
    )
    p.add_argument(
        "--model-set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a server ModelConfig field, dotted for nested ones, e.g. "
        "mlp.nll_beta=0 or gp.noise_rank=2 (repeatable; JSON values)",
    )
    p.add_argument("--torch-threads", type=int, default=1)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hotgp", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    tasks_help = ", ".join(sorted(TASK_HYPERPARAMS))
    methods_help = ", ".join(sorted(METHODS))

    p = sub.add_parser("train", help="train one method on one task")
    p.add_argument("--task", help=tasks_help)
    p.add_argument("--method", help=methods_help)
    p.add_argument(
        "--resume",
        nargs="?",
        const=True,
        default=False,
        metavar="RUN_DIR",
        help="continue RUN_DIR's run from its checkpoint (config from its config.json); "
        "without a value: resume --run-dir if it holds a checkpoint, exit 0 if it finished, "
        "else start it",
    )
    p.add_argument(
        "--model-name",
        help="the server model's name (default: task.method.seed.random; a resumed run "
        "reuses its recorded name)",
    )
    p.add_argument(
        "--checkpoint-every",
        type=int,
        help="real steps between checkpoints of model-free runs (model-based runs "
        "checkpoint at every refit); 0 turns checkpoints off",
    )
    p.add_argument(
        "--delete-model-at-end",
        action="store_true",
        help="delete the server's model when the run finished",
    )
    p.add_argument("--steps", type=int, help="real steps after the initial exploration")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--sync-model",
        action="store_true",
        help="wait for each refit (the reference's order) instead of overlapping it",
    )
    p.add_argument("--no-progress", action="store_true")
    _common(p)
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("compare", help="methods × seeds in parallel, one shared hotgpd")
    p.add_argument("--task", required=True, help=tasks_help)
    p.add_argument("--methods", nargs="+", required=True, help=methods_help)
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--steps", type=int)
    p.add_argument(
        "--jobs", type=int, default=max(1, (os.cpu_count() or 2) // 2), help="runs at a time"
    )
    _common(p)
    p.set_defaults(func=cmd_compare)
    add_study_parser(sub)

    p = sub.add_parser("demo", help="the README's main job: short HOT-GP run on sparse Reacher")
    p.add_argument("--sync-model", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    _common(p)
    p.set_defaults(func=cmd_demo, seed=0)

    p = sub.add_parser("list", help="tasks, methods and config keys")
    p.set_defaults(func=cmd_list)

    models = sub.add_parser("models", help="list or delete the models a hotgpd stores")
    msub = models.add_subparsers(dest="models_command", required=True)

    def server_args(q: argparse.ArgumentParser) -> None:
        q.add_argument("--endpoint", help="hotgpd's Zenoh locator (default tcp/127.0.0.1:7447)")
        q.add_argument("--zenoh-config", help="Zenoh config file for the client")
        q.add_argument("--key-prefix", default="hotgp", help="the server's key prefix")
        q.add_argument("--timeout", type=float, default=30.0, help="seconds per request")

    q = msub.add_parser("list", help="every stored model: dims, transitions, version, last use")
    server_args(q)
    q.add_argument("--json", action="store_true", help="print JSON instead of a table")
    q.set_defaults(func=cmd_models_list)
    q = msub.add_parser("delete", help="delete models (durably: data and snapshot)")
    server_args(q)
    q.add_argument("names", nargs="*", metavar="NAME", help="models to delete")
    q.add_argument(
        "--older-than",
        metavar="AGE",
        help="delete every model not used for AGE (30s, 15m, 12h, 7d, 2w)",
    )
    q.add_argument("--dry-run", action="store_true", help="only print what would be deleted")
    q.set_defaults(func=cmd_models_delete)
    return parser


def cmd_list(args: argparse.Namespace) -> int:
    print("tasks:   " + ", ".join(sorted(TASK_HYPERPARAMS)))
    print("methods: " + ", ".join(sorted(METHODS)))
    print("config:  " + ", ".join(f.name for f in dataclasses.fields(TrainConfig)))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except CliError as exc:
        print(f"hotgp: error: {exc}", file=sys.stderr)
        return 2
    except HotGpError as exc:
        # The server's typed error says what was wrong; a traceback would only bury it.
        print(f"hotgp: hotgpd error: {exc}", file=sys.stderr)
        return 2 if exc.code == "INVALID_ARGUMENT" else 1
    except KeyboardInterrupt:
        print("hotgp: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
