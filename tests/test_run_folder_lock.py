"""One writer per run folder: a second process's command on a folder another holds is
refused in one line naming the holder's pid; the lock dies with its process."""

from __future__ import annotations

import fcntl
import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from flight.cli import main
from flight.output import run_folder
from flight.output.run_folder import LOCK_FILE

HOLDER = """
import sys, time
from pathlib import Path
from flight.output.run_folder import open_folder
open_folder(Path(sys.argv[1]), "x")
print("locked", flush=True)
time.sleep(600)
"""
FLY = ["fly", "--link", "kinematic", "--terrain", "two_pits", "--planner", "random",
       "--quiet", "--rerun", "off"]


@pytest.fixture
def held(tmp_path):
    """A folder whose writer lock another live process holds; yields (folder, process)."""
    folder = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-c", HOLDER, str(folder)],
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "locked"  # the event: it holds the lock
        yield folder, proc
    finally:
        proc.kill()
        proc.wait()


@pytest.mark.parametrize("argv", [
    [*FLY, "--steps", "1", "--out", "{out}"],
    [*FLY, "--steps", "1", "--out", "{out}", "--force"],
    ["experiment", "--planners", "random", "--trials", "1", "--steps", "1", "--quiet",
     "--out", "{out}"],
], ids=["fly", "fly --force", "experiment"])
def test_a_second_writer_is_refused_by_the_holders_pid(held, capsys, argv):
    folder, proc = held
    capsys.readouterr()
    assert main([a.format(out=folder) for a in argv]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"in use by another bopomdp command (pid {proc.pid})" in err
    assert sorted(p.name for p in folder.iterdir()) == [LOCK_FILE]  # nothing written


def test_fly_resume_of_a_held_folder_is_refused_and_the_lock_dies_with_its_holder(tmp_path,
                                                                                  capsys):
    folder = tmp_path / "run"
    assert main([*FLY, "--steps", "1", "--out", str(folder)]) == 0
    before = {p.name: p.read_bytes() for p in folder.iterdir() if p.name != LOCK_FILE}
    proc = subprocess.Popen([sys.executable, "-c", HOLDER, str(folder)],
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "locked"
        capsys.readouterr()
        assert main(["fly", "--resume", str(folder), "--quiet"]) == 2
        assert f"pid {proc.pid}" in capsys.readouterr().err
        after = {p.name: p.read_bytes() for p in folder.iterdir() if p.name != LOCK_FILE}
        assert after == before  # the held run untouched
    finally:
        proc.kill()
        proc.wait()
    # Killed, its lock is gone with it (the kernel drops a dead process's flock).
    assert main(["fly", "--resume", str(folder), "--quiet"]) == 0


def test_experiment_resume_of_a_held_folder_is_refused(tmp_path, capsys):
    folder = tmp_path / "exp"
    assert main(["experiment", "--planners", "random", "--trials", "1", "--steps", "1",
                 "--quiet", "--out", str(folder)]) == 0
    proc = subprocess.Popen([sys.executable, "-c", HOLDER, str(folder)],
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "locked"
        capsys.readouterr()
        assert main(["experiment", "--resume", str(folder), "--quiet"]) == 2
        assert f"pid {proc.pid}" in capsys.readouterr().err
    finally:
        proc.kill()
        proc.wait()


NEW_RUNS = pytest.mark.parametrize("command", [
    ["experiment", "--planners", "random", "--trials", "1", "--steps", "1", "--quiet"],
    ["faults", "--seeds", "1", "--steps", "1", "--fault", "range-dropout", "--quiet"],
], ids=["experiment", "faults"])


def _refused_into(folder: Path, command: list[str], capsys) -> str:
    """`command --out folder` refused in one line, every file of the folder as it was."""
    before = {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()}
    capsys.readouterr()
    assert main([*command, "--out", str(folder)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    assert {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()} == before
    return err


@NEW_RUNS
def test_a_new_run_into_another_commands_run_folder_is_refused(tmp_path, capsys, command):
    # An experiment into a finished flight's folder replaced its summary.json (and a
    # campaign mixed its tables into it), exit 0: the flight's result was lost.
    flight = tmp_path / "flight"
    assert main([*FLY, "--steps", "2", "--out", str(flight)]) == 0
    assert "holds a `bopomdp fly` run" in _refused_into(flight, command, capsys)


@NEW_RUNS
def test_a_new_run_into_a_sweeps_cell_is_refused(tmp_path, capsys, command):
    # A sweep's cell holds an experiment's files but no config.json: a new experiment there
    # replaced the cell's summary.json, trials.csv and table1.md, exit 0; a campaign mixed
    # its tables and sub-folders into it.
    sweep = tmp_path / "sweep.toml"
    sweep.write_text('terrains = ["two_pits"]\nkappas = [1]\ndepths = [1]\n'
                     'planners = ["random"]\ntrials = 1\nsteps = 1\n')
    assert main(["experiment", "--sweep", str(sweep), "--quiet", "--workers", "1", "--out",
                 str(tmp_path / "sweep")]) == 0
    (cell,) = [p for p in (tmp_path / "sweep").iterdir() if p.is_dir() and p.name != "results"]
    err = _refused_into(cell, command, capsys)
    assert "trials.csv" in err and "--resume" not in err, err
    assert not (cell / ".lock").exists()  # a refusal leaves no lock file of its own


WRITER = """
import sys
from flight.output.durable import write_atomic
for _ in range(100):
    write_atomic(sys.argv[1], sys.argv[2] * 200_000)
"""


def test_two_processes_writing_one_file_atomically_both_succeed_whole(tmp_path):
    # A file outside any run folder's lock (a --screenshot PNG, a --doc page) written by two
    # commands at once: their shared temporary was truncated and renamed under each other
    # ("No such file or directory" in 56 and 68 of 200 writes of 2 MB, and a window in which
    # one's half-written file is renamed into place).
    import subprocess
    import sys

    from tests.support import ROOT

    target = tmp_path / "shared.md"
    writers = [subprocess.Popen([sys.executable, "-c", WRITER, str(target), tag], cwd=ROOT,
                                stderr=subprocess.PIPE, text=True) for tag in "AB"]
    for proc in writers:
        err = proc.communicate()[1]
        assert proc.returncode == 0, err
    text = target.read_text()
    assert text in ("A" * 200_000, "B" * 200_000)
    assert [p.name for p in tmp_path.iterdir()] == ["shared.md"]  # no temporary left


# write_atomic killed (SIGKILL) inside it, its temporary written and fsynced, not renamed.
KILLED_WHILE_WRITING = """
import os, signal, sys
from flight.output import durable
real = os.fsync
def fsync(fd):
    real(fd)
    os.kill(os.getpid(), signal.SIGKILL)
os.fsync = fsync
durable.write_atomic(sys.argv[1], "half")
"""
# A live writer of the same file, in the middle of its write (its temporary there), until
# its stdin closes.
WRITING = """
import os, sys
from pathlib import Path
target = Path(sys.argv[1])
(target.parent / f".{target.name}.{os.getpid()}.tmp").write_text("busy")
print("writing", flush=True)
sys.stdin.read()
"""


def test_a_killed_writers_temporary_goes_at_the_next_write_a_live_ones_stays(tmp_path):
    # The temporary a SIGKILL inside write_atomic left stayed for ever (.summary.json.PID.tmp
    # beside every resumed summary.json).
    from flight.output.durable import write_atomic
    from tests.support import ROOT

    target = tmp_path / "summary.json"
    killed = subprocess.run([sys.executable, "-c", KILLED_WHILE_WRITING, str(target)],
                            cwd=ROOT, capture_output=True, text=True)
    assert killed.returncode == -9, killed.stderr
    stale = [p.name for p in tmp_path.iterdir()]
    assert len(stale) == 1 and stale[0].startswith(".summary.json.") and not target.exists()
    live = subprocess.Popen([sys.executable, "-c", WRITING, str(target)], cwd=ROOT,
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert live.stdout.readline() == "writing\n"
        (tmp_path / ".other.json.1.tmp").write_text("")  # another file's: not this one's
        write_atomic(target, "whole")
        assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
            [".other.json.1.tmp", f".summary.json.{live.pid}.tmp", "summary.json"])
        assert target.read_text() == "whole"
    finally:
        live.communicate("")


def _lock_is_free(lock_path: Path) -> bool:
    """Whether another open of `lock_path` could take its lock now (flock locks belong to
    an open file, so a second open in this process contends as another process would)."""
    fd = os.open(lock_path, os.O_RDWR)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return True
    except BlockingIOError:
        return False
    finally:
        os.close(fd)


@pytest.mark.parametrize("created", [True, False], ids=["made here", "already there"])
def test_a_discarded_folder_is_emptied_before_its_lock_is_released(tmp_path, monkeypatch,
                                                                    created):
    # A second command let in between the release and the removal would have its files
    # removed with ours: at every removal the lock must still be held.
    path = tmp_path / "run"
    if not created:
        path.mkdir()
    folder = run_folder.open_folder(path, "x")
    folder.note("a.csv")
    (path / "a.csv").write_text("ours")
    seen = []
    real_rmtree, real_unlink = shutil.rmtree, Path.unlink

    def rmtree(p, *args, **kwargs):
        seen.append(_lock_is_free(Path(p) / LOCK_FILE))
        return real_rmtree(p, *args, **kwargs)

    def unlink(self, *args, **kwargs):
        if self.parent == path and (path / LOCK_FILE).exists():
            seen.append(_lock_is_free(path / LOCK_FILE))
        return real_unlink(self, *args, **kwargs)

    monkeypatch.setattr(run_folder.shutil, "rmtree", rmtree)
    monkeypatch.setattr(Path, "unlink", unlink)
    folder.discard()
    assert seen and not any(seen)  # never free while ours was being removed
    assert not path.exists() if created else sorted(p.name for p in path.iterdir()) == []
    assert not run_folder._HELD  # and released at the end


def test_a_lock_taken_on_a_removed_lock_file_is_taken_again_on_the_new_one(tmp_path,
                                                                           monkeypatch):
    # The race of three: A discards (removes .lock), B had opened the old .lock and locks
    # it, C makes a new .lock and locks that: two writers. Here the old file is removed
    # between this command's open and its lock, as A would; it must end up holding the
    # file at the path, which therefore nobody else can lock.
    path = tmp_path / "run"
    path.mkdir()
    (path / LOCK_FILE).write_text("")
    real_flock, calls = fcntl.flock, []

    def flock(fd, op):
        if not calls:  # the first lock: the file it opened is removed just before
            os.unlink(path / LOCK_FILE)
        calls.append(fd)
        return real_flock(fd, op)

    monkeypatch.setattr(run_folder.fcntl, "flock", flock)
    folder = run_folder.open_folder(path, "x")
    monkeypatch.setattr(run_folder.fcntl, "flock", real_flock)
    try:
        assert len(calls) == 2  # the removed file's lock was given up, the new one taken
        assert not _lock_is_free(path / LOCK_FILE)
    finally:
        run_folder.release_all()
    assert folder.path == path and _lock_is_free(path / LOCK_FILE)


def test_an_atomic_write_through_a_symlink_replaces_its_target_and_keeps_the_link(tmp_path):
    from flight.output.durable import write_atomic

    real = tmp_path / "real.png"
    real.write_text("old")
    link = tmp_path / "latest.png"
    link.symlink_to(real)
    write_atomic(link, "new")  # the rename replaced the link itself with a regular file
    assert link.is_symlink() and real.read_text() == "new"


def test_an_atomic_write_into_a_fifo_writes_into_it(tmp_path):
    # `--screenshot /dev/stdout` (a pipe), a FIFO: the rename replaced the node with a
    # regular file (as root, /dev/stdout or /dev/null for every program on the machine).
    import threading

    from flight.output.durable import write_atomic

    fifo = tmp_path / "shot.png"
    os.mkfifo(fifo)
    link = tmp_path / "stdout"
    link.symlink_to(fifo)  # as /dev/stdout is a link to the descriptor
    got = []
    reader = threading.Thread(target=lambda: got.append(fifo.read_bytes()), daemon=True)
    reader.start()
    write_atomic(link, b"png bytes")
    reader.join(timeout=60)  # a guard: a replaced FIFO's reader waits for ever (daemon)
    assert got == [b"png bytes"]
    assert stat.S_ISFIFO(os.stat(fifo).st_mode) and link.is_symlink()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["shot.png", "stdout"]
