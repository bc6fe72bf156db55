"""Crash-safe experiments: a SIGKILLed run resumes to the files of an uninterrupted one;
failing runs are retried, then reported; sweeps expand into cells; bad input is one line."""

from __future__ import annotations

import json
import shutil
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from flight.cli import main
from flight.experiments.config import SweepSpec
from flight.experiments.executors import FAIL_ENV
from flight.experiments.results import RESULTS_FILE, ResultsLog
from tests.support import json_lines, sigkill_when_logged

ROOT = Path(__file__).resolve().parents[1]
RUN_DEPENDENT = ("wall_time_s", "workers", "executor")
FILES = ("trials.csv", "table1.md", "accumulated_reward.png")


def _summary(folder: Path) -> dict:
    doc = json.loads((folder / "summary.json").read_text())
    for key in RUN_DEPENDENT:
        doc.pop(key)
    return doc


def _same_files(a: Path, b: Path) -> None:
    for name in FILES:
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    assert _summary(a) == _summary(b)


def _records(folder: Path) -> list[dict]:
    return [json.loads(x) for x in (folder / RESULTS_FILE).read_text().splitlines()]


# --- SIGKILL and resume ------------------------------------------------------------------------
# 3 planners x 6 trials of 6 steps, 30 MCTS iterations: ~0.05-0.3 s a run on one worker, so
# the driver is killed with most runs still to do.
KILL_ARGS = ["experiment", "--planners", "random,myopic,bopomdp", "--trials", "6", "--steps",
             "6", "--iterations", "30", "--seed", "3"]
KILL_TOTAL = 3 * 6


def test_sigkilled_driver_resumes_to_the_uninterrupted_files(tmp_path):
    killed = tmp_path / "killed"
    reference = tmp_path / "reference"
    # The killed driver, a child, runs while this process runs the uninterrupted experiment.
    with ThreadPoolExecutor(1) as pool:
        kill = pool.submit(sigkill_when_logged, [*KILL_ARGS, "--workers", "1", "--quiet",
                                                 "--out", str(killed)],
                           killed / RESULTS_FILE, 3, count=json_lines)
        assert main([*KILL_ARGS, "--workers", "2", "--quiet", "--out", str(reference)]) == 0
        semaphores = kill.result()
    # The pool's queue locks, which the killed resource tracker left in /dev/shm: removed.
    assert semaphores and not any(path.exists() for path in semaphores), semaphores
    done_before = len(_records(killed))
    assert 3 <= done_before < KILL_TOTAL
    assert not (killed / "summary.json").exists()

    assert main(["experiment", "--resume", str(killed), "--workers", "2", "--quiet"]) == 0
    records = _records(killed)
    assert len(records) == KILL_TOTAL  # the finished runs were not run again
    assert len({(r["planner"], r["trial"]) for r in records}) == KILL_TOTAL
    _same_files(killed, reference)


def test_a_torn_last_line_is_dropped_on_resume(tmp_path):
    path = tmp_path / "trials.jsonl"
    good = {"cell": "", "planner": "random", "trial": 0, "attempts": 1, "error": "x"}
    path.write_text(json.dumps(good) + "\n" + '{"cell": "", "planner": "myo')
    log = ResultsLog(path)
    log.append({**good, "trial": 1})
    log.close()
    assert [json.loads(x)["trial"] for x in path.read_text().splitlines()] == [0, 1]


# --- retries and failures ----------------------------------------------------------------------
SMALL = ["experiment", "--planners", "random,myopic", "--trials", "3", "--steps", "3",
         "--iterations", "10", "--seed", "5", "--workers", "2", "--quiet"]


@pytest.fixture(scope="module")
def clean(tmp_path_factory) -> Path:
    """SMALL run without failures: the reference files."""
    out = tmp_path_factory.mktemp("clean") / "run"
    assert main([*SMALL, "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def one_trial(tmp_path_factory) -> Path:
    """SMALL with one trial, finished: flown once for the module; each test edits a copy."""
    out = tmp_path_factory.mktemp("one_trial") / "run"
    assert main([*SMALL, "--trials", "1", "--out", str(out)]) == 0
    return out


def test_failing_run_is_retried_then_reported_and_resume_completes_it(tmp_path, monkeypatch,
                                                                      capsys, clean):
    # myopic trial 1 fails every attempt; random trial 0 fails once, then succeeds.
    monkeypatch.setenv(FAIL_ENV, "myopic:1,random:0:1")
    out = tmp_path / "failing"
    assert main([*SMALL, "--retries", "2", "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "myopic trial 1 FAILED after 3 attempts: InjectedFailure" in err
    assert "random trial 0 failed (attempt 1 of 3), retrying" in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["failures"] == [{
        "planner": "myopic", "trial": 1, "attempts": 3,
        "error": f"InjectedFailure: injected failure of myopic trial 1 (attempt 3, {FAIL_ENV})"}]
    assert summary["planners"]["myopic"]["trials"] == 2
    assert summary["planners"]["myopic"]["failed"] == 1
    assert summary["planners"]["random"]["trials"] == 3
    rows = (out / "trials.csv").read_text().splitlines()[1:]
    assert not any(r.startswith("myopic,1,") for r in rows)
    clean_rows = (clean / "trials.csv").read_text().splitlines()[1:]
    assert rows == [r for r in clean_rows if not r.startswith("myopic,1,")]

    # The failure was transient after all: resuming runs just that trial again.
    monkeypatch.delenv(FAIL_ENV)
    assert main(["experiment", "--resume", str(out), "--quiet"]) == 0
    _same_files(out, clean)
    assert len(_records(out)) == 2 * 3 + 1  # 6 results + the failure they superseded


def test_a_lost_worker_costs_only_a_retry(tmp_path, monkeypatch, capsys, clean):
    # The worker running myopic trial 2 dies (os._exit) on the first attempt: the pool
    # breaks, the runs in flight (at most --workers of them) are retried on a new pool.
    monkeypatch.setenv(FAIL_ENV, "myopic:2:1:crash")
    out = tmp_path / "lost"
    assert main([*SMALL, "--retries", "1", "--out", str(out)]) == 0
    assert "BrokenProcessPool" in capsys.readouterr().err
    _same_files(out, clean)
    assert json.loads((out / "summary.json").read_text())["failures"] == []
    retried = [r for r in _records(out) if r["attempts"] > 1]
    assert 1 <= len(retried) <= 2  # myopic trial 2, and the run beside it on the other worker
    assert ("myopic", 2) in {(r["planner"], r["trial"]) for r in retried}


def test_resume_refuses_changed_flags_and_foreign_folders(tmp_path, capsys, one_trial):
    out = tmp_path / "run"
    shutil.copytree(one_trial, out)
    cases = {
        "changed trials": (["experiment", "--resume", str(out), "--trials", "2"],
                           "the flags change experiment.trials (1 recorded, 2 now)"),
        "changed kappa": (["experiment", "--resume", str(out), "--kappa", "2"],
                          "experiment.mission.kappa (5.0 recorded, 2.0 now)"),
        "not a run folder": (["experiment", "--resume", str(tmp_path)], "no config.json"),
        "fresh run into a run": ([*SMALL, "--trials", "1", "--out", str(out)],
                                 "already holds a run"),
    }
    for case, (argv, message) in cases.items():
        assert main(argv) == 2, case
        lines = capsys.readouterr().err.splitlines()
        assert len(lines) == 1 and lines[0].startswith("bopomdp: error: "), case
        assert message in lines[0], (case, lines[0])
    # Flags equal to the recorded ones, and execution flags, are fine.
    assert main(["experiment", "--resume", str(out), "--trials", "1", "--kappa", "5",
                 "--workers", "1", "--retries", "0", "--quiet"]) == 0


def _drop_path(records: list[dict]) -> list[dict]:
    return [{k: v for k, v in records[0].items() if k != "path"}, *records[1:]]


def _foreign_trial(records: list[dict]) -> list[dict]:
    return [*records, {**records[0], "trial": 7}]


def _other_steps(records: list[dict]) -> list[dict]:
    rec = records[0]
    return [{**rec, "path": rec["path"][:-1], "rewards": rec["rewards"][:-1],
             "accumulated": rec["accumulated"][:-1],
             "planning_time_s": rec["planning_time_s"][:-1]}, *records[1:]]


@pytest.mark.parametrize("edit, message", [
    (_drop_path, "line 1 is not a result record: no 'path' (and no 'error')"),
    (_foreign_trial, "holds {planner} trial 7, which its config.json does not plan"),
    (_other_steps, "holds {planner} trial 0 with 2 steps, its config.json plans 3"),
], ids=["record-without-path", "trial-not-planned", "other-steps"])
def test_resume_checks_the_results_log_against_config_json(tmp_path, capsys, one_trial, edit,
                                                          message):
    out = tmp_path / "run"
    shutil.copytree(one_trial, out)
    log = out / RESULTS_FILE
    records = _records(out)  # in the order the two workers finished them
    log.write_text("".join(json.dumps(r) + "\n" for r in edit(records)))
    before = log.read_bytes()
    capsys.readouterr()
    assert main(["experiment", "--resume", str(out), "--quiet"]) == 2
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("bopomdp: error: "), lines
    assert message.format(planner=records[0]["planner"]) in lines[0], lines[0]
    assert log.read_bytes() == before  # the refused log untouched


# --- sweeps ------------------------------------------------------------------------------------
SWEEP = """\
terrains = ["two_pits", "hills"]
kappas = [1.0, 5.0]
depths = [2]
planners = ["random", "myopic"]
trials = 2
steps = 3
seed = 4
[mission]
iterations = 10
"""


def test_sweep_writes_a_folder_per_cell_and_the_combined_table(tmp_path, capsys):
    sweep = tmp_path / "sweep.toml"
    sweep.write_text(SWEEP)
    out = tmp_path / "sweep"
    assert main(["experiment", "--sweep", str(sweep), "--workers", "2", "--quiet",
                 "--out", str(out)]) == 0
    names = [c.name for c in SweepSpec.from_toml(sweep).cells()]
    assert names == ["two_pits_kappa1_depth2_std", "two_pits_kappa5_depth2_std",
                     "hills_kappa1_depth2_std", "hills_kappa5_depth2_std"]
    for name in names:
        for f in (*FILES, "summary.json"):
            assert (out / name / f).exists(), (name, f)
    rows = json.loads((out / "sweep.json").read_text())["rows"]
    assert [(r["cell"], r["planner"]) for r in rows] == [(n, p) for n in names
                                                         for p in ("random", "myopic")]
    csv_lines = (out / "sweep.csv").read_text().splitlines()
    assert len(csv_lines) == 1 + 8 and csv_lines[0].startswith(
        "cell,terrain,terrain_size,terrain_scale,kappa,depth,sigma,hyper")
    md = (out / "sweep.md").read_text()
    assert md.count("\n| ") == 2 + 8  # header, separator, one row per cell and planner
    # A cell is exactly the single experiment with the same settings.
    single = tmp_path / "single"
    # (A sweep's omitted axes take MissionConfig's defaults, not the single experiment's.)
    assert main(["experiment", "--terrain", "hills", "--kappa", "5", "--depth", "2",
                 "--terrain-scale", "1", "--hyper", "learned",
                 "--planners", "random,myopic", "--trials", "2", "--steps", "3",
                 "--iterations", "10", "--seed", "4", "--quiet", "--out", str(single)]) == 0
    _same_files(out / "hills_kappa5_depth2_std", single)
    cell = json.loads((out / "hills_kappa5_depth2_std" / "summary.json").read_text())
    row = rows[3 * 2 + 1]
    assert row["rmse_mean"] == cell["planners"]["myopic"]["rmse"]["mean"]
    assert [row["rmse_ci95_lo"], row["rmse_ci95_hi"]] == cell["planners"]["myopic"]["rmse"][
        "ci95"]


@pytest.mark.parametrize("text, flags, message", [
    ("colour = 1\n" + SWEEP, [], "unknown sweep key 'colour'"),
    (SWEEP + "colour = 1\n", [], "unknown mission key 'colour' in [mission]"),
    (SWEEP.replace("kappas = [1.0, 5.0]", "kappas = [1.0, -5.0]"), [],
     "kappas must hold non-negative numbers, got -5.0"),
    (SWEEP.replace("depths = [2]", "depths = []"), [], "depths must be a non-empty list"),
    (SWEEP.replace('planners = ["random", "myopic"]', 'planners = ["random", "nope"]'), [],
     "unknown planner 'nope'"),
    (SWEEP.replace('terrains = ["two_pits", "hills"]\n', ""), [],
     "missing sweep key 'terrains'"),
    (SWEEP + "kappa = 2\n", [], "[mission] may not set 'kappa'"),
    (SWEEP.replace("trials = 2", "trials = 0"), [], "trials must be a positive integer"),
    (SWEEP, ["--kappa", "3"], "--kappa conflicts with a sweep"),
    # (these two said "[mission] may not set 'hyper'", a table the user never wrote)
    (SWEEP.replace("[mission]", 'hypers = ["fixed"]\n[mission]'), ["--hyper", "learned"],
     "--hyper conflicts with a sweep (the sweep's 'hypers' sets it)"),
    (SWEEP.replace("[mission]", "amplitudes = [1.0]\n[mission]"), ["--terrain-scale", "2"],
     "--terrain-scale conflicts with a sweep (the sweep's 'amplitudes' sets it)"),
    ("terrains = [", [], "malformed TOML"),
])
def test_bad_sweep_file_is_one_line_and_status_2(tmp_path, capsys, text, flags, message):
    sweep = tmp_path / "sweep.toml"
    sweep.write_text(text)
    assert main(["experiment", "--sweep", str(sweep), *flags, "--out",
                 str(tmp_path / "o")]) == 2
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("bopomdp: error: "), lines
    assert message in lines[0], lines[0]


@pytest.mark.parametrize("path", sorted((ROOT / "examples" / "sweeps").glob("*.toml")),
                         ids=lambda p: p.name)
def test_the_readmes_sweep_files_are_valid_sweeps(path, monkeypatch):
    monkeypatch.chdir(ROOT)  # their terrain files are named from the checkout's root
    cells = SweepSpec.from_toml(path).cells()
    assert cells
    for cell in cells:
        terrain = cell.config.mission.terrain
        assert ":" in terrain or "." not in terrain or (ROOT / terrain).is_file(), terrain


def test_a_resume_over_a_changed_height_map_is_refused(tmp_path, capsys):
    # Its trials.jsonl cut to the first trial (as a kill leaves it), the map scaled by 0.2:
    # the resume flew trial 1 on the new map and wrote tables of both, exit 0.
    import numpy as np

    terrain = tmp_path / "map.npy"
    np.save(terrain, 0.5 * np.load(ROOT / "examples" / "heldout.npy"))
    out = tmp_path / "exp"
    argv = ["experiment", "--terrain", str(terrain), "--terrain-size", "10x10", "--trials",
            "2", "--steps", "2", "--planners", "random", "--workers", "1", "--quiet"]
    assert main([*argv, "--out", str(out)]) == 0
    log = out / RESULTS_FILE
    first = log.read_text().splitlines()[0] + "\n"
    log.write_text(first)
    np.save(terrain, 0.2 * np.load(terrain))
    capsys.readouterr()
    assert main(["experiment", "--resume", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"the terrain file {terrain} has changed" in err, err
    assert log.read_text() == first
    # The map as it was: the resume goes on; so does one of a config.json without the
    # digests (an older version's: not checked).
    np.save(terrain, 0.5 * np.load(ROOT / "examples" / "heldout.npy"))
    assert main(["experiment", "--resume", str(out), "--quiet"]) == 0
    assert len(log.read_text().splitlines()) == 2
    log.write_text(first)
    doc = json.loads((out / "config.json").read_text())
    assert list(doc["terrain_files"]) == [str(terrain)]
    del doc["terrain_files"]
    (out / "config.json").write_text(json.dumps(doc))
    assert main(["experiment", "--resume", str(out), "--quiet"]) == 0
    assert len(log.read_text().splitlines()) == 2


def test_a_sweep_given_an_axis_key_by_flag_resumes(tmp_path, capsys):
    # config.json records the optional axes it did not sweep as null and the flags' keys
    # in its mission: reading it back took the null axes for axes, refused the mission's
    # hyper ("[mission] may not set 'hyper'") and the sweep could never be resumed.
    sweep = tmp_path / "sweep.toml"
    sweep.write_text(SWEEP.replace('"two_pits", "hills"', '"hills"').replace(
        "kappas = [1.0, 5.0]", "kappas = [1.0]"))
    flags = ["--hyper", "learned", "--terrain-scale", "0.5", "--terrain-size", "8x8",
             "--quiet"]
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    for out in (whole, cut):
        assert main(["experiment", "--sweep", str(sweep), *flags, "--out", str(out)]) == 0
    log = cut / RESULTS_FILE
    log.write_text(log.read_text().splitlines(keepends=True)[0])  # as a kill leaves it
    assert main(["experiment", "--resume", str(cut), "--quiet"]) == 0, capsys.readouterr().err
    assert len(_records(cut)) == 4  # two planners x two trials
    for name in ("sweep.csv", "sweep.md"):
        assert (cut / name).read_bytes() == (whole / name).read_bytes(), name
    cell = "hills_kappa1_depth2_std"
    _same_files(cut / cell, whole / cell)


def test_a_config_key_the_sweep_sets_is_named_as_given(tmp_path, capsys):
    sweep, config = tmp_path / "sweep.toml", tmp_path / "mission.toml"
    sweep.write_text(SWEEP)
    config.write_text("kappa = 2.0\n")
    assert main(["experiment", "--sweep", str(sweep), "--config", str(config), "--out",
                 str(tmp_path / "o")]) == 2
    lines = capsys.readouterr().err.splitlines()
    assert lines == [f"bopomdp: error: {config}: 'kappa' conflicts with a sweep (the sweep "
                     f"sets it; give it in the sweep file)"]
