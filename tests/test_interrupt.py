"""Ctrl-C at any moment (issue 17): at most two lines, exit status 130, what was written
kept, no child left. The SIGINT goes to the command's whole process group, as a terminal's
Ctrl-C does (its children get it too), at moments chosen by events: the command's children
appearing in /proc (worker start-up), its first progress line (mid-flight, mid-experiment),
or the very start of each of its processes (a hook in multiprocessing's process start)."""

from __future__ import annotations

import csv
import json
import os
import re
import signal
import subprocess
import sys
import time

import pytest

from flight.exits import EXIT_INTERRUPTED
from flight.interrupt import INTERRUPTED
from tests.support import alive, descendants, small_mission

GUARD_S = 300.0  # against a hang only: the machine's two cores are shared
PROGRESS = re.compile(r"(step +\d+/\d+: |experiment: \d+/\d+ runs)")


def _as_under_a_terminal() -> None:
    """In the child before exec: SIGINT at its default and unblocked, as a shell gives a
    foreground command. A runner started in the background (`cmd &` in a script, nohup)
    ignores SIGINT, and a command that starts with SIGINT ignored rightly keeps ignoring
    it, so without this the Ctrl-C these tests send would never arrive."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, [signal.SIGINT])


def _popen(argv: list[str], cwd) -> subprocess.Popen:
    return subprocess.Popen(argv, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, start_new_session=True,  # its own group, as under a
                            preexec_fn=_as_under_a_terminal)    # terminal


def _start(args: list[str], cwd) -> subprocess.Popen:
    return _popen([sys.executable, "-m", "flight.cli", *args], cwd)


def _after_children(proc: subprocess.Popen, count: int) -> set[int]:
    """Wait until `proc` has started `count` processes (polling /proc); their pids. The
    event is the start, or the command's end, which fails: no wall-clock bound."""
    while len(descendants(proc.pid)) < count:
        assert proc.poll() is None, "the command ended before starting its children"
        time.sleep(0.01)
    return descendants(proc.pid)


def _after_line(proc: subprocess.Popen, prefix: str) -> set[int]:
    """Wait for the first output line starting with `prefix`; the children then."""
    for line in proc.stdout:
        if line.startswith(prefix):
            return descendants(proc.pid)
    raise AssertionError(f"the command ended before printing {prefix!r}")


def _interrupt(proc: subprocess.Popen, children: set[int]) -> list[str]:
    """Ctrl-C the group; check the exit and that no child lives on; the lines printed."""
    os.killpg(proc.pid, signal.SIGINT)
    rest, _ = proc.communicate(timeout=GUARD_S)
    lines = [line for line in rest.splitlines()
             if line.strip() and not PROGRESS.match(line)]  # progress still in the pipe
    assert proc.returncode == EXIT_INTERRUPTED, rest
    assert "Traceback" not in rest and "KeyboardInterrupt" not in rest, rest
    assert 1 <= len(lines) <= 2 and lines[-1] == INTERRUPTED, rest
    deadline = time.monotonic() + GUARD_S
    while any(alive(pid) for pid in children) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(alive(pid) for pid in children), "children outlived the Ctrl-C"
    return lines


def test_ctrl_c_while_a_flights_recorder_starts(tmp_path):
    proc = _start(["fly", "--link", "kinematic", "--steps", "3", "--config",
                   small_mission(tmp_path), "--out", "run"], tmp_path)
    _interrupt(proc, _after_children(proc, 1))
    _whole_rows(tmp_path / "run" / "observations.csv")  # the flight may have begun meanwhile


def _whole_rows(path) -> list[dict]:
    """observations.csv's rows, every one whole (none if the file is not there)."""
    if not path.exists():
        return []
    with path.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert all(None not in r.values() for r in rows), "a torn row"
    return rows


# A Ctrl-C at the moment a module is imported: the command's own process signals itself
# from an import hook (sitecustomize on PYTHONPATH), the event being the import.
SIGINT_AT_IMPORT = """
import os, signal, sys
class _AtImport:
    fired = False
    def find_spec(self, name, path=None, target=None):
        if name == os.environ.get("SIGINT_AT_IMPORT") and not _AtImport.fired:
            _AtImport.fired = True
            os.kill(os.getpid(), signal.SIGINT)
        return None
sys.meta_path.insert(0, _AtImport())
"""


def test_ctrl_c_while_the_planners_scipy_loads(tmp_path):
    """scipy's imports (the planner's, loaded when it is made) run numpy.f2py's import
    through code from a string; a KeyboardInterrupt raised in there left CPython marked as
    stopped by an unhandled one, and the command, having said `bopomdp: interrupted`,
    killed itself with SIGINT at exit (status -2, not 130). They load with the signals
    held now (flight.mission.build.load_numerics)."""
    (tmp_path / "hook").mkdir()
    (tmp_path / "hook" / "sitecustomize.py").write_text(SIGINT_AT_IMPORT)
    env = dict(os.environ, SIGINT_AT_IMPORT="numpy.f2py",
               PYTHONPATH=os.pathsep.join([str(tmp_path / "hook"),
                                           *filter(None, [os.environ.get("PYTHONPATH")])]))
    done = subprocess.run([sys.executable, "-m", "flight.cli", "fly", "--link", "kinematic",
                           "--steps", "3", "--rerun", "off", "--quiet", "--out", "run"],
                          cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=GUARD_S, preexec_fn=_as_under_a_terminal)
    assert done.returncode == EXIT_INTERRUPTED, (done.returncode, done.stderr)
    assert done.stderr.strip().splitlines() == [INTERRUPTED], done.stderr


def test_ctrl_c_mid_flight_keeps_the_steps_flown(tmp_path):
    proc = _start(["fly", "--link", "kinematic", "--steps", "200", "--config",
                   small_mission(tmp_path), "--out", "run"], tmp_path)
    _interrupt(proc, _after_line(proc, "step   1/"))
    rows = _whole_rows(tmp_path / "run" / "observations.csv")
    assert "1" in {r["step"] for r in rows}  # step 1 finished before the Ctrl-C: kept


def test_ctrl_c_while_an_experiments_workers_start(tmp_path):
    proc = _start(["experiment", "--trials", "4", "--steps", "10", "--workers", "2",
                   "--out", "exp"], tmp_path)
    _interrupt(proc, _after_children(proc, 3))  # two workers and the resource tracker


def test_ctrl_c_mid_experiment_keeps_the_finished_runs(tmp_path):
    proc = _start(["experiment", "--trials", "4", "--steps", "10", "--workers", "2",
                   "--out", "exp"], tmp_path)
    lines = _interrupt(proc, _after_line(proc, "experiment: 1/"))
    assert "--resume exp" in lines[0]
    records = [json.loads(line) for line in
               (tmp_path / "exp" / "results" / "trials.jsonl").read_text().splitlines()]
    assert records and all("planner" in r for r in records)


# `bopomdp ARGS` with multiprocessing's process start (util.spawnv_passfds: the resource
# tracker's, each pool worker's, the recorder's) wrapped: the START-th start Ctrl-Cs the
# command's group (its own session) just BEFORE or AFTER the fork, so the signal lands in
# the milliseconds a process is being started, at each start in turn: an event, no timing.
CTRL_C_AT_START = """
import os, signal, sys
from multiprocessing import util
start, when, calls, real = int(sys.argv[1]), sys.argv[2], [0], util.spawnv_passfds
def spawn(*args):
    calls[0] += 1
    if calls[0] == start and when == "before":
        os.killpg(0, signal.SIGINT)
    pid = real(*args)
    if calls[0] == start and when == "after":
        os.killpg(0, signal.SIGINT)
    return pid
util.spawnv_passfds = spawn
from flight.cli import main
sys.exit(main(sys.argv[3:]))
"""


@pytest.mark.parametrize("when", ["before", "after"])
@pytest.mark.parametrize("command, starts", [
    (["experiment", "--trials", "2", "--steps", "3", "--workers", "2"], 3),
    (["fly", "--link", "kinematic", "--steps", "3"], 2),
])
def test_one_ctrl_c_while_any_process_starts_ends_the_command(tmp_path, command, starts,
                                                               when):
    """The starts: the resource tracker, then the experiment's two workers or the flight's
    recorder. Every Ctrl-C ends the command (it used to be dropped while a worker started:
    the experiment then ran to the end)."""
    if command[0] == "fly":
        command = [*command, "--config", small_mission(tmp_path)]
    for start in range(1, starts + 1):
        proc = _popen([sys.executable, "-c", CTRL_C_AT_START, str(start), when,
                       *command, "--out", f"run{start}"], tmp_path)
        out, _ = proc.communicate(timeout=GUARD_S)
        children = descendants(proc.pid)  # none should be left: the group's are checked
        assert proc.returncode == EXIT_INTERRUPTED, f"start {start} {when}: {out}"
        assert "Traceback" not in out and "KeyboardInterrupt" not in out, out
        lines = [line for line in out.splitlines()
                 if line.strip() and not PROGRESS.match(line)]
        assert 1 <= len(lines) <= 2 and lines[-1] == INTERRUPTED, out
        assert not children, children
        _no_process_left_in_group(proc.pid)


def _no_process_left_in_group(pgid: int) -> None:
    """Wait (polling /proc, a guard against a hang only) until no process of the process
    group `pgid` lives: the command's children, re-parented once it exited, included."""
    deadline = time.monotonic() + GUARD_S
    while time.monotonic() < deadline:
        left = [pid for pid in map(int, filter(str.isdigit, os.listdir("/proc")))
                if alive(pid) and _pgid(pid) == pgid]
        if not left:
            return
        time.sleep(0.1)
    raise AssertionError(f"processes of the interrupted command live on: {left}")


def _pgid(pid: int) -> int | None:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return int(fh.read().rpartition(")")[2].split()[3])  # field 5: pgrp
    except (OSError, ValueError, IndexError):
        return None
