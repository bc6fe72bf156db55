"""A full disk and a missing viewer cost no more than they must (issue 17): a recording that
cannot be written or sent costs only itself, a log the disk refuses stops the flight as a
failsafe with every row written before intact. The disk is filled by a file-size limit
(RLIMIT_FSIZE) in a child `bopomdp`: a write past it fails with EFBIG, as on a full disk."""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
import trimesh

from flight.cli import main
from flight.exits import EXIT_PARTIAL, EXIT_SAFE_STOP
from flight.mission.logs import SCREENED_COLUMNS
from flight.output.recorder import viewer_executable
from tests.support import (
    beside_children,
    free_tcp_port,
    limited_bopomdp,
    sitl_process,
    small_mission,
)

RESULTS = ("summary.json", "reconstruction.ply", "belief.png")


def _fly_args(tmp_path, out: str, *extra: str, steps: int = 3,
              config: str | None = None) -> list[str]:
    """`bopomdp fly` of the small mission; `config`: the mission file already written
    (flights run at once must not rewrite the file another is reading)."""
    return ["fly", "--link", "kinematic", "--steps", str(steps), "--config",
            config or small_mission(tmp_path), "--out", str(tmp_path / out), *extra]


def _fly(tmp_path, out: str, *extra: str, steps: int = 3, file_size: int = 0,
         config: str | None = None):
    """_fly_args's flight in a child whose files may not grow past `file_size` bytes."""
    return limited_bopomdp(_fly_args(tmp_path, out, *extra, steps=steps, config=config),
                           file_size=file_size)


def _one_line(stderr: str) -> str:
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1, stderr
    assert lines[0].startswith("bopomdp: error: "), stderr
    return lines[0]


def _results_are_whole(run, steps: int) -> None:
    """summary.json, reconstruction.ply and belief.png exist and read back, for `steps`."""
    summary = json.loads((run / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["steps_flown"] == steps
    mesh = trimesh.load(run / "reconstruction.ply", process=False)
    assert len(mesh.vertices) == summary["config"]["grid"] ** 2
    assert (run / "belief.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_full_disk_while_recording_costs_only_the_recording(tmp_path):
    # 200 kB: more than summary.json (2 kB), the mesh (100 kB) and the picture (90 kB), less
    # than the recording of three steps (800 kB uncapped).
    cap = 200_000
    done = _fly(tmp_path, "run", file_size=cap)
    assert done.returncode == EXIT_PARTIAL, done.stderr
    line = _one_line(done.stderr)
    assert "writing flight.rrd: File too large (EFBIG)" in line  # the OS's error, named
    assert "summary.json" in line and "kept" in line  # what the folder holds
    run = tmp_path / "run"
    _results_are_whole(run, 3)
    assert (run / "flight.rrd").stat().st_size <= cap


def test_a_viewer_that_is_not_there_costs_only_the_recording(tmp_path):
    port = free_tcp_port()  # nothing listens on it
    done = _fly(tmp_path, "run", "--rerun", "connect", f"rerun+http://127.0.0.1:{port}/proxy")
    assert done.returncode == EXIT_PARTIAL, done.stderr
    line = _one_line(done.stderr)  # no traceback of the recorder's child, no rerun log
    assert f"127.0.0.1:{port}" in line and "Connection refused (ECONNREFUSED)" in line
    _results_are_whole(tmp_path / "run", 3)


def test_a_viewer_that_dies_mid_flight_costs_only_the_recording(tmp_path):
    # A real rerun gRPC server (the viewer's, headless), killed once the flight is under way.
    port = free_tcp_port()
    # `rerun` is a Python wrapper that runs the viewer binary: its own process group, so
    # that the kill reaches the binary too.
    viewer = subprocess.Popen([str(viewer_executable()), "--serve-grpc", "--port", str(port)],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                              start_new_session=True)
    try:
        for line in viewer.stdout:
            if "Listening for gRPC connections" in line:
                break
        else:
            raise AssertionError("the rerun server did not start")
        fly = subprocess.Popen([sys.executable, "-m", "flight.cli", "fly", "--link",
                                "kinematic", "--steps", "40", "--config",
                                small_mission(tmp_path), "--out", str(tmp_path / "run"),
                                "--rerun", "connect", f"rerun+http://127.0.0.1:{port}/proxy"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        while not _connected_to(port):  # the recorder has reached the viewer
            assert fly.poll() is None, fly.communicate()
            time.sleep(0.05)
    finally:
        os.killpg(viewer.pid, signal.SIGKILL)
        viewer.communicate()
    _, err = fly.communicate(timeout=600)
    assert fly.returncode == EXIT_PARTIAL, err
    line = _one_line(err)
    assert f"127.0.0.1:{port}" in line and "kept" in line
    assert "cannot start" not in line  # it had started: the viewer died under it
    _results_are_whole(tmp_path / "run", 40)


def _connected_to(port: int) -> bool:
    """Whether a TCP connection to 127.0.0.1:`port` is established (/proc/net/tcp: the
    remote address column, state 01)."""
    with open("/proc/net/tcp") as fh:
        rows = [line.split() for line in fh.readlines()[1:]]
    return any(row[2].endswith(f":{port:04X}") and row[3] == "01" for row in rows)


def _rows(path) -> list[list[str]]:
    with path.open(newline="") as fh:
        return list(csv.reader(fh))


def test_a_full_observation_log_is_a_failsafe_that_keeps_every_row(tmp_path):
    # The oracle: the same flight with room, whose logs the capped one's must begin with.
    # 1.6 kB: the header and two steps' readings (about 700 B a step), not the third.
    # The capped flight, a child, flies while this process flies the uncapped one.
    config = small_mission(tmp_path)
    full, (done,) = beside_children(
        lambda: main(_fly_args(tmp_path, "full", "--rerun", "off", steps=5, config=config)),
        lambda: _fly(tmp_path, "capped", "--rerun", "off", steps=5, file_size=1600,
                     config=config))
    assert full == 0
    assert done.returncode == EXIT_SAFE_STOP, done.stderr
    line = _one_line(done.stderr)
    assert "failsafe disk_full" in line and "File too large (EFBIG)" in line
    assert "landed" in line and "--resume" in line
    capped = _rows(tmp_path / "capped" / "observations.csv")
    assert capped[0] == list(SCREENED_COLUMNS)
    assert all(len(row) == len(SCREENED_COLUMNS) for row in capped)  # no torn row
    steps = sorted({int(row[0]) for row in capped[1:]})
    assert steps and steps[-1] < 5  # the flight stopped early ...
    assert capped == _rows(tmp_path / "full" / "observations.csv")[:len(capped)]  # ... intact
    # steps.csv holds no step whose readings the log lost.
    flown = [int(row[0]) for row in _rows(tmp_path / "capped" / "steps.csv")[1:]]
    assert flown == list(range(len(flown))) and flown[-1] <= steps[-1]


def test_a_full_log_on_mavlink_holds_then_lands_the_vehicle(tmp_path):
    stats = tmp_path / "sitl.json"
    with sitl_process("--speed", "5", "--start", "0,0", "--stats", str(stats)) as port:
        done = limited_bopomdp(["fly", "--link", f"mavlink://127.0.0.1:{port}", "--steps", "8",
                                "--config", small_mission(tmp_path, start=[0.0, 0.0, 0.0]),
                                "--rerun", "off", "--quiet", "--link-timeout", "5", "--out",
                                str(tmp_path / "run")], file_size=1600)
    assert done.returncode == EXIT_SAFE_STOP, done.stderr
    line = _one_line(done.stderr)
    assert "failsafe disk_full" in line and "landed" in line
    capped = _rows(tmp_path / "run" / "observations.csv")
    assert all(len(row) == len(SCREENED_COLUMNS) for row in capped)
    assert {int(row[0]) for row in capped[1:]} < set(range(1, 9))  # stopped early
    # The vehicle was told to land (MAV_CMD_NAV_LAND, 21), the failsafes' own path.
    assert any(c[1] == 21 for c in json.loads(stats.read_text())["command_log"])


def _without(rows: list[list[str]], columns: tuple[str, ...]) -> list[list[str]]:
    """CSV rows without the named columns (header first)."""
    keep = [i for i, name in enumerate(rows[0]) if name not in columns]
    return [[row[i] for i in keep] for row in rows]


def test_a_full_step_log_is_a_failsafe_that_keeps_every_row(tmp_path):
    # One reading an action (~95 B of observations.csv) against a ~500 B steps.csv row
    # (the planner's random state, the belief's): steps.csv is the log that fills.
    config = small_mission(tmp_path, samples_per_action=1)
    fly = ["fly", "--link", "kinematic", "--steps", "5", "--config", config, "--rerun", "off",
           "--quiet"]
    # 1.6 kB: the header, the start row and two steps' rows (~1.3 kB), not a third.
    # The capped flight, a child, flies while this process flies the uncapped one.
    full, (done,) = beside_children(
        lambda: main([*fly, "--out", str(tmp_path / "full")]),
        lambda: limited_bopomdp([*fly, "--out", str(tmp_path / "capped")], file_size=1600))
    assert full == 0
    assert done.returncode == EXIT_SAFE_STOP, done.stderr
    line = _one_line(done.stderr)
    assert "failsafe disk_full" in line and "writing steps.csv: File too large (EFBIG)" in line
    assert "landed" in line and "--resume" in line
    wall = ("planning_time_s", "fit_time_s")  # this machine's times, not the flight's
    capped = _rows(tmp_path / "capped" / "steps.csv")
    reference = _rows(tmp_path / "full" / "steps.csv")
    assert all(len(row) == len(capped[0]) for row in capped)  # no torn row
    assert 1 < len(capped) - 1 < 5  # stopped early, after a step or more
    assert _without(capped, wall) == _without(reference, wall)[:len(capped)]  # intact
    # The refused step's readings were logged before its row: kept, as the full flight's.
    readings = _rows(tmp_path / "capped" / "observations.csv")
    assert readings == _rows(tmp_path / "full" / "observations.csv")[:len(readings)]
    assert int(readings[-1][0]) == len(capped) - 1  # the step whose row was refused
    # With room again, --resume flies the rest: the uninterrupted flight's files.
    assert main(["fly", "--resume", str(tmp_path / "capped"), "--rerun", "off",
                 "--quiet"]) == 0
    assert ((tmp_path / "capped" / "observations.csv").read_bytes()
            == (tmp_path / "full" / "observations.csv").read_bytes())
    assert _without(_rows(tmp_path / "capped" / "steps.csv"), wall) == _without(reference, wall)


EXPERIMENT = ["experiment", "--trials", "2", "--steps", "3", "--workers", "1", "--quiet"]
EXPERIMENT_FILES = ("trials.csv", "trial_metrics.csv", "table1.md")  # no wall times in them


def _records(path) -> list[dict]:
    """results/trials.jsonl's records without their wall times."""
    records = [json.loads(line) for line in path.read_text().splitlines()]
    return [{k: v for k, v in r.items() if k != "planning_time_s"} for r in records]


def test_a_full_disk_stops_an_experiment_safely_and_it_resumes(tmp_path):
    """A results log the disk refuses: the experiment stops (exit EXIT_SAFE_STOP), the log
    holds whole records of the runs finished before, one line says how to resume; resumed
    with room, the files are the uninterrupted run's. One worker: records in job order."""
    from flight.exits import EXIT_SAFE_STOP

    # 3 kB: config.json (1.2 kB) and two or three ~750 B records, not all ten. Then 10 kB:
    # the whole log (7.4 kB) and trials.csv (3 kB), not summary.json (14 kB).
    caps = {3000: ("results/trials.jsonl", True), 10_000: ("summary.json", False)}
    outs = {cap: tmp_path / f"capped{cap}" for cap in caps}
    # The capped experiments, children, run while this process runs the uncapped one.
    full, capped = beside_children(
        lambda: main([*EXPERIMENT, "--out", str(tmp_path / "full")]),
        *(lambda cap=cap: limited_bopomdp([*EXPERIMENT, "--out", str(outs[cap])],
                                          file_size=cap) for cap in caps))
    assert full == 0
    reference = _records(tmp_path / "full" / "results" / "trials.jsonl")
    assert len(reference) == 10  # five planners, two trials
    for (cap, (name, stopped)), done in zip(caps.items(), capped, strict=True):
        out = outs[cap]
        assert done.returncode == EXIT_SAFE_STOP, done.stderr
        line = _one_line(done.stderr)
        assert f"writing {name}" in line and "File too large (EFBIG)" in line, line
        assert f"--resume {out}" in line and "Traceback" not in done.stderr
        log = (out / "results" / "trials.jsonl").read_text()
        assert log.endswith("\n")  # whole up to its last record
        records = _records(out / "results" / "trials.jsonl")
        assert records == reference[:len(records)] and records  # what ran is kept
        assert (len(records) < len(reference)) == stopped
    for out in outs.values():  # resumed with room
        assert main(["experiment", "--resume", str(out), "--quiet"]) == 0
        for file in EXPERIMENT_FILES:
            assert (out / file).read_bytes() == (tmp_path / "full" / file).read_bytes(), file


@pytest.fixture
def failing_disk(tmp_path):
    """(folder, trigger): a 32 MB ext4 filesystem on a loop device mounted errors=remount-ro,
    and its sysfs trigger_fs_error, a write to which makes the kernel remount it read-only
    at once, as after a disk error (ext4's default on many systems). Needs root and loop
    devices; skipped without them (RLIMIT_FSIZE, the other tests' disk, cannot make EROFS)."""
    if os.geteuid() != 0 or not shutil.which("mkfs.ext4") or not shutil.which("losetup"):
        pytest.skip("a read-only remount needs root, mkfs.ext4 and losetup")
    image, folder = tmp_path / "disk.img", tmp_path / "disk"
    folder.mkdir()
    with image.open("wb") as fh:
        fh.truncate(32 << 20)
    made = subprocess.run(["mkfs.ext4", "-q", "-F", str(image)], capture_output=True)
    mounted = made.returncode == 0 and subprocess.run(
        ["mount", "-o", "loop,errors=remount-ro", str(image), str(folder)],
        capture_output=True).returncode == 0
    if not mounted:
        pytest.skip("no loop device to mount an ext4 image on")
    try:
        device = subprocess.run(["losetup", "-j", str(image)], capture_output=True, text=True,
                                check=True).stdout.split(":")[0]
        yield folder, Path(f"/sys/fs/ext4/{Path(device).name}/trigger_fs_error")
    finally:
        subprocess.run(["umount", str(folder)], check=False)


def test_a_disk_turned_read_only_mid_flight_is_the_full_disk_failsafe(tmp_path, failing_disk):
    # It was a plain OSError: one line "steps.csv: Read-only file system", exit 2, and the
    # vehicle held, then left to the link's close instead of landed.
    folder, trigger = failing_disk
    fly = ["fly", "--link", "kinematic", "--steps", "8", "--config", small_mission(tmp_path),
           "--rerun", "off", "--quiet"]
    run = folder / "run"
    # The uninterrupted flight, the oracle, flies meanwhile in a child of its own.
    with ThreadPoolExecutor(1) as pool:
        uninterrupted = pool.submit(limited_bopomdp, [*fly, "--out", str(tmp_path / "full")])
        proc = subprocess.Popen([sys.executable, "-m", "flight.cli", *fly, "--out", str(run)],
                                cwd=Path(__file__).resolve().parents[1],
                                stderr=subprocess.PIPE, text=True)
        while len(_rows(run / "steps.csv") if (run / "steps.csv").exists() else []) < 3:
            assert proc.poll() is None, proc.stderr.read()  # the event: two steps logged
            time.sleep(0.01)
        trigger.write_text("test_full_disk: read-only mid-flight\n")
        err = proc.communicate()[1]
        full = uninterrupted.result()
    assert full.returncode == 0, full.stderr
    assert proc.returncode == EXIT_SAFE_STOP, err
    line = _one_line(err)
    # The kernel's remount meets the flight's next write as EROFS, or (the journal aborted
    # under an open file) its fsync as EIO: which one depends on where the flight was.
    # Its failsafe is named for what refused: not disk_full (nothing to delete would help).
    assert (("failsafe disk_read_only" in line and "Read-only file system (EROFS)" in line)
            or ("failsafe disk_error" in line and "Input/output error (EIO)" in line)), line
    assert "disk_full" not in line and "full disk" not in line, line
    assert "landed" in line and "kept" in line and "once the disk takes writes again" in line
    # Every row written before is whole, and --resume of a copy on a good disk flies the
    # rest: the uninterrupted flight's files.
    copy = tmp_path / "copy"
    shutil.copytree(run, copy)
    wall = ("planning_time_s", "fit_time_s")
    reference = _rows(tmp_path / "full" / "steps.csv")
    assert _without(_rows(copy / "steps.csv"), wall) == _without(
        reference, wall)[:len(_rows(copy / "steps.csv"))]
    resumed = limited_bopomdp(["fly", "--resume", str(copy), "--rerun", "off", "--quiet"])
    assert resumed.returncode == 0, resumed.stderr
    assert ((copy / "observations.csv").read_bytes()
            == (tmp_path / "full" / "observations.csv").read_bytes())
    assert _without(_rows(copy / "steps.csv"), wall) == _without(reference, wall)
