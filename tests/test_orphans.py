"""Children die with their parent (issue 17): after a SIGKILL of `bopomdp experiment`'s
driver or of `bopomdp fly`, which runs no clean-up, no process they started lives on (pool
workers, multiprocessing's resource tracker, a private Ray's processes, the rerun recorder,
the MAVLink setpoint worker). Each kill is timed by an event the command prints (its first
progress line), and the children are waited for by polling /proc."""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import time

from tests.support import alive, descendants, sitl_process, small_mission

# A guard, not a measure: how long the children may take to notice (flight.lifeline checks
# every 0.5 s) and exit on a machine whose two cores are shared with other test runs.
GONE_WITHIN_S = 120.0


def _start(args: list[str], tmp_path) -> subprocess.Popen:
    """`bopomdp ARGS` with both streams on pipes (stderr merged into stdout)."""
    return subprocess.Popen([sys.executable, "-m", "flight.cli", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            cwd=tmp_path)


def _wait_for_line(proc: subprocess.Popen, prefix: str) -> None:
    seen = []
    for line in proc.stdout:
        seen.append(line)
        if line.startswith(prefix):
            return
    raise AssertionError(f"the command ended before printing {prefix!r}:\n{''.join(seen)}")


def _said_since(proc: subprocess.Popen) -> str:
    """What the pipe holds that the test has not read (not blocking: a process started
    after the children were listed may still hold it open)."""
    fd = proc.stdout.fileno()
    os.set_blocking(fd, False)
    chunks = []
    with contextlib.suppress(BlockingIOError):
        while chunk := os.read(fd, 65536):
            chunks.append(chunk)
    return b"".join(chunks).decode(errors="replace")


def _kill_and_check_children(proc: subprocess.Popen, expected: int,
                             within_s: float = GONE_WITHIN_S) -> set[int]:
    """SIGKILL `proc`; fail unless its `expected` or more children all exit (polled: the
    event is the last one gone, `within_s` a bound against a hang), saying nothing of
    leaked resources as they go. Their pids."""
    children = descendants(proc.pid)
    assert len(children) >= expected, children
    proc.kill()
    proc.wait()
    deadline = time.monotonic() + within_s
    while any(alive(pid) for pid in children) and time.monotonic() < deadline:
        time.sleep(0.2)
    survivors = {pid: open(f"/proc/{pid}/cmdline").read().replace("\0", " ")[:120]
                 for pid in children if alive(pid)}
    assert not survivors, f"children outlived their parent: {survivors}"
    # multiprocessing's resource tracker, last to go, unlinks the queues' semaphores the
    # driver could not, and printed "There appear to be 5 leaked semaphore objects to
    # clean up at shutdown" into the terminal (flight.lifeline.start_resource_tracker).
    said = _said_since(proc)
    proc.stdout.close()
    assert "leaked" not in said, said
    return children


def test_an_experiments_workers_die_with_its_driver(tmp_path):
    # Enough runs that the driver is still running after the first has finished.
    proc = _start(["experiment", "--trials", "4", "--steps", "10", "--workers", "2",
                   "--out", "exp"], tmp_path)
    _wait_for_line(proc, "experiment: ")  # a run finished: the workers are up
    _kill_and_check_children(proc, expected=3)  # two workers and the resource tracker


# Ray's agents left to themselves outlive a SIGKILLed driver by 60 s and more (they report
# the raylet's death to the dead GCS, with a 60 s timeout: measured 2 of 9 processes alive
# after 60 s). The wait is an event wait, polled; its bound, half of that, is what tells
# the reaper (every process gone within 1 s on this loaded machine) from Ray's own exit.
RAY_GONE_WITHIN_S = 30.0


def test_a_private_rays_processes_die_with_the_experiments_driver(tmp_path):
    proc = _start(["experiment", "--executor", "ray", "--trials", "4", "--steps", "10",
                   "--workers", "2", "--out", "exp"], tmp_path)
    _wait_for_line(proc, "experiment: ")  # a run finished: Ray and its workers are up
    children = descendants(proc.pid)
    names = {open(f"/proc/{pid}/cmdline").read() for pid in children if alive(pid)}
    # The GCS, the raylet, its agents, two task workers: Ray's, not only its workers.
    assert any("raylet" in n for n in names) and any("Agent" in n for n in names), names
    _kill_and_check_children(proc, expected=5, within_s=RAY_GONE_WITHIN_S)


def test_a_flights_recorder_dies_with_it(tmp_path):
    proc = _start(["fly", "--link", "kinematic", "--steps", "200", "--config",
                   small_mission(tmp_path), "--out", "run"], tmp_path)
    _wait_for_line(proc, "step   1/")
    _kill_and_check_children(proc, expected=1)


def test_the_mavlink_setpoint_worker_lands_and_dies_with_its_mission(tmp_path):
    stats = tmp_path / "sitl.json"
    with sitl_process("--speed", "5", "--start", "0,0", "--stats", str(stats)) as port:
        proc = _start(["fly", "--link", f"mavlink://127.0.0.1:{port}", "--steps", "50",
                       "--config", small_mission(tmp_path, start=[0.0, 0.0, 0.0]),
                       "--out", "run", "--link-timeout", "5"], tmp_path)
        _wait_for_line(proc, "step   1/")
        _kill_and_check_children(proc, expected=2)  # the setpoint worker and the recorder
    # Before it exited, the worker told the vehicle to land (MAV_CMD_NAV_LAND, 21): the
    # mission that would have landed it is gone.
    assert any(c[1] == 21 for c in json.loads(stats.read_text())["command_log"])
