"""Run folders: where each command writes, made so that two runs never share one by
accident and a command that fails before it measured anything leaves nothing behind."""

from __future__ import annotations

import shutil
import time
from collections.abc import Iterable
from pathlib import Path

from flight.config import ConfigError

RUNS = Path("runs")


class RunFolder:
    """A run folder. path: where. created: this command made it (so may remove it).
    written: names of the files this command put there, removed by `discard` if the folder
    was not made here."""

    def __init__(self, path: Path, created: bool) -> None:
        self.path, self.created = path, created
        self.written: set[str] = set()

    def __truediv__(self, name: str) -> Path:
        return self.path / name

    def note(self, *names: str) -> None:
        """Files this command writes into the folder, names or glob patterns (for `discard`)."""
        self.written.update(names)

    def discard(self) -> None:
        """Undo the folder: remove it if this command made it, else the files it noted."""
        if self.created:
            shutil.rmtree(self.path, ignore_errors=True)
            return
        for name in self.written:
            for target in self.path.glob(name):
                target.unlink(missing_ok=True)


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
    created = not path.exists()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OSError(f"cannot write to output folder {path}: {exc.strerror or exc}") \
            from None
    check_writable(path)
    return RunFolder(path, created)


def open_new_folder(path: str | Path | None, prefix: str, own_files: Iterable[str] = (),
                    force: bool = False, resume_hint: str = "") -> RunFolder:
    """A folder for a new run: `path` must be missing or empty, unless `force`, which
    removes the files a previous run of the same command left there (`own_files`) and
    nothing else. ConfigError otherwise, naming the way out."""
    if path is not None and Path(path).is_dir() and any(Path(path).iterdir()):
        if not force:
            raise ConfigError(f"{path} is not empty: choose another --out{resume_hint}, or "
                              f"replace the run in it with --force")
        for name in own_files:  # a name or a glob pattern (flight-resume-*.rrd)
            for target in Path(path).glob(name):
                if target.is_dir():
                    shutil.rmtree(target)
                else:
                    target.unlink(missing_ok=True)
    return open_folder(path, prefix)
