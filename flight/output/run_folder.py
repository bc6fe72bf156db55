"""Run folders: where each command writes, made so that two runs never share one by
accident and a command that fails before it measured anything leaves nothing behind.

One writer per folder: every command that writes a run folder holds an exclusive
`fcntl.flock` on its `.lock` file (which holds the writer's pid) from opening the folder to
the command's end (`release_all`, called by the CLI), and the kernel drops it when the
process dies, so a killed command never leaves the folder locked. A second process gets a
one-line ConfigError naming the holder's pid. Within one process the lock is re-entrant
(a Python caller running two commands in turn is one writer). A lock file may be removed
(a command discarding the folder it made), so a lock counts only while its file is still
the one at the path."""

from __future__ import annotations

import fcntl
import os
import shutil
import time
from collections.abc import Callable, Iterable
from pathlib import Path

from flight.config import ConfigError
from flight.output.durable import is_open_file_at

RUNS = Path("runs")
LOCK_FILE = ".lock"
_HELD: dict[Path, int] = {}  # folder (resolved) -> the open lock file this process holds


# What a run writes below its folder: a sub-folder (a sweep's cell, a campaign's run) of at
# most NAME_MAX bytes and a file in it ("results/trials.jsonl", "observations.csv").
PATH_ROOM = 255 + 1 + 32
LOCK_TRIES = 100  # a lock file removed this often under us is not a discarding command


def lock_folder(path: Path) -> bool:
    """Take the folder's writer lock (re-entrant in this process); True if this call made
    the lock file. ConfigError naming the holder's pid if another process holds it."""
    key = path.resolve()
    if key in _HELD:
        return False
    lock_path = path / LOCK_FILE
    made = not lock_path.exists()
    for _ in range(LOCK_TRIES):
        try:
            fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise OSError(f"cannot write to output folder {path}: {exc.strerror or exc}") \
                from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise ConfigError(f"{path} is in use by another bopomdp command (pid {holder}): "
                              f"wait for it to end, or choose another --out") from None
        if is_open_file_at(fd, lock_path):
            break
        # The file was removed (a discarding holder) between our open and our lock: the
        # lock is on a file no other command will open. Take the one at the path.
        os.close(fd)
    else:
        raise ConfigError(f"{path}'s lock file keeps being removed: is another program "
                          f"deleting it?")
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    _HELD[key] = fd
    return made


# The files by which each command's run folder is known: a command refuses to start a new
# run in a folder holding another's (an experiment's summary.json once replaced a flight's).
RUN_MARKERS = {"fly": ("run.json", "steps.csv", "observations.csv"),
               # trials.csv and table1.md: a sweep's cell, which has no config.json
               "experiment": ("config.json", "results", "trials.csv", "table1.md"),
               "faults": ("campaign.json", "runs.jsonl")}


def refuse_other_runs(folder: RunFolder, command: str) -> None:
    """ConfigError (the folder's lock released) if `folder` holds another command's run."""
    for other, names in RUN_MARKERS.items():
        found = [n for n in names if (folder.path / n).exists()]
        if other != command and found:
            folder.discard()
            raise ConfigError(f"{folder.path} holds a `bopomdp {other}` run ({found[0]}): "
                              f"choose another --out")


def release_folder(path: Path) -> None:
    """Drop this process's lock on `path`, if it holds one."""
    _release(path.resolve())


def _release(key: Path) -> None:
    fd = _HELD.pop(key, None)
    if fd is not None:
        os.close(fd)


def release_all() -> None:
    """Drop every folder lock this process holds (the end of a command)."""
    while _HELD:
        os.close(_HELD.popitem()[1])


class RunFolder:
    """A run folder. path: where. created: this command made it (so may remove it).
    written: names of the files this command put there, removed by `discard` if the folder
    was not made here."""

    def __init__(self, path: Path, created: bool) -> None:
        self.path, self.created = path, created
        self.written: set[str] = set()
        self.made_lock = lock_folder(path)  # whether this command made the lock file

    def __truediv__(self, name: str) -> Path:
        return self.path / name

    def note(self, *names: str) -> None:
        """Files this command writes into the folder, names or glob patterns (for `discard`)."""
        self.written.update(names)

    def discard(self) -> None:
        """Undo the folder: remove it if this command made it, else the files it noted;
        then release the lock. In that order: a command let in between would have its
        files removed with ours (and one that opened the lock file before it was removed
        finds it gone once it holds it, and takes a new one: lock_folder)."""
        key = self.path.resolve()  # while it exists
        try:
            if self.created:
                shutil.rmtree(self.path, ignore_errors=True)
                return
            for name in self.written:
                for target in self.path.glob(name):
                    target.unlink(missing_ok=True)
            if self.made_lock:
                (self.path / LOCK_FILE).unlink(missing_ok=True)
        finally:
            _release(key)


def check_writable(path: Path) -> None:
    """OSError with a one-line message unless files can be written in the folder `path`."""
    try:
        probe = path / ".write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise OSError(f"cannot write to output folder {path}: {exc.strerror or exc}") from None


def default_folder(prefix: str, parent: Path = RUNS) -> RunFolder:
    """A new folder runs/PREFIX-YYYYmmdd-HHMMSS, with -2, -3, ... if that one exists (two
    runs started in the same second)."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OSError(f"cannot create {parent}: {exc.strerror or exc}") from None
    for n in range(1, 1000):
        path = parent / (f"{prefix}-{stamp}" + (f"-{n}" if n > 1 else ""))
        try:
            path.mkdir()
        except FileExistsError:
            continue
        except OSError as exc:
            raise OSError(f"cannot create output folder {path}: {exc.strerror or exc}") \
                from None
        check_writable(path)
        return RunFolder(path, created=True)
    raise OSError(f"cannot find a free folder name {parent}/{prefix}-{stamp}-N")


def open_folder(path: str | Path | None, prefix: str) -> RunFolder:
    """The folder `path` (created if missing), or a new default one for `prefix`."""
    if path is None:
        return default_folder(prefix)
    path = Path(path)
    check_path_room(path)
    created = not path.exists()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OSError(f"cannot write to output folder {path}: {exc.strerror or exc}") \
            from None
    folder = RunFolder(path, created)  # the lock first: nothing is written into a held folder
    check_writable(path)
    return folder


def check_path_room(path: Path) -> None:
    """ConfigError unless the files a run writes below `path` fit the system's longest
    path (PATH_MAX, 4096 bytes on Linux): a folder that fitted while its files did not was
    made, then the flight refused at its first log ("observations.csv: File name too
    long"), and the folder (its .lock, the parents made for it) was left behind."""
    absolute = os.fsencode(os.path.abspath(path))
    try:
        limit = os.pathconf("/", "PC_PATH_MAX")
    except (OSError, ValueError):
        limit = 4096
    if len(absolute) + 1 + PATH_ROOM > limit:
        raise ConfigError(f"the output folder's path is {len(absolute):,} bytes long: the "
                          f"run's files below it would pass the system's limit of "
                          f"{limit:,} bytes a path (PATH_MAX); choose a folder at most "
                          f"{limit - 1 - PATH_ROOM:,} bytes long")


def open_new_folder(path: str | Path | None, prefix: str, own_files: Iterable[str] = (),
                    force: bool = False, check: Callable[[Path], None] | None = None) -> RunFolder:
    """A folder for a new run: `path` must be missing or empty, unless `force`, which
    removes the files a previous run of the same command left there (`own_files`) and
    nothing else. check: called with the folder when it is not empty, under the lock,
    before anything is removed (ConfigError to refuse it, e.g. a run that can be resumed).
    ConfigError otherwise, naming the way out."""
    folder = open_folder(path, prefix)  # locked: a folder another command writes is refused
    try:
        if not folder.created and any(p.name != LOCK_FILE for p in folder.path.iterdir()):
            if check is not None:
                check(folder.path)
            if not force:
                raise ConfigError(f"{path} is not empty: choose another --out, "
                                  f"or replace the run in it with --force")
            for name in own_files:  # a name or a glob pattern (flight-resume-*.rrd)
                for target in folder.path.glob(name):
                    if target.is_dir():
                        shutil.rmtree(target)
                    else:
                        target.unlink(missing_ok=True)
    except BaseException:
        folder.discard()  # the lock released, and its file removed if this made it
        raise
    return folder
