"""SIGTERM and SIGHUP (`kill PID`, `timeout`, a service manager's stop, a closed terminal)
end a command as Ctrl-C does (flight.interrupt): one line, 128 + the signal, what was
written kept, no child left, and `--resume` then gives what an unkilled run gives. They
used to kill it at once: no line; and a SIGHUP to the group killed the children too, the
multiprocessing resource tracker among them, whose relaunched successor printed a KeyError
traceback for every semaphore. The signal is sent at an event: from inside the command,
right after its N-th record reached a log (flight.output.durable.AppendLog)."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time

import pytest

from tests.support import alive, descendants, sitl_vehicle, small_mission

GUARD_S = 300.0  # against a hang only
# `bopomdp ARGS` that sends itself (self) or its group (group) SIG right after the AFTER-th
# append to a log named LOG: at a record, not at a time.
SIGNAL_AT_RECORD = """
import os, signal, sys
from flight.output import durable
log, after, sig, target = sys.argv[1], int(sys.argv[2]), getattr(signal, sys.argv[3]), sys.argv[4]
real, count = durable.AppendLog.append, [0]
def append(self, text):
    real(self, text)
    if self.path.name == log:
        count[0] += 1
        if count[0] == after:
            os.killpg(0, sig) if target == "group" else os.kill(os.getpid(), sig)
durable.AppendLog.append = append
from flight.cli import main
sys.exit(main(sys.argv[5:]))
"""


def _signalled(tmp_path, log: str, after: int, sig: str, target: str,
               args: list[str]) -> tuple[int, list[str], set[int]]:
    proc = subprocess.Popen([sys.executable, "-c", SIGNAL_AT_RECORD, log, str(after), sig,
                             target, *args], cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    out, err = proc.communicate(timeout=GUARD_S)
    children = descendants(proc.pid)
    assert "Traceback" not in err and "KeyError" not in err, err
    lines = [line for line in err.splitlines() if not line.startswith("experiment: ")
             or "--resume" in line]  # progress lines aside
    return proc.returncode, lines, children


def _no_child_left(pids: set[int]) -> None:
    deadline = time.monotonic() + GUARD_S
    while any(alive(pid) for pid in pids) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(alive(pid) for pid in pids)


def _run(tmp_path, args: list[str]) -> None:
    subprocess.run([sys.executable, "-m", "flight.cli", *args], cwd=tmp_path, check=True,
                   capture_output=True, timeout=GUARD_S)


@pytest.mark.parametrize(("sig", "target"), [("SIGTERM", "self"), ("SIGHUP", "group")])
def test_a_stop_signal_mid_flight_ends_it_as_ctrl_c_and_it_resumes(tmp_path, sig, target):
    fly = ["fly", "--link", "kinematic", "--steps", "6", "--config", small_mission(tmp_path),
           "--quiet"]
    status, lines, children = _signalled(tmp_path, "steps.csv", 4, sig, target,
                                         [*fly, "--out", "run"])  # header, steps 0-2
    assert status == 128 + getattr(signal, sig), lines
    assert lines == [f"bopomdp: stopped by {sig}"], lines
    _no_child_left(children)
    assert (tmp_path / "run" / "flight.rrd").stat().st_size > 0  # the recording finished
    _run(tmp_path, ["fly", "--resume", "run", "--quiet", "--rerun", "off"])
    _run(tmp_path, [*fly, "--out", "whole", "--rerun", "off"])
    for name in ("observations.csv",):
        assert (tmp_path / "run" / name).read_bytes() == (tmp_path / "whole" / name).read_bytes()
    done, whole = (json.loads((tmp_path / d / "summary.json").read_text())
                   for d in ("run", "whole"))
    assert done["status"] == "completed"
    assert (done["rewards"], done["path"], done["rmse"]) == (whole["rewards"], whole["path"],
                                                             whole["rmse"])


def test_a_closed_terminals_sighup_mid_experiment_keeps_its_runs(tmp_path):
    exp = ["experiment", "--planners", "random,myopic", "--trials", "2", "--steps", "4",
           "--iterations", "10", "--quiet"]
    status, lines, children = _signalled(tmp_path, "trials.jsonl", 1, "SIGHUP", "group",
                                         [*exp, "--workers", "2", "--out", "exp"])
    assert status == 128 + signal.SIGHUP, lines
    assert len(lines) == 2 and "--resume exp" in lines[0], lines
    assert lines[1] == "bopomdp: stopped by SIGHUP"
    _no_child_left(children)
    _run(tmp_path, ["experiment", "--resume", "exp", "--quiet", "--workers", "1"])
    _run(tmp_path, [*exp, "--workers", "1", "--out", "whole"])  # workers change no result
    for name in ("trials.csv", "table1.md"):
        assert (tmp_path / "exp" / name).read_bytes() == (tmp_path / "whole" / name).read_bytes()


def test_sitl_writes_its_stats_on_sighup(tmp_path):
    stats = tmp_path / "stats.json"
    with sitl_vehicle("--stats", str(stats)) as (_, proc):
        proc.send_signal(signal.SIGHUP)
        assert proc.wait(timeout=GUARD_S) == 0
    assert "setpoints" in json.loads(stats.read_text())


def test_a_stop_signal_ignored_at_start_stays_ignored():
    # nohup: a SIGHUP the command was started ignoring is not its to handle.
    code = ("import signal; signal.signal(signal.SIGHUP, signal.SIG_IGN)\n"
            "from flight.interrupt import stop_signals_interrupt\n"
            "with stop_signals_interrupt():\n"
            "    assert signal.getsignal(signal.SIGHUP) is signal.SIG_IGN\n"
            "    assert signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL\n"
            "assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL\n")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=GUARD_S)


@pytest.mark.parametrize(("sig", "target", "status"), [("SIGINT", "group", 130),
                                                       ("SIGTERM", "self", 143)])
def test_an_interrupted_mavlink_flight_lands_the_vehicle(tmp_path, sig, target, status):
    # Interrupted, the mission held and closed the link: the vehicle was left hovering
    # without setpoints (to the autopilot's offboard-loss failsafe); a SIGKILL's was landed.
    stats = tmp_path / "sitl.json"
    with sitl_vehicle("--speed", "5", "--start", "0,0", "--stats", str(stats)) as (port, _):
        code, lines, children = _signalled(
            tmp_path, "steps.csv", 2, sig, target,  # the header, then step 0: airborne
            ["fly", "--link", f"mavlink://127.0.0.1:{port}", "--steps", "50", "--config",
             small_mission(tmp_path, start=[0.0, 0.0, 0.0]), "--out", "run",
             "--link-timeout", "5", "--quiet", "--rerun", "off"])
        assert code == status, lines
        _no_child_left(children)
    commands = [c[1] for c in json.loads(stats.read_text())["command_log"]]
    assert 21 in commands, commands  # MAV_CMD_NAV_LAND


def test_sigterm_to_an_experiment_on_ray_is_ours_not_rays(tmp_path):
    # ray.init set SIGTERM to a bare sys.exit(15), and Ray's C++ core printed six lines of
    # "*** SIGTERM received ...": exit 15, no resume hint.
    sig, target = "SIGTERM", "self"
    import ray  # noqa: F401 (the 'cluster' extra, which `make test` installs: never skipped)
    status, lines, children = _signalled(
        tmp_path, "trials.jsonl", 1, sig, target,
        ["experiment", "--executor", "ray", "--workers", "1", "--planners", "random",
         "--trials", "3", "--steps", "3", "--quiet", "--out", "exp"])
    assert status == 128 + getattr(signal, sig), lines
    assert len(lines) == 2 and "--resume exp" in lines[0], lines
    assert lines[1] == f"bopomdp: stopped by {sig}"
    _no_child_left(children)  # the private Ray's processes


def test_a_stop_signal_a_library_turned_into_a_plain_keyboardinterrupt_is_still_named():
    # Ray's C++ wait turns whatever a signal handler raised into a plain KeyboardInterrupt:
    # a SIGHUP to an experiment on Ray said "bopomdp: interrupted", status 130.
    from flight.interrupt import Terminated, as_stop_signal, stop_signals_interrupt

    with pytest.raises(KeyboardInterrupt) as info:
        with stop_signals_interrupt():
            try:
                signal.raise_signal(signal.SIGHUP)  # the handler runs before this returns
            except Terminated:
                raise KeyboardInterrupt from None  # what Ray's check_status raises
    stop = as_stop_signal(info.value)
    assert stop is not None and stop.status == 129 and stop.line.endswith("SIGHUP")
    with pytest.raises(KeyboardInterrupt) as info:
        with stop_signals_interrupt():
            raise KeyboardInterrupt  # a Ctrl-C, the next command in this process
    assert as_stop_signal(info.value) is None


def test_deferred_holds_each_signal_until_the_block_ends():
    from flight.interrupt import Terminated, deferred, stop_signals_interrupt

    for sig, raised in ((signal.SIGTERM, Terminated), (signal.SIGHUP, Terminated),
                        (signal.SIGINT, KeyboardInterrupt)):
        reached = []
        with stop_signals_interrupt(), pytest.raises(raised):
            with deferred():
                os.kill(os.getpid(), sig)
                time.sleep(0.01)  # the handler runs at the next bytecode: long since due
                reached.append(sig)  # ...and did not raise inside the block
        assert reached == [sig]
        assert signal.getsignal(signal.SIGTERM) is not signal.SIG_IGN  # handlers restored


def test_a_signal_while_the_viewer_server_starts_leaves_no_server(monkeypatch):
    """A SIGTERM in the window inside subprocess.Popen, after the child runs and before
    its handle returns, raised there and left rerun's web-viewer server running (as it
    left Chromium, SIGTERMed as `view --screenshot` started it)."""
    from flight.interrupt import Terminated, stop_signals_interrupt
    from flight.output import web_viewer

    real, started = subprocess.Popen, []

    def popen_then_signalled(*args, **kwargs):
        proc = real(*args, **kwargs)
        started.append(proc.pid)
        os.kill(os.getpid(), signal.SIGTERM)  # the child runs; its handle not yet returned
        time.sleep(0.01)
        return proc

    monkeypatch.setattr(web_viewer.subprocess, "Popen", popen_then_signalled)
    try:
        with stop_signals_interrupt(), pytest.raises(Terminated):
            with web_viewer.served([]):  # nothing to serve: it serves until stopped
                pytest.fail("served while a SIGTERM was due")
        assert len(started) == 1
        _no_child_left(set(started))  # stopped by served's own clean-up
    finally:  # (a server the old code left: not left for the rest of the suite)
        for pid in started:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(pid, signal.SIGKILL)


def test_a_signal_while_playwrights_driver_starts_leaves_no_driver(tmp_path, monkeypatch):
    """A SIGTERM while `view --screenshot` started Playwright's driver (a Node.js process)
    raised inside sync_playwright's start, whose stop was then never registered: the driver
    was left running. The signal here comes from the driver itself, the moment Node.js
    starts (a --require'd script, before the driver answers), so it lands inside the start."""
    pytest.importorskip("playwright")
    from playwright.sync_api import sync_playwright

    from flight.interrupt import Terminated, stop_signals_interrupt
    from flight.output.web_viewer import playwright_started

    preload = tmp_path / "signal_parent.js"
    preload.write_text("process.kill(process.ppid, 'SIGTERM');\n")
    monkeypatch.setenv("NODE_OPTIONS", f"--require {preload}")  # the driver's environment
    before = descendants(os.getpid())
    with stop_signals_interrupt(), pytest.raises(Terminated):
        with playwright_started(sync_playwright):
            pytest.fail("Playwright started while a SIGTERM was due")
    left = descendants(os.getpid()) - before
    try:
        assert not left, left  # stopped before the signal was raised, not later
    finally:  # (a driver the old code left: not left for the rest of the suite)
        for pid in left:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
