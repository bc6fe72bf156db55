"""Writing files so that a crash (a kill, a power cut) never leaves half of one.

Logs are appended a whole record at a time, fsynced before the write returns (`AppendLog`):
a kill leaves whole rows of every finished write, at worst a torn last line the reader
drops; a full disk leaves whole rows only (the refused record is cut back). Finished files
are written to a temporary sibling and renamed over the target (`write_atomic`): a reader
sees the old file or the new one, never a mix, and a full disk leaves the old one; the
temporaries a killed writer left are removed by the next write of the file.
"""

from __future__ import annotations

import contextlib
import errno
import json
import math
import os
import stat
from pathlib import Path
from typing import Any

import numpy as np

from flight.config import ConfigError

# What a full disk looks like to a write: no space, past the file-size limit, past a quota.
DISK_FULL_ERRNOS = (errno.ENOSPC, errno.EFBIG, errno.EDQUOT)
# A disk that stops taking writes: full, remounted read-only (ext4's errors=remount-ro after
# a disk error, the default of many systems) or failing (EIO). Each stops a run the same
# way: safely, everything written before whole, resumable once the disk takes writes.
DISK_REFUSED_ERRNOS = (*DISK_FULL_ERRNOS, errno.EROFS, errno.EIO)


# The failsafe status a flight stopped by a refused write gets, by what refused it: the
# disk's own words (a read-only or failing disk is not full: nothing to delete will help).
DISK_STATUSES = {errno.EROFS: "disk_read_only", errno.EIO: "disk_error"}
DISK_STATUS_NAMES = ("disk_full", *DISK_STATUSES.values())


def disk_status(err: int) -> str:
    """`disk_full` (ENOSPC, EFBIG, EDQUOT), `disk_read_only` (EROFS) or `disk_error` (EIO)."""
    return DISK_STATUSES.get(err, "disk_full")


def status_errno(status: str) -> int:
    """The errno a DISK_STATUS_NAMES status stands for (ENOSPC for `disk_full`)."""
    return next((e for e, s in DISK_STATUSES.items() if s == status), errno.ENOSPC)


def disk_refused(exc: BaseException) -> bool:
    """Whether `exc` is a write the disk refused (DISK_REFUSED_ERRNOS)."""
    return isinstance(exc, OSError) and exc.errno in DISK_REFUSED_ERRNOS


def refused_errno(text: str) -> int:
    """The DISK_REFUSED_ERRNOS member whose name os_error_text put in `text` (ENOSPC if none:
    a failsafe's reason carries the errno only in its words)."""
    return next((e for e in DISK_REFUSED_ERRNOS if f"({errno.errorcode[e]})" in text),
                errno.ENOSPC)


def disk_words(err: int) -> tuple[str, str]:
    """(what stopped the run, when it can go on) for a refused write's errno."""
    if err in DISK_FULL_ERRNOS:
        return "a full disk", "once there is space"
    what = "a read-only disk" if err == errno.EROFS else "a disk error"
    return what, "once the disk takes writes again"


def os_error_text(exc: OSError) -> str:
    """'File too large (EFBIG)': the OS's words and the errno's name."""
    name = errno.errorcode.get(exc.errno, str(exc.errno)) if exc.errno else ""
    words = exc.strerror or str(exc) or type(exc).__name__
    return f"{words} ({name})" if name else words


def os_error_line(exc: OSError) -> str:
    """An OSError in words for a one-line refusal: "PATH is a folder, not a file" where a
    folder stands in a file's place (EISDIR), "PATH: the OS's words" where the OS names
    the file, else the OS's words and the errno's name (not Python's "[Errno 21] Is a
    directory: 'a' -> 'b'", "[Errno 24] Too many open files")."""
    if exc.strerror is None:
        return str(exc)
    if exc.filename is None:  # "[Errno 24] Too many open files": words, errno, the way out
        hint = ("; raise the open-files limit (ulimit -n)"
                if exc.errno in (errno.EMFILE, errno.ENFILE) else "")
        return f"{os_error_text(exc)}{hint}"
    if exc.errno == errno.EISDIR:  # a rename onto a folder names the folder second
        return f"{exc.filename2 or exc.filename} is a folder, not a file"
    names = exc.filename if exc.filename2 is None else f"{exc.filename} -> {exc.filename2}"
    return f"{names}: {exc.strerror}"


class AppendLog:
    """A text file appended to record by record, each record durable before `append`
    returns. header: written first when the file is new or empty.

    A record is written whole or not at all: a write the disk refuses (ENOSPC, EFBIG under
    a file-size limit, EDQUOT) is cut back to the end of the last whole record before the
    OSError is raised, so everything appended before stays parseable. The file is written
    through its descriptor, unbuffered: no buffer holds half a record to be written later.
    """

    def __init__(self, path: str | Path, header: str = "") -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.new = not self.path.exists() or self.path.stat().st_size == 0
        self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o666)
        if self.new and header:
            self.append(header)

    def append(self, text: str) -> None:
        data = text.encode()
        end = os.lseek(self._fd, 0, os.SEEK_END)
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(self._fd, view):]
            os.fsync(self._fd)
        except OSError as exc:
            with contextlib.suppress(OSError):  # shrinking a file never needs space
                os.ftruncate(self._fd, end)
                os.fsync(self._fd)
            raise OSError(exc.errno, exc.strerror, str(self.path)) from None  # name the file

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


def read_json_lines(path: Path, check, what: str, repair: bool = True) -> list[dict[str, Any]]:
    """The records of an AppendLog of JSON lines at `path`: a last line cut short by a kill
    is dropped from the file (the write it interrupted; with `repair` False, by a reader
    that holds no lock, only ignored: it may be a live writer's line), every other line must
    parse and pass check(record) (ValueError), else ConfigError (a ValueError: bad input,
    one line) naming the line as not `what`."""
    data = path.read_bytes()
    cut = data.rfind(b"\n") + 1
    if cut < len(data) and repair:
        with path.open("r+b") as fh:
            fh.truncate(cut)
            os.fsync(fh.fileno())
    records = []
    for n, line in enumerate(data[:cut].decode(errors="replace").splitlines(), 1):
        try:
            rec = json.loads(line)
            check(rec)
        except ValueError as exc:
            raise ConfigError(f"{path}: line {n} is not {what}: {exc}") from None
        records.append(rec)
    return records


def can_write_file(path: str | Path) -> bool:
    """Whether a file could be created or replaced at `path`: not a folder, in an existing
    folder this process may write into (checked before long work whose end writes it)."""
    path = Path(path)
    return (not path.is_dir() and path.parent.is_dir()
            and os.access(path.parent, os.W_OK))


def write_atomic(path: str | Path, data: str | bytes) -> None:
    """Write a whole file via a temporary sibling and a rename (never half-written). The
    temporary is this process's own: two commands writing one file outside a run folder
    (`view --screenshot`, `faults --doc`) once shared it, and one renamed the other's half
    file into place, or failed to find its own. A symlink's target is replaced, the link
    kept; a device or a FIFO is written into (it cannot be replaced, and must not be)."""
    path = Path(path)
    data = data.encode() if isinstance(data, str) else data
    if _not_regular(path):
        # A device, a FIFO (`--screenshot /dev/stdout`, `| ...`): written into, as asked.
        # The rename replaced it with a regular file: as root, /dev/stdout or /dev/null
        # for every program on the machine.
        with path.open("wb") as fh:
            fh.write(data)
        return
    if path.is_symlink():  # the link's target is the file meant, the link stays a link
        path = Path(os.path.realpath(path))
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with tmp.open("wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
    except OSError as exc:  # a full disk, say: leave no half-written temporary behind
        tmp.unlink(missing_ok=True)
        raise OSError(exc.errno, exc.strerror, str(path)) from None  # name the target
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    try:
        os.replace(tmp, path)
    except OSError as exc:  # a folder in the file's place, say: the temporary goes too
        tmp.unlink(missing_ok=True)
        raise OSError(exc.errno, exc.strerror, str(path)) from None
    remove_stale_temporaries(path)


def is_open_file_at(fd: int, path: str | Path) -> bool:
    """Whether the open file `fd` is the file at `path` (False when nothing is there)."""
    try:
        at = os.stat(path)
    except FileNotFoundError:
        return False
    mine = os.fstat(fd)
    return (at.st_dev, at.st_ino) == (mine.st_dev, mine.st_ino)


def _not_regular(path: Path) -> bool:
    """Whether `path` exists and is neither a regular file nor a folder (a device, a FIFO,
    a socket)."""
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return False
    return not (stat.S_ISREG(mode) or stat.S_ISDIR(mode))


def remove_stale_temporaries(path: Path) -> None:
    """Remove the `.NAME.PID.tmp` siblings of `path` whose process is gone: a command
    killed inside write_atomic (SIGKILL, a power cut) left its temporary, and nothing else
    ever would remove it. A pid that lives (or whose process is another user's) is kept:
    it may be writing now. (Pids are this machine's: a folder two machines write at once
    over a network filesystem is outside what the run-folder lock promises anyway.)"""
    prefix = f".{path.name}."
    with contextlib.suppress(OSError):
        for entry in os.scandir(path.parent):
            pid = entry.name[len(prefix):-len(".tmp")]
            if (entry.name.startswith(prefix) and entry.name.endswith(".tmp")
                    and pid.isdigit() and not _alive(int(pid))):
                with contextlib.suppress(OSError):
                    os.unlink(entry.path)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # EPERM: another user's process
        return True
    return True


def jsonable(value: Any) -> Any:
    """JSON-safe: NaN/inf -> None, numpy scalars and arrays -> Python, tuples -> lists."""
    if isinstance(value, dict):
        return {k: jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, (np.floating, float)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


def write_json(path: str | Path, doc: Any) -> None:
    """A JSON document (jsonable, indented), written atomically."""
    write_atomic(path, json.dumps(jsonable(doc), indent=2) + "\n")
