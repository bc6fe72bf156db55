"""Crash safety: a flight SIGKILLed at any step and resumed writes the files of a flight never
killed (observations.csv byte for byte, steps.csv but for its wall times, the same
summary.json metrics and counts); a resume is refused when the flags change the recorded
flight; a killed flight is never replaced."""

from __future__ import annotations

import csv
import json
import shutil
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from flight.cli import main
from flight.mission.resume import ResumeError, load_resume
from flight.output.run_folder import LOCK_FILE
from tests.support import concurrently, sigkill_when_logged, sitl_process, stop_flights_after

# steps.csv's and summary.json's wall-clock columns and keys: they time this machine, not
# the flight, so no two runs share them.
WALL_COLUMNS = ("planning_time_s", "fit_time_s")
WALL_KEYS = (*WALL_COLUMNS, "wall_time_s", "real_time_factor", "planning_median_first_20_s",
             "planning_median_last_20_s")
# BO-POMDP with a 2-step look-ahead (its tree draws from the planner's Generator): ~0.3 s a
# step on a loaded machine, so a SIGKILL lands mid-flight.
KINEMATIC = ["fly", "--link", "kinematic", "--rerun", "off", "--quiet", "--seed", "3",
             "--steps", "12", "--depth", "2"]
# The twin with readings lost from sim second 4 for 3 s (steps 2-5 of ~1.3 s each): the
# defence rejects them, so the counts have something to count.
TWIN = ["fly", "--link", "twin", "--rerun", "off", "--quiet", "--seed", "4", "--steps", "8",
        "--fault", "range-dropout"]


def _files(folder: Path) -> dict[str, bytes]:
    """Every file of a run folder but its lock (which holds the last writer's pid)."""
    return {p.name: p.read_bytes() for p in folder.iterdir() if p.name != LOCK_FILE}


def _steps_without_wall_times(path: Path) -> list[dict]:
    with path.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    return [{k: v for k, v in r.items() if k not in WALL_COLUMNS} for r in rows]


def _summary(path: Path) -> dict:
    doc = json.loads((path / "summary.json").read_text())
    return {k: v for k, v in doc.items() if k not in WALL_KEYS}


def assert_same_flight(resumed: Path, uninterrupted: Path) -> None:
    """The resumed folder holds the uninterrupted flight's files (but for wall times)."""
    assert ((resumed / "observations.csv").read_bytes()
            == (uninterrupted / "observations.csv").read_bytes())
    assert (_steps_without_wall_times(resumed / "steps.csv")
            == _steps_without_wall_times(uninterrupted / "steps.csv"))
    assert _summary(resumed) == _summary(uninterrupted)


def _kill_after(argv: list[str], out: Path, finished: int) -> int:
    """Run `bopomdp fly` in a child, SIGKILL it once steps.csv holds `finished` steps (the
    event: the logged row), and return the steps the killed folder holds."""
    # a start row, then one per step
    sigkill_when_logged([*argv, "--out", str(out)], out / "steps.csv", finished + 1)
    assert not (out / "summary.json").exists()
    return load_resume(out).step


@pytest.fixture(scope="module")
def kinematic_reference(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("reference") / "run"
    assert main([*KINEMATIC, "--out", str(out)]) == 0
    return out


def test_kinematic_flights_killed_at_three_steps_resume_to_the_uninterrupted_files(
        tmp_path, capsys, kinematic_reference):
    # The three killed flights are independent children: flown (and killed) at once.
    outs = {finished: tmp_path / f"killed-{finished}" for finished in (1, 5, 9)}
    killed_at = concurrently(*(lambda f=finished, out=out: _kill_after(KINEMATIC, out, f)
                               for finished, out in outs.items()))
    for out in outs.values():
        assert main(["fly", "--resume", str(out), "--rerun", "off", "--quiet"]) == 0
        assert "warning" not in capsys.readouterr().err
        assert_same_flight(out, kinematic_reference)
    # Three different kill points, each before the end (a kill lands within a step or so
    # of its row on a loaded machine).
    assert len(set(killed_at)) == 3 and max(killed_at) < 12, killed_at


def _cut(src: Path, dst: Path, steps: int | None, readings_of: int) -> None:
    """dst: src as a kill would have left it with `steps` finished (None: before the start
    row) and the readings of steps up to `readings_of` logged: the logs' prefixes (they are
    append-only), without the files written at the end."""
    shutil.copytree(src, dst)
    for name in ("summary.json", "reconstruction.ply", "belief.png"):
        (dst / name).unlink()
    lines = (dst / "steps.csv").read_bytes().splitlines(keepends=True)
    (dst / "steps.csv").write_bytes(b"".join(lines[:1 if steps is None else steps + 2]))
    lines = (dst / "observations.csv").read_bytes().splitlines(keepends=True)
    kept = [ln for ln in lines[1:] if int(ln.split(b",")[0]) <= readings_of]
    (dst / "observations.csv").write_bytes(b"".join(lines[:1] + kept))


@pytest.mark.parametrize("steps, readings_of", [("no-logs", 0), (None, 0), (0, 1), (6, 7),
                                                (12, 12)],
                         ids=["run-json-only", "before-the-start-row", "step-1-cut-short",
                              "step-7-cut-short", "finished"])
def test_every_kill_point_resumes_to_the_uninterrupted_files(tmp_path, capsys,
                                                             kinematic_reference, steps,
                                                             readings_of):
    """Kill points a SIGKILL rarely hits: before the start pose was logged, and after a
    step's readings were logged but before its steps.csv row (its rows are dropped and the
    step flown again); and a finished folder, whose resume changes nothing."""
    out = tmp_path / "run"
    if steps == "no-logs":  # killed before it opened its logs: run.json alone
        _cut(kinematic_reference, out, None, 0)
        (out / "steps.csv").unlink()
        (out / "observations.csv").unlink()
        steps = None
    else:
        _cut(kinematic_reference, out, steps, readings_of)
    assert load_resume(out).step == (steps or 0)
    assert main(["fly", "--resume", str(out), "--rerun", "off", "--quiet"]) == 0
    capsys.readouterr()
    assert_same_flight(out, kinematic_reference)


def test_a_twin_flight_with_dropouts_resumes_to_the_uninterrupted_files(tmp_path, capsys):
    reference = tmp_path / "reference"
    out = tmp_path / "killed"
    # The killed flight, a child, flies while this process flies the uninterrupted one.
    with ThreadPoolExecutor(1) as pool:
        killed = pool.submit(_kill_after, TWIN, out, 3)
        assert main([*TWIN, "--out", str(reference)]) == 0
        assert 3 <= killed.result() < 8
    assert main(["fly", "--resume", str(out), "--rerun", "off", "--quiet"]) == 0
    assert "warning" not in capsys.readouterr().err
    assert_same_flight(out, reference)
    # The counts are the log's: every rejected row of observations.csv, by reason.
    with (out / "observations.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    summary = json.loads((out / "summary.json").read_text())
    rejected = {r: sum(row["reason"] == r for row in rows) for r in summary["rejected"]}
    assert summary["rejected"] == rejected and rejected["invalid"] > 0
    assert summary["observations"] == sum(row["accepted"] == "1" for row in rows)
    # Resuming the finished folder again rewrites the same summary (no counts reset).
    assert main(["fly", "--resume", str(out), "--rerun", "off", "--quiet"]) == 0
    capsys.readouterr()
    assert_same_flight(out, reference)


# --- resume checks -----------------------------------------------------------------------------
@pytest.mark.parametrize("flags, named", [
    (["--steps", "20"], "steps (12 recorded, 20 now)"),
    (["--terrain", "two_pits", "--kappa", "2"], "kappa (10.0 recorded, 2.0 now); terrain "
                                                "('hills' recorded, 'two_pits' now)"),
    (["--seed", "5"], "seed (3 recorded, 5 now)"),
    (["--kernel", "matern52"], "kernel ('rbf' recorded, 'matern52' now)"),
    (["--link", "twin"], "link ('kinematic' recorded, 'twin' now)"),
    (["--fault", "range-stuck"], "faults ([] recorded, ['range-stuck"),
    (["--config", "{toml}"], "iterations (300 recorded, 50 now)"),
], ids=["steps", "terrain-and-kappa", "seed", "kernel", "link", "fault", "config"])
def test_a_resume_that_changes_the_flight_is_refused_naming_the_keys(tmp_path, capsys,
                                                                     kinematic_reference,
                                                                     flags, named):
    out = tmp_path / "run"
    _cut(kinematic_reference, out, 4, 4)
    before = _files(out)
    (tmp_path / "m.toml").write_text("iterations = 50\nseed = 3\n")
    argv = [f.format(toml=tmp_path / "m.toml") for f in flags]
    assert main(["fly", "--resume", str(out), "--rerun", "off", "--quiet", *argv]) == 2
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"bopomdp: error: cannot resume {out}: the "
                                                   f"flags change "), lines
    assert named in lines[0]
    assert _files(out) == before  # nothing touched


@pytest.mark.parametrize("flags, message", [
    (["--out", "{other}"], "differs from --resume"),
    (["--force"], "--force does not go with --resume"),
])
def test_resume_refuses_another_folder_and_force(tmp_path, capsys, kinematic_reference, flags,
                                                 message):
    out = tmp_path / "run"
    _cut(kinematic_reference, out, 4, 4)
    argv = [f.format(other=tmp_path / "other") for f in flags]
    assert main(["fly", "--resume", str(out), "--rerun", "off", "--quiet", *argv]) == 2
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1 and message in lines[0], lines
    assert not (tmp_path / "other").exists()


def test_a_log_the_replay_does_not_reproduce_is_one_warning_and_the_log_wins(
        tmp_path, capsys, kinematic_reference):
    out = tmp_path / "run"
    _cut(kinematic_reference, out, 4, 4)
    # Step 2's first reading 1 mm higher than what the robot measures (another machine's
    # rounding would do the same): the replay reproduces every other number.
    lines = (out / "observations.csv").read_bytes().splitlines(keepends=True)
    row = next(i for i, ln in enumerate(lines) if ln.startswith(b"2,"))
    fields = lines[row].split(b",")
    fields[4] = repr(float(fields[4]) + 1e-3).encode()
    lines[row] = b",".join(fields)
    (out / "observations.csv").write_bytes(b"".join(lines))
    logged = (out / "observations.csv").read_bytes()
    assert main(["fly", "--resume", str(out), "--rerun", "off", "--quiet"]) == 0
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("bopomdp: warning: ") and "step 2" in err[0]
    assert (out / "observations.csv").read_bytes().startswith(logged)  # the log kept
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps_flown"] == 12 and summary["status"] == "completed"


def test_a_flights_logs_without_run_json_are_never_pointed_to_resume(tmp_path, capsys,
                                                                   kinematic_reference):
    # A campaign run's sub-folder holds steps.csv and observations.csv alone: `fly --out`
    # there said "continue it with --resume", which then said "no run.json".
    out = tmp_path / "run"
    _cut(kinematic_reference, out, 4, 5)
    (out / "run.json").unlink()
    before = _files(out)
    for force in ([], ["--force"]):
        assert main([*KINEMATIC, "--out", str(out), *force]) == 2
        line = capsys.readouterr().err
        assert "without its run.json" in line and "--resume" not in line, line
        assert _files(out) == before


def test_a_resume_over_a_changed_height_map_is_refused(tmp_path, capsys):
    # It flew on over the new map (a replay warning blaming "another machine or version"),
    # exit 0: the flight's first steps on one map, its last and its RMSE on another.
    import numpy as np

    terrain = tmp_path / "map.npy"
    heights = 0.5 * np.load(Path(__file__).resolve().parents[1] / "examples" / "heldout.npy")
    np.save(terrain, heights)
    whole = tmp_path / "whole"
    assert main([*KINEMATIC, "--terrain", str(terrain), "--terrain-size", "10x10", "--steps",
                 "6", "--out", str(whole)]) == 0
    out = tmp_path / "run"
    _cut(whole, out, 3, 3)
    before = _files(out)
    np.save(terrain, 0.2 * heights)
    capsys.readouterr()
    assert main(["fly", "--resume", str(out), "--rerun", "off", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"the terrain file {terrain} has changed" in err, err
    assert _files(out) == before
    np.save(terrain, heights)  # as it was: the resume flies the rest
    assert main(["fly", "--resume", str(out), "--rerun", "off", "--quiet"]) == 0
    capsys.readouterr()
    assert_same_flight(out, whole)


def test_flags_equal_to_the_recorded_ones_are_accepted(tmp_path, capsys, kinematic_reference):
    out = tmp_path / "run"
    _cut(kinematic_reference, out, 4, 4)
    (tmp_path / "m.toml").write_text("seed = 3\nsteps = 12\n")
    assert main(["fly", "--resume", str(out), "--rerun", "off", "--quiet", "--steps", "12",
                 "--seed", "3", "--link", "kinematic", "--kappa", "10", "--terrain", "hills",
                 "--config", str(tmp_path / "m.toml"), "--time-limit", "600"]) == 0
    capsys.readouterr()
    assert_same_flight(out, kinematic_reference)


def test_a_killed_flight_is_never_replaced_even_with_force(tmp_path, capsys,
                                                           kinematic_reference):
    out = tmp_path / "run"
    _cut(kinematic_reference, out, 4, 5)
    before = _files(out)
    for force in ([], ["--force"]):
        assert main([*KINEMATIC, "--out", str(out), *force]) == 2
        lines = capsys.readouterr().err.splitlines()
        assert lines == [f"bopomdp: error: {out} holds a flight that did not finish (it "
                         f"stopped before writing summary.json): continue it with --resume "
                         f"{out}, or choose another --out"]
        assert _files(out) == before
    # It resumes to the uninterrupted flight.
    assert main(["fly", "--resume", str(out), "--rerun", "off", "--quiet"]) == 0
    capsys.readouterr()
    assert_same_flight(out, kinematic_reference)


def test_resume_errors(tmp_path):
    with pytest.raises(ResumeError):
        load_resume(tmp_path / "missing")
    (tmp_path / "steps.csv").write_text("step,what\n")
    with pytest.raises(ResumeError, match="unexpected header"):
        load_resume(tmp_path)


def _telemetry_by_row(path: Path) -> list[dict[str, int]]:
    """steps.csv's telemetry_rejected column, row by row ({} where empty)."""
    with path.open(newline="") as fh:
        return [json.loads(r["telemetry_rejected"] or "{}") for r in csv.DictReader(fh)]


def _summed(counts: list[dict[str, int]]) -> dict[str, int]:
    total: dict[str, int] = {}
    for c in counts:
        for k, v in c.items():
            total[k] = total.get(k, 0) + v
    return total


def test_a_mavlink_flight_resumes_from_its_own_run_json(tmp_path, capsys, monkeypatch):
    """A real vehicle is not replayed: the resumed flight takes off again, flies to the last
    logged pose and goes on; the belief and the counts are the log's, the telemetry the
    link refused included (steps.csv logs it a step at a time). The vehicle is the twin's
    MAVLink SITL (5x real time) the MAVLink tests fly; its rangefinder reports invalid
    readings from 5 vehicle s after each arming (take-off ~3 s, a 1 s hold, ~1.2 s an
    action): the second step of each session sees them."""
    (tmp_path / "m.toml").write_text("iterations = 30\nstart = [0.0, 0.0, 0.0]\n")
    out = tmp_path / "run"
    with sitl_process("--speed", "5", "--start", "0,0", "--range-fault", "invalid@5") as port:
        link = f"mavlink://127.0.0.1:{port}"
        stop_flights_after(monkeypatch, 2)
        assert main(["fly", "--link", link, "--steps", "4", "--config", str(tmp_path / "m.toml"),
                     "--rerun", "off", "--quiet", "--out", str(out), "--link-timeout", "5",
                     "--time-limit", "3600"]) == 0
        monkeypatch.undo()
        assert json.loads((out / "run.json").read_text())["link"] == link
        first = (out / "observations.csv").read_text().splitlines()
        first_refused = _summed(_telemetry_by_row(out / "steps.csv"))
        assert first_refused.get("range_invalid", 0) > 0  # the first session's, logged
        assert main(["fly", "--resume", str(out), "--rerun", "off", "--quiet",
                     "--link-timeout", "5", "--link", link]) == 0
    capsys.readouterr()
    final = (out / "observations.csv").read_text().splitlines()
    assert final[:len(first)] == first  # append-only
    # Every DISTANCE_SENSOR message of each step's flight (25 Hz, a second or more a step).
    steps_logged = [line.split(",")[0] for line in final[1:]]
    assert [steps_logged.count(str(k)) >= 20 for k in (1, 2, 3, 4)] == [True] * 4
    with (out / "steps.csv").open() as fh:
        assert [int(r["step"]) for r in csv.DictReader(fh)] == [0, 1, 2, 3, 4]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["steps_flown"] == 4
    with (out / "observations.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert summary["observations"] == sum(r["accepted"] == "1" for r in rows)
    assert summary["rejected"] == {r: sum(row["reason"] == r for row in rows)
                                   for r in summary["rejected"]}
    # The telemetry refused over the whole flight: both sessions' rows, the first's kept.
    telemetry = summary["telemetry_rejected"]
    assert telemetry == _summed(_telemetry_by_row(out / "steps.csv"))
    assert telemetry["range_invalid"] > first_refused["range_invalid"]  # the second's too


@pytest.mark.parametrize("version", ["V1", "V2"])
def test_an_older_steps_log_resumes_in_its_own_columns(tmp_path, capsys, kinematic_reference,
                                                       version):
    """A steps.csv written before the chosen turn was logged (STEP_COLUMNS_V2), or before the
    telemetry refusals were too (STEP_COLUMNS_V1), is read (counting none) and continued in
    its own columns; the flight is the same one (the five offered actions need no turn)."""
    from flight.mission import logs

    old = getattr(logs, f"STEP_COLUMNS_{version}")
    out = tmp_path / "run"
    _kill_after(KINEMATIC, out, 4)
    with (out / "steps.csv").open(newline="") as fh:
        rows = list(csv.reader(fh))
    assert tuple(rows[0]) == logs.STEP_COLUMNS
    with (out / "steps.csv").open("w", newline="") as fh:  # as the older version wrote it
        csv.writer(fh).writerows(r[:len(old)] for r in rows)
    if version == "V1":
        assert load_resume(out).telemetry_rejected == {}
    assert main(["fly", "--resume", str(out), "--rerun", "off", "--quiet"]) == 0
    capsys.readouterr()
    with (out / "steps.csv").open(newline="") as fh:
        resumed = list(csv.reader(fh))
    assert tuple(resumed[0]) == old
    assert {len(r) for r in resumed} == {len(old)}
    reference = _steps_without_wall_times(kinematic_reference / "steps.csv")
    assert _steps_without_wall_times(out / "steps.csv") == [
        {k: v for k, v in r.items() if k in old} for r in reference]
    assert _summary(out) == _summary(kinematic_reference)


# Continuous planners fly turns between the offered ones (a 2-step look-ahead keeps them
# quick); the widened tree as the README's best variant flies it (+-90 seeded with the five).
CONTINUOUS = {
    "myopic-continuous": ["--planner", "myopic-continuous"],
    "bopomdp-continuous": ["--planner", "bopomdp-continuous", "--max-turn-deg", "90",
                           "--discrete-turn-deg", "60", "--widen-k", "2"],
}


@pytest.mark.parametrize("planner", list(CONTINUOUS))
def test_a_continuous_planners_flight_resumes_to_the_uninterrupted_files(tmp_path, capsys,
                                                                         planner):
    """A continuous planner's turn is not one of the offered actions: the replay flies the
    logged turn (steps.csv's action_turn), not the offered action nearest its end, so the
    flight resumed after a kill is the uninterrupted one."""
    argv = [*KINEMATIC, *CONTINUOUS[planner]]
    reference = tmp_path / "reference"
    assert main([*argv, "--out", str(reference)]) == 0
    capsys.readouterr()
    with (reference / "steps.csv").open(newline="") as fh:
        turns = [float(r["action_turn"]) for r in list(csv.DictReader(fh))[1:]]
    offered = np.radians([-60.0, -30.0, 0.0, 30.0, 60.0])
    # the case this is about: before the cut at step 6, turns no offered action makes
    assert any(np.min(np.abs(offered - t)) > 1e-9 for t in turns[:6]), turns
    out = tmp_path / "run"
    _cut(reference, out, 6, 7)
    assert main(["fly", "--resume", str(out), "--rerun", "off", "--quiet"]) == 0
    assert "warning" not in capsys.readouterr().err
    assert_same_flight(out, reference)


def test_the_telemetry_counts_are_summed_from_every_row(tmp_path):
    """load_resume sums steps.csv's telemetry_rejected column over every row (start row
    included): the counts a resumed flight's summary goes on from."""
    from flight.mission.logs import ObservationLog, StepLog
    from planner.actions import Pose

    ObservationLog(tmp_path / "observations.csv").close()  # a flight opens both logs
    log = StepLog(tmp_path / "steps.csv")
    log.write(0, Pose(0.0, 0.0, 0.0), telemetry_rejected={"pose": 2})
    log.write(1, Pose(1.0, 0.0, 0.0), 1.0, 1.0, 0.1, 0, Pose(1.0, 0.0, 0.0), None, None, 0.0,
              {"pose": 1, "range_invalid": 5})
    log.write(2, Pose(2.0, 0.0, 0.0), 1.0, 2.0, 0.1, 0, Pose(2.0, 0.0, 0.0), None, None, 0.0,
              {})
    log.close()
    assert load_resume(tmp_path).telemetry_rejected == {"pose": 3, "range_invalid": 5}
    text = (tmp_path / "steps.csv").read_text()
    negative = text.replace('""range_invalid"": 5', '""range_invalid"": -5')
    (tmp_path / "steps.csv").write_text(negative)
    with pytest.raises(ResumeError, match="telemetry_rejected is not counts"):
        load_resume(tmp_path)
