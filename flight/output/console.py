"""The command's stdout and stderr, which only ever carry lines about a run (progress, the
result line, errors): a reader that went away (`bopomdp fly | head -2`), a full device
(`> /dev/full`) or a hung-up terminal must cost those lines, never the run. Python raised
the write's OSError inside the command, and the flight or experiment stopped there: exit
2 with "[Errno 32] Broken pipe", a flight left half flown.

`guarded_streams()` wraps sys.stdout and sys.stderr for a command: a write or flush the OS
refuses points the stream's file descriptor at /dev/null (so the interpreter's last flush
and whatever else writes to it succeed, silently) and is remembered in `lost()`.

`open_closed_standard_streams()`, first thing in the command: a descriptor 0, 1 or 2 that
was closed (`>&-`, `2>&-`, `<&-`) is opened on /dev/null. Closed, the next file opened took
its number (the run folder's .lock, a log), every child inherited that file as its
stdout or stderr, and Python had set sys.stderr to None: `experiment 2>&-` died in an
AttributeError on its first retry note, exit 1, its runs failed.
"""

from __future__ import annotations

import contextlib
import errno
import os
import sys
from collections.abc import Iterator
from typing import TextIO

STANDARD = ((0, "stdin", "r"), (1, "stdout", "w"), (2, "stderr", "w"))


def open_closed_standard_streams() -> None:
    """Open each closed standard descriptor on /dev/null, and give Python a stream for it
    (it sets sys.stdin/stdout/stderr to None for one closed at start)."""
    for fd, name, mode in STANDARD:
        try:
            os.fstat(fd)
        except OSError:
            null = os.open(os.devnull, os.O_RDWR)
            if null != fd:
                os.dup2(null, fd)
                os.close(null)
            if getattr(sys, name) is None:
                setattr(sys, name, open(fd, mode, closefd=False, errors="backslashreplace"))


class DroppingStream:
    """A text stream whose refused writes are dropped, the first refusal kept in `error`."""

    def __init__(self, stream: TextIO, name: str) -> None:
        self._stream, self.name = stream, name
        self.error: OSError | None = None

    def write(self, text: str) -> int:
        try:
            return self._stream.write(text)
        except OSError as exc:
            self._drop(exc)
            return len(text)

    def flush(self) -> None:
        try:
            self._stream.flush()
        except OSError as exc:
            self._drop(exc)

    def _drop(self, exc: OSError) -> None:
        if self.error is None:
            self.error = exc
        with contextlib.suppress(OSError, ValueError):
            null = os.open(os.devnull, os.O_WRONLY)
            try:
                os.dup2(null, self._stream.fileno())
            finally:
                os.close(null)
        with contextlib.suppress(OSError, ValueError):
            self._stream.flush()  # the buffered rest, now to /dev/null

    def __getattr__(self, name: str):
        return getattr(self._stream, name)


@contextlib.contextmanager
def guarded_streams() -> Iterator[None]:
    """sys.stdout and sys.stderr in DroppingStream for the block (a closed one, None, stays
    None), then as they were."""
    saved = {name: getattr(sys, name) for name in ("stdout", "stderr")}
    for name, stream in saved.items():
        if stream is not None and not isinstance(stream, DroppingStream):
            setattr(sys, name, DroppingStream(stream, name))
    try:
        yield
    finally:
        for name, stream in saved.items():
            setattr(sys, name, stream)


def lost() -> list[DroppingStream]:
    """The guarded streams that refused a write for a reason other than a reader gone
    (EPIPE: `| head` closes its end on purpose): a full device, an I/O error."""
    streams = (getattr(sys, name) for name in ("stdout", "stderr"))
    return [s for s in streams if isinstance(s, DroppingStream) and s.error is not None
            and s.error.errno != errno.EPIPE]
