"""``hotgp study``: spec validation, commands for schedulers, failures, the report, and a
smoke study against the real CLI and a real hotgpd that is killed and resumed."""

from __future__ import annotations

import csv
import itertools
import json
import os
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hotgp.study import Launch, Places, SpecError, load_study, run_study

REPO_ROOT = Path(__file__).resolve().parent.parent
SMOKE = REPO_ROOT / "studies" / "smoke.toml"


def _cli(*args: str, timeout: float = 60, **kwargs: Any) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "hotgp", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
        **kwargs,
    )


def _dirs(tmp_path: Path) -> list[str]:
    """Everything the study writes goes below tmp_path, never into the repository."""
    return [
        "--study-dir",
        str(tmp_path / "study"),
        "--results-dir",
        str(tmp_path / "results"),
        "--report-dir",
        str(tmp_path / "report"),
    ]


def _spec(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "spec.toml"
    path.write_text(text)
    return path


# ---- the spec --------------------------------------------------------------------------


def test_every_shipped_spec_validates() -> None:
    specs = sorted((REPO_ROOT / "studies").glob("*.toml"))
    assert {p.stem for p in specs} >= {
        "smoke",
        "sparse-reacher-main",
        "sparse-reacher-ablations",
        "runtime",
        "pusher-dense",
    }
    for path in specs:
        study = load_study(path)
        assert study.runs, path
    main = load_study(REPO_ROOT / "studies" / "sparse-reacher-main.toml")
    assert len(main.runs) == 8 * 5
    assert {r.label for r in main.runs} == {
        "hot-gp",
        "mbpo",
        "optimistic-mbpo",
        "sample",
        "mean",
        "sac",
        "mbpo-bnll",
        "optimistic-mbpo-bnll",
    }
    # The β-NLL arms change only the ensemble's loss.
    bnll = [r for r in main.runs if r.variant == "bnll"]
    assert bnll and all(r.model_sets == ("ensemble.mlp.nll_beta=0.5",) for r in bnll)
    # The report also compares each β-NLL arm with its plain twin and each optimistic
    # arm with its greedy one.
    assert set(main.comparisons) >= {
        ("mbpo-bnll", "mbpo"),
        ("optimistic-mbpo-bnll", "optimistic-mbpo"),
        ("optimistic-mbpo", "mbpo"),
        ("optimistic-mbpo-bnll", "mbpo-bnll"),
    }
    ablations = load_study(REPO_ROOT / "studies" / "sparse-reacher-ablations.toml")
    no_coreg = [r for r in ablations.runs if r.variant == "no-coreg"]
    assert no_coreg and all('gp.mixer="identity"' in r.model_sets for r in no_coreg)


def test_spec_with_unknown_method_fails_before_starting_anything(tmp_path: Path) -> None:
    spec = _spec(
        tmp_path,
        'name = "bad"\n[[grid]]\ntasks = ["reacher"]\nmethods = ["sac", "no-such-method"]\n'
        "seeds = [0]\n",
    )
    proc = _cli("study", str(spec), *_dirs(tmp_path))
    assert proc.returncode == 2, proc.stderr
    assert "unknown method" in proc.stderr and "no-such-method" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "study").exists(), "a run dir was made for an invalid spec"


def test_spec_errors_are_all_listed(tmp_path: Path) -> None:
    spec = _spec(
        tmp_path,
        """
name = "bad"
colour = "red"
[defaults]
seed = 3
total_steps = 2e4
[[grid]]
tasks = ["reacher", "no-such-task"]
methods = ["sac"]
seeds = [0]
oops = 1
[[grid]]
tasks = ["reacher"]
methods = ["sac"]
seeds = [0, 1]
set = { total_steps = 100 }
[[grid]]
tasks = ["reacher"]
methods = ["sac"]
seeds = [1]
set = { total_steps = 100 }
[[grid]]
tasks = ["reacher"]
methods = ["sac"]
seeds = [2]
set = { no_such_key = 1 }
""",
    )
    with pytest.raises(SpecError) as info:
        load_study(spec)
    text = str(info.value)
    for needle in (
        "['colour']",
        "['seed'] come from the grid's axes",
        "['oops']",
        "unknown task(s) ['no-such-task']",
        "total_steps='20000.0': not a valid",
        "run reacher/sac/seed1 is also made by [[grid]] #2",
        "unknown config key 'no_such_key'",
    ):
        assert needle in text, (needle, text)


@pytest.mark.parametrize(
    ("value", "needle"),
    [
        ('[["sac", "no-such-arm"]]', "['no-such-arm'] not an arm of this study"),
        ('[["sac", "sac"]]', "compares an arm with itself"),
        ('[["sac"]]', "must be a list of [label, label] pairs"),
        ('"sac"', "must be a list of [label, label] pairs"),
    ],
)
def test_spec_comparisons_must_name_two_different_arms(
    tmp_path: Path, value: str, needle: str
) -> None:
    spec = _spec(
        tmp_path,
        f'name = "c"\ncomparisons = {value}\n[[grid]]\ntasks = ["reacher"]\n'
        'methods = ["sac", "hot-gp"]\nseeds = [0]\n',
    )
    with pytest.raises(SpecError) as info:
        load_study(spec)
    assert needle in str(info.value)
    good = _spec(
        tmp_path,
        'name = "c"\ncomparisons = [["sac", "hot-gp"]]\n[[grid]]\ntasks = ["reacher"]\n'
        'methods = ["sac", "hot-gp"]\nseeds = [0]\n',
    )
    assert load_study(good).comparisons == (("sac", "hot-gp"),)


def test_variants_name_runs_and_merge_overrides(tmp_path: Path) -> None:
    spec = _spec(
        tmp_path,
        """
name = "abl"
[defaults]
total_steps = 300
q_lo_end = 0.3
[model_defaults]
gp = { num_inducing = 16, max_epochs = 30 }
[[grid]]
tasks = ["sparse-reacher-c0.1"]
methods = ["hot-gp"]
seeds = [4]
variant = "qlo05"
set = { q_lo_end = 0.5 }
model_set = { gp = { mixer = "identity" } }
""",
    )
    (run,) = load_study(spec).runs
    assert run.run_id == "sparse-reacher-c0.1/hot-gp-qlo05/seed4"
    assert run.model_name("abl") == "abl.sparse-reacher-c0.1.hot-gp-qlo05.s4"
    assert "q_lo_end=0.5" in run.sets and "q_lo_end=0.3" not in run.sets
    assert set(run.model_sets) == {
        "gp.num_inducing=16",
        "gp.max_epochs=30",
        'gp.mixer="identity"',
    }


BORROW_HOME = """
name = "home"
[defaults]
total_steps = 200
[[grid]]
tasks = ["sparse-reacher"]
methods = ["hot-gp", "sac"]
seeds = [0, 1]
"""


def _borrowing(tmp_path: Path, grid: str, defaults: str = "total_steps = 200") -> Path:
    """A study ``abl`` beside ``home.toml`` whose first grid is ``grid``."""
    (tmp_path / "home.toml").write_text(BORROW_HOME)
    path = tmp_path / "abl.toml"
    path.write_text(
        f"""
name = "abl"
budgets = [100]
[defaults]
{defaults}
[[grid]]
{grid}
[[grid]]
tasks = ["sparse-reacher"]
methods = ["hot-gp"]
seeds = [0, 1]
variant = "qlo05"
set = {{ q_lo_end = 0.5 }}
"""
    )
    return path


def test_a_grid_borrows_the_same_runs_from_another_study(tmp_path: Path) -> None:
    study = load_study(_borrowing(tmp_path, _from('"home.toml"', seeds="[0, 1]")))
    borrowed = [r for r in study.runs if r.home]
    assert [r.run_id for r in borrowed] == [
        "sparse-reacher/hot-gp/seed0",
        "sparse-reacher/hot-gp/seed1",
    ]
    assert {r.home for r in borrowed} == {"home"} and [h.name for h in study.homes] == ["home"]
    assert [r.label for r in study.own_runs] == ["hot-gp-qlo05", "hot-gp-qlo05"]
    # Its files are where the home study keeps them: beside this study's given folders.
    places = Places.of(study, tmp_path / "s" / "abl", tmp_path / "r" / "abl", tmp_path / "d")
    assert places.run_dir(borrowed[0]) == tmp_path / "s" / "home" / "runs" / borrowed[0].run_id
    assert places.result_dir(borrowed[1]) == tmp_path / "r" / "home" / borrowed[1].run_id
    assert places.run_dir(study.own_runs[0]).is_relative_to(tmp_path / "s" / "abl")
    # Without given folders: the home study's own defaults (results beside its spec).
    default = Places.of(study)
    assert default.result_dir(borrowed[0]) == tmp_path / "results" / "home" / borrowed[0].run_id


def _from(source: str, seeds: str = "[0]", extra: str = "") -> str:
    return f'from = {source}\ntasks = ["sparse-reacher"]\nmethods = ["hot-gp"]\nseeds = {seeds}\n{extra}'


@pytest.mark.parametrize(
    ("grid", "defaults", "message"),
    [
        # the same run id, but another budget: named key by key
        (
            _from('"home.toml"'),
            "total_steps = 300",
            "configured differently in home: train.total_steps: 300 here, 200 there",
        ),
        # a model override the home study does not make
        (
            _from('"home.toml"', extra='model_set = { gp = { mixer = "identity" } }'),
            "total_steps = 200",
            "model.gp: {'mixer': 'identity'} here, None there",
        ),
        (
            _from('"home.toml"', seeds="[7]"),
            "total_steps = 200",
            "home (home.toml) has no run sparse-reacher/hot-gp/seed7 to borrow",
        ),
        (
            _from('"abl.toml"'),
            "total_steps = 200",
            "makes a loop of borrowing studies (abl.toml -> abl.toml)",
        ),
        (_from('"nowhere.toml"'), "total_steps = 200", "cannot read the spec"),
        (_from("3"), "total_steps = 200", "'from' must be the path of another study's spec"),
    ],
)
def test_borrowing_what_the_other_study_does_not_make_is_refused(
    tmp_path: Path, grid: str, defaults: str, message: str
) -> None:
    with pytest.raises(SpecError) as err:
        load_study(_borrowing(tmp_path, grid, defaults))
    assert message in str(err.value)


def test_borrowed_runs_are_never_started_and_their_results_are_reported(tmp_path: Path) -> None:
    spec = _borrowing(tmp_path, _from('"home.toml"', seeds="[0, 1]"))
    study = load_study(spec)
    places = Places.of(
        study, tmp_path / "study" / "abl", tmp_path / "results" / "abl", tmp_path / "report"
    )
    # The home study finished seed 0 (committed), seed 1 not yet.
    home_seed0 = next(r for r in study.runs if r.home and r.seed == 0)
    _fake_run(places.result_dir(home_seed0), [0.0, 7.0], True, seconds_per_real_step=0.01)
    fake = tmp_path / "fake_train.py"
    fake.write_text(FAKE_TRAIN)
    launch = Launch(endpoint="tcp/127.0.0.1:1", train_prefix=(sys.executable, str(fake)))
    log = tmp_path / "progress.txt"
    with log.open("w") as stream:
        outcome = run_study(study, places, launch, jobs=1, stream=stream)
    assert sorted(outcome.finished) == [
        "sparse-reacher/hot-gp-qlo05/seed0",
        "sparse-reacher/hot-gp-qlo05/seed1",
    ]
    assert outcome.borrowed == ["sparse-reacher/hot-gp/seed1"]
    assert not (tmp_path / "study" / "home").exists(), "a borrowed run was started"
    text = log.read_text()
    assert "2 runs borrowed from home, 1 finished there" in text and "home.toml" in text

    proc = _cli(
        "study",
        str(spec),
        "--study-dir",
        str(tmp_path / "study" / "abl"),
        "--results-dir",
        str(tmp_path / "results" / "abl"),
        "--report-dir",
        str(tmp_path / "report"),
        "--report",
    )
    assert proc.returncode == 0, proc.stderr
    with (tmp_path / "report" / "returns.csv").open() as f:
        rows = {r["method"]: r for r in csv.DictReader(f) if r["budget"] == "100"}
    assert rows["hot-gp"]["n"] == "1" and float(rows["hot-gp"]["return_iqm"]) == 7.0
    assert rows["hot-gp"]["not_included"] == "s1 (not started)"
    assert rows["hot-gp-qlo05"]["n"] == "2"
    report = (tmp_path / "report" / "report.md").read_text()
    assert "Borrowed: 2 runs from study `home`" in report
    assert "results/home/sparse-reacher/hot-gp/seed0" in report


# ---- commands for a scheduler ----------------------------------------------------------


def test_print_commands_one_per_unfinished_run(tmp_path: Path) -> None:
    study = load_study(SMOKE)
    places = Places.of(study, tmp_path / "study", tmp_path / "results", tmp_path / "report")
    done = places.run_dir(study.runs[0])  # sac: finished
    done.mkdir(parents=True)
    (done / "summary.json").write_text("{}")

    proc = _cli("study", str(SMOKE), *_dirs(tmp_path), "--print-commands", "--endpoint", "tcp/h:1")
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert len(lines) == 1, proc.stdout
    run_dir = places.run_dir(study.runs[1])
    words = shlex.split(lines[0])
    assert words[:3] == ["mkdir", "-p", str(run_dir)]
    assert Path(words[4]).is_absolute() and words[5:8] == ["-m", "hotgp", "train"]
    assert words[words.index("--run-dir") + 1] == str(run_dir)
    assert words[words.index("--model-name") + 1] == "smoke.sparse-reacher.hot-gp.s0"
    assert words[words.index("--endpoint") + 1] == "tcp/h:1"
    assert "--resume" in words and words[-3:] == [">>", str(run_dir / "train.log"), "2>&1"]

    # Without an endpoint: a placeholder that the shell refuses to run unset, and a note.
    proc = _cli("study", str(SMOKE), *_dirs(tmp_path), "--print-commands")
    assert proc.returncode == 0, proc.stderr
    assert '--endpoint "${HOTGP_ENDPOINT:?' in proc.stdout
    assert "HOTGP_ENDPOINT" in proc.stderr
    assert not (tmp_path / "results").exists(), "--print-commands ran or copied something"


# ---- failures, with a stand-in for `hotgp train` ---------------------------------------

FAKE_TRAIN = """
import json, sys
from pathlib import Path
args = sys.argv[1:]
run_dir = Path(args[args.index("--run-dir") + 1])
method = args[args.index("--method") + 1]
print("fake train", method)
(run_dir / "metrics.csv").write_text("step,eval/return,eval/success\\n0,0.5,0\\n100,1.5,1\\n")
(run_dir / "config.json").write_text(json.dumps({"train": {}, "provenance": {}}))
if method == "sac":
    sys.exit(3)
(run_dir / "summary.json").write_text(json.dumps({"seconds_per_real_step": 0.01}))
"""


def test_a_failed_run_is_listed_and_the_others_continue(tmp_path: Path) -> None:
    fake = tmp_path / "fake_train.py"
    fake.write_text(FAKE_TRAIN)
    study = load_study(SMOKE)
    places = Places.of(study, tmp_path / "study", tmp_path / "results", tmp_path / "report")
    launch = Launch(endpoint="tcp/127.0.0.1:1", train_prefix=(sys.executable, str(fake)))
    log = tmp_path / "progress.txt"
    with log.open("w") as stream:
        outcome = run_study(study, places, launch, jobs=2, stream=stream)
    sac, hot = (places.run_dir(r) for r in study.runs)
    assert [(f[0], f[1]) for f in outcome.failed] == [("sparse-reacher/sac/seed0", 3)]
    assert outcome.finished == ["sparse-reacher/hot-gp/seed0"]
    assert json.loads((sac / "study-status.json").read_text())["state"] == "failed"
    assert "fake train sac" in (sac / "train.log").read_text()
    text = log.read_text()
    assert "FAILED   sparse-reacher/sac/seed0 (exit 3)" in text and str(sac / "train.log") in text
    assert "2 done" not in text and "1 done, 0 running, 1 failed, 0 pending" in text
    # Both were copied to the results; the failed one is partial (no summary.json).
    res_sac, res_hot = (places.result_dir(r) for r in study.runs)
    assert (res_sac / "metrics.csv").is_file() and not (res_sac / "summary.json").exists()
    assert (res_hot / "summary.json").is_file()
    cmd = (hot / "train.log").read_text().splitlines()[1]
    assert "--endpoint tcp/127.0.0.1:1" in cmd and "--torch-threads 1" in cmd

    # Run again: the finished run is skipped, the failed one tried again.
    with log.open("w") as stream:
        again = run_study(study, places, launch, jobs=2, stream=stream)
    assert again.skipped == ["sparse-reacher/hot-gp/seed0"] and len(again.failed) == 1
    assert json.loads((sac / "study-status.json").read_text())["attempts"] == 2


# ---- the report, on a made-up study ----------------------------------------------------


def _fake_run(path: Path, returns: list[float], finished: bool, **summary: Any) -> None:
    path.mkdir(parents=True)
    with (path / "metrics.csv").open("w") as f:
        w = csv.writer(f)
        w.writerow(["step", "eval/return", "eval/return_se", "eval/success", "time/wall"])
        for i, r in enumerate(returns):
            w.writerow([100 * i, r, 0.0, float(r > 1), i])
    config = {
        "train": {"initial_exploration_steps": 150},
        "provenance": {"commit": "0123456789abcdef", "dirty": False},
    }
    (path / "config.json").write_text(json.dumps(config))
    if finished:
        (path / "summary.json").write_text(json.dumps(summary))


def test_committed_results_never_go_back_to_a_shorter_attempt(tmp_path: Path) -> None:
    from hotgp.study import sync_results

    spec = """
name = "made-up"
[defaults]
total_steps = 1000
[[grid]]
tasks = ["sparse-reacher"]
methods = ["hot-gp"]
seeds = [0]
"""
    study = load_study(_spec(tmp_path, spec))
    places = Places.of(study, tmp_path / "study", tmp_path / "results", tmp_path / "report")
    run = study.runs[0]
    live, committed = places.run_dir(run), places.result_dir(run)
    _fake_run(committed, [0, 1, 2, 3], False)  # partial, at step 300
    # A rerun from scratch that has only its first evaluation: the committed copy stays.
    _fake_run(live, [0], False)
    (live / "config.json").write_text("{}")
    assert sync_results(study, places) == 0
    assert len((committed / "metrics.csv").read_text().splitlines()) == 5
    assert (committed / "config.json").read_text() != "{}"
    # Once the rerun gets further it replaces the committed copy.
    for i in (1, 2, 3, 4):
        with (live / "metrics.csv").open("a") as f:
            f.write(f"{100 * i},{i},0.0,1.0,{i}\n")
    assert sync_results(study, places) >= 2
    assert (committed / "metrics.csv").read_text() == (live / "metrics.csv").read_text()
    assert (committed / "config.json").read_text() == "{}"


def test_report_merges_places_and_names_unfinished_seeds(tmp_path: Path) -> None:
    spec = _spec(
        tmp_path,
        """
name = "made-up"
budgets = [100, 200]
[defaults]
total_steps = 200
[[grid]]
tasks = ["sparse-reacher"]
methods = ["hot-gp", "sac"]
seeds = [0, 1, 2, 3]
""",
    )
    study = load_study(spec)
    places = Places.of(study, tmp_path / "study", tmp_path / "results", tmp_path / "report")
    timings = {"env": 0.001, "fit": 0.002, "rollout": 0.003, "learner": 0.004}
    timings |= {"model_wait": 0.0005, "evaluation": 0.001, "push": 0.0001}
    summary = {"seconds_per_real_step": 0.01, "timings_per_step": timings}
    live, committed = places.study_dir / "runs" / "sparse-reacher", places.results_dir
    for seed, rets in enumerate([[0, 1, 2], [0, 2, 3], [0, 1.5, 4]]):
        _fake_run(live / "hot-gp" / f"seed{seed}", rets, True, **summary)
    _fake_run(live / "hot-gp" / "seed3", [0, 0.5], False)  # partial, at step 100
    # Only committed (another machine ran it) and, for seed 1, further than the live copy.
    _fake_run(committed / "sparse-reacher" / "sac" / "seed0", [0, 0, 1], True, **summary)
    _fake_run(committed / "sparse-reacher" / "sac" / "seed1", [0, 1, 1], True, **summary)
    _fake_run(live / "sac" / "seed1", [0], False)
    failed = live / "sac" / "seed2"
    _fake_run(failed, [0], False)
    (failed / "study-status.json").write_text(json.dumps({"state": "failed", "exit_code": 1}))

    proc = _cli("study", str(spec), *_dirs(tmp_path), "--report", timeout=120)
    assert proc.returncode == 0, proc.stderr
    out = tmp_path / "report"
    assert (out / "curves-sparse-reacher.png").read_bytes()[:4] == b"\x89PNG"
    for name in ("report.md", "returns.md", "returns.csv", "runtime.md", "runtime.csv"):
        assert (out / name).stat().st_size > 0, name
    with (out / "returns.csv").open() as f:
        rows = {(r["method"], r["budget"]): r for r in csv.DictReader(f)}
    # hot-gp at 100: four seeds (the partial one had reached it); at 200 the three finished.
    assert rows[("hot-gp", "100")]["n"] == "4" and rows[("hot-gp", "200")]["n"] == "3"
    assert rows[("hot-gp", "200")]["not_included"] == "s3 (partial, at 100)"
    lo, iqm, hi = (
        float(rows[("hot-gp", "200")][k]) for k in ("return_iqm_lo", "return_iqm", "return_iqm_hi")
    )
    assert lo < iqm < hi and lo >= 2 and hi <= 4  # rliable's interval over seeds 2, 3, 4
    # sac: seed 1 from the committed copy (finished), seed 2 failed, seed 3 never started.
    assert rows[("sac", "200")]["n"] == "2"
    assert rows[("sac", "200")]["not_included"] == "s2 (failed, at 0), s3 (not started)"
    with (out / "runtime.csv").open() as f:
        runtime = {r["method"]: r for r in csv.DictReader(f)}
    assert float(runtime["hot-gp"]["learner_seconds_per_step"]) == pytest.approx(0.004)
    assert runtime["hot-gp"]["n"] == "3" and runtime["sac"]["n"] == "2"
    assert "| sparse-reacher | hot-gp | 200 (final) | 3 |" in proc.stdout
    assert "s3 (partial, at 100)" in (out / "report.md").read_text()


def test_model_reward_figure_aligns_seeds_by_the_requested_step(tmp_path: Path) -> None:
    from hotgp.report import curve, plot_model_rewards, read_run

    header = "step,refit,model/requested_at_step,model/imagined_reward_mean,model/real_reward_mean"
    # Two seeds whose refits were asked for at the same steps but arrived at different ones;
    # the last row of seed 1 was caught mid-write.
    rows = {
        0: ["0,0,0,0.1,0.0", "300,1,250,0.3,0.5", "610,2,500,0.5,0.7"],
        1: ["0,0,0,0.2,0.1", "420,1,250,0.1,0.2", "560,2,500,0.9,0.4", "800,3,7"],
    }
    runs = []
    for seed, lines in rows.items():
        path = tmp_path / f"seed{seed}"
        _fake_run(path, [0.0, 1.0], True)
        (path / "refits.csv").write_text("\n".join([header, *lines]) + "\n")
        runs.append(read_run(path, "sparse-reacher", "hot-gp", seed))
    steps, mean, low, high, n = curve(runs, "imagined_reward")
    assert steps.tolist() == [0, 250, 500] and n.tolist() == [2, 2, 2]
    assert mean == pytest.approx([0.15, 0.2, 0.7])
    assert np.all(low <= mean) and np.all(mean <= high) and high[2] - low[2] > 0.3
    steps, mean, *_ = curve(runs, "real_reward")
    assert mean == pytest.approx([0.05, 0.35, 0.55])

    figure = tmp_path / "model.png"
    assert plot_model_rewards({"hot-gp": runs}, figure, "t")
    assert figure.read_bytes()[:4] == b"\x89PNG"
    model_free = read_run(tmp_path / "seed0", "sparse-reacher", "sac", 0)
    model_free.refit_steps = np.zeros(0, dtype=np.int64)
    assert not plot_model_rewards({"sac": [model_free]}, tmp_path / "none.png", "t")
    assert not (tmp_path / "none.png").exists()


def test_comparisons_give_the_pairwise_probability_and_say_what_the_interval_separates(
    tmp_path: Path,
) -> None:
    from hotgp.report import comparisons_table, improvement_probability, read_run

    def share_of_wins(x: list[float], y: list[float]) -> float:
        """Oracle: the share of (x, y) pairs where x wins, ties counting half."""
        wins = sum(1.0 if a > b else 0.5 if a == b else 0.0 for a in x for b in y)
        return wins / (len(x) * len(y))

    def exact_rank_p(x: list[float], y: list[float]) -> float:
        """Oracle: two-sided permutation p of the U statistic over every relabelling."""
        pooled = x + y

        def u(idx: tuple[int, ...]) -> float:
            a = [pooled[i] for i in idx]
            b = [pooled[i] for i in range(len(pooled)) if i not in idx]
            return share_of_wins(a, b) - 0.5

        seen = abs(u(tuple(range(len(x)))))
        splits = list(itertools.combinations(range(len(pooled)), len(x)))
        return sum(abs(u(c)) >= seen - 1e-12 for c in splits) / len(splits)

    x, y = [3.0, 4.0, 5.0, 6.0], [1.0, 2.0, 4.0]
    p, lo, hi = improvement_probability(np.array(x), np.array(y))
    assert p == pytest.approx(share_of_wins(x, y))
    assert 0.0 <= lo < p < hi <= 1.0

    finals = {
        "hot-gp": [10.0, 11.0, 12.0, 10.2, 11.2],
        "far-below": [0.0, 1.0, 2.0, 0.5, 1.5],
        "far-above": [20.0, 21.0],
        "overlapping": [10.5, 11.5, 9.5],
        "one-seed": [0.0],
    }
    grouped: dict[str, dict[str, list[Any]]] = {"t": {}}
    for label, values in finals.items():
        for seed, value in enumerate(values):
            path = tmp_path / label / f"seed{seed}"
            _fake_run(path, [0.0, value / 2, value], True)
            grouped["t"].setdefault(label, []).append(read_run(path, "t", label, seed))
    table = comparisons_table(grouped, [100, 200], "hot-gp")
    rows = {(r[1], r[3]): r for r in table.csv_rows}
    assert {other for _, other in rows} == {"far-below", "far-above", "overlapping"}
    for other, verdict in [
        ("far-below", "yes (higher)"),  # 5 vs 5 apart: rank p = 2/252
        ("far-above", "interval only (lower; too few seeds)"),  # 5 vs 2: p = 2/21
        ("overlapping", "no"),
    ]:
        mine, theirs = finals["hot-gp"], finals[other]
        p, lo, hi, got, rank_p = rows[(200, other)][6:]
        assert p == pytest.approx(share_of_wins(mine, theirs))
        assert rank_p == pytest.approx(exact_rank_p(mine, theirs))
        assert got == verdict
    assert rows[(200, "far-below")][6:9] == [1.0, 1.0, 1.0]
    assert rows[(200, "far-below")][10] == pytest.approx(2 / 252)
    assert rows[(200, "far-above")][6:9] == [0.0, 0.0, 0.0]
    _, lo, hi = rows[(200, "overlapping")][6:9]
    assert lo < 0.5 < hi
    assert rows[(100, "far-below")][4:6] == [5, 5]

    # Extra pairs come after the reference's rows, first method against second; a pair
    # that repeats a reference row, or names a label with no runs, adds nothing.
    extra = [("overlapping", "far-below"), ("hot-gp", "far-below"), ("far-above", "gone")]
    table = comparisons_table(grouped, [100, 200], "hot-gp", extra)
    extra_rows = [r for r in table.csv_rows if r[2] != "hot-gp"]
    assert [(r[1], r[2], r[3]) for r in extra_rows] == [
        (100, "overlapping", "far-below"),
        (200, "overlapping", "far-below"),
    ]
    mine, theirs = finals["overlapping"], finals["far-below"]
    p, _, _, verdict, rank_p = extra_rows[1][6:]
    assert p == pytest.approx(share_of_wins(mine, theirs)) and p == 1.0
    assert rank_p == pytest.approx(exact_rank_p(mine, theirs))  # 3 vs 5 apart: 2/56
    assert verdict == "yes (higher)"
    assert len(table.csv_rows) == len(rows) + 2


def test_runs_table_names_each_runs_server_build() -> None:
    from hotgp.report import RunData

    def run(model_kind: str | None, build: str | None, resumed: list[str]) -> RunData:
        config = {
            "train": {"model_kind": model_kind},
            "provenance": {"commit": "a" * 40, "dirty": False, "server_build": build},
            "resumes": [{"commit": "a" * 40, "server_build": b} for b in resumed],
        }
        return RunData("t", "m", 0, "finished", config=config)

    build = "0.1.0 " + "b" * 40
    assert run("gp", build, []).server_build == "b" * 10
    assert run("gp", build, [build, "0.1.0 " + "c" * 40 + "-dirty"]).server_build == (
        "b" * 10 + "→" + "c" * 10 + "-dirty"
    )
    assert run("gp", None, []).server_build == "?"  # a model-based run that recorded none
    assert run(None, None, []).server_build == "none"  # model-free: it talks to no server


# ---- the real thing --------------------------------------------------------------------


def _wait_for(predicate: Any, timeout: float, what: str, proc: subprocess.Popen[Any]) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if proc.poll() is not None:
            pytest.fail(f"the study ended ({proc.returncode}) before {what}")
        if time.monotonic() > deadline:
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.2)


def _last_step(run_dir: Path) -> int:
    try:
        with (run_dir / "metrics.csv").open() as f:
            return max((int(r["step"]) for r in csv.DictReader(f)), default=-1)
    except (OSError, KeyError, ValueError):
        return -1  # not there yet, or caught mid-write


def test_smoke_study_killed_and_resumed_then_reported(tmp_path: Path) -> None:
    from service_helpers import hotgpd_binary

    env = {**os.environ, "HOTGPD": str(hotgpd_binary())}
    args = [sys.executable, "-m", "hotgp", "study", str(SMOKE), *_dirs(tmp_path), "--jobs", "1"]
    study = load_study(SMOKE)
    places = Places.of(study, tmp_path / "study", tmp_path / "results", tmp_path / "report")
    sac, hot = (places.run_dir(r) for r in study.runs)

    # One run at a time: kill the whole process group (study, hotgpd, the running run)
    # once SAC has finished and HOT-GP has checkpointed and evaluated at step 100.
    proc = subprocess.Popen(
        args,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        _wait_for(lambda: (sac / "summary.json").exists(), 300, "SAC finished", proc)
        _wait_for(lambda: _last_step(hot) >= 100, 300, "HOT-GP at step 100", proc)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    assert not (hot / "summary.json").exists(), "HOT-GP finished before the kill"
    sac_mtime = (sac / "summary.json").stat().st_mtime_ns
    sac_log = (sac / "train.log").read_bytes()

    done = subprocess.run(args, env=env, capture_output=True, text=True, timeout=600, check=False)
    assert done.returncode == 0, done.stderr[-4000:]
    assert "1 finished now, 1 before" in done.stderr
    assert (sac / "summary.json").stat().st_mtime_ns == sac_mtime, "SAC ran again"
    assert (sac / "train.log").read_bytes() == sac_log, "SAC's log was appended"
    assert (hot / "summary.json").is_file()
    log = (hot / "train.log").read_text()
    assert log.count("==== hotgp study smoke") == 2
    assert "resuming" in log.split("==== hotgp study smoke")[2], log[-3000:]
    with (hot / "metrics.csv").open() as f:
        assert [int(r["step"]) for r in csv.DictReader(f)] == [0, 100, 200]
    assert (places.study_dir / "hotgpd-data").is_dir()

    # The committed copies, without checkpoints or TensorBoard files.
    for run in study.runs:
        res = places.result_dir(run)
        assert (res / "summary.json").is_file() and (res / "metrics.csv").is_file()
        assert not (res / "checkpoint").exists() and not (res / "tb").exists()
    assert (places.result_dir(study.runs[1]) / "refits.csv").is_file()

    # The report written at the end of the study.
    out = tmp_path / "report"
    assert (out / "curves-sparse-reacher.png").read_bytes()[:4] == b"\x89PNG"
    with (out / "returns.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert {(r["method"], r["budget"], r["n"]) for r in rows} == {
        (m, b, "1") for m in ("sac", "hot-gp") for b in ("100", "200")
    }
    with (out / "runtime.csv").open() as f:
        runtime = {r["method"]: r for r in csv.DictReader(f)}
    assert set(runtime) == {"sac", "hot-gp"}
    assert float(runtime["hot-gp"]["fit_seconds_per_step"]) > 0
    assert float(runtime["sac"]["seconds_per_real_step"]) > 0
    assert "| sparse-reacher | hot-gp | 200 (final) | 1 |" in done.stdout


def test_the_curve_legend_names_partial_seeds_and_counts_the_unstarted() -> None:
    from hotgp.report import RunData, _unfinished

    def run(seed: int, state: str, steps: list[int]) -> RunData:
        return RunData("t", "m", seed, state, steps=np.array(steps, dtype=np.int64))

    done = run(0, "finished", [0, 100])
    assert _unfinished([done]) == ""
    runs = [done, run(1, "partial", [0, 50]), run(2, "failed", [0]), run(3, "not started", [])]
    runs.append(run(4, "not started", []))
    assert _unfinished(runs) == (
        "; not finished: s1 (partial, at 50), s2 (failed, at 0), 2 not started"
    )


def test_imagined_table_is_the_mean_lift_over_refits_per_seed(tmp_path: Path) -> None:
    from hotgp.report import imagined_table, read_run

    run_dir = tmp_path / "run"
    run_dir.mkdir()
    head = "step,model/requested_at_step,model/imagined_reward_mean,model/real_reward_mean"
    # Two refits, imagined - start = 0.3 - 0.1 and 0.1 - 0.3 (mean 0), and a row that does
    # not parse, which is dropped.
    rows = ["10,0,0.3,0.9,0.1", "510,500,0.1,0.8,0.3", "1010,1000,x,0.7,0.2"]
    (run_dir / "refits.csv").write_text(
        head + ",model/start_reward_mean\n" + "\n".join(rows) + "\n"
    )
    seed0 = read_run(run_dir, "t", "hot-gp", 0)
    other = tmp_path / "other"
    other.mkdir()
    (other / "refits.csv").write_text(head + ",model/start_reward_mean\n10,0,0.05,0.9,0.25\n")
    seed1 = read_run(other, "t", "hot-gp", 1)
    # An old refits.csv without the start-state column: no lift, not a zero.
    old = tmp_path / "old"
    old.mkdir()
    (old / "refits.csv").write_text(head + "\n10,0,0.5,0.9\n")
    no_start = read_run(old, "t", "mean", 0)
    assert np.isnan(no_start.start_reward).all() and len(no_start.imagined_reward) == 1

    table = imagined_table({"t": {"hot-gp": [seed0, seed1], "mean": [no_start]}})
    assert table.rows == [["t", "hot-gp", "2", "-0.1000", "s0 +0.0000, s1 -0.2000"]]
    assert [row[:4] for row in table.csv_rows] == [["t", "hot-gp", 0, 2], ["t", "hot-gp", 1, 1]]
    assert table.csv_rows[1][4] == pytest.approx(-0.2)
