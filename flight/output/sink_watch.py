"""How the recorder's child process sees its recording fail, in the OS's own words, instead
of rerun's sinks stalling on it.

rerun's file sink logs a write error (a full disk, EFBIG under a file-size limit) to stderr
and then never finishes: its flush and disconnect wait forever. So the child gives rerun a
pipe (`PipeFile`) and writes the file itself: a refused write is an OSError with its errno,
reported at once. rerun's gRPC sink retries a viewer that is not there for seconds, and a
viewer that died is not reported at all: `probe_viewer` opens a TCP connection to the
viewer's address (before connecting, and every few seconds of the flight) and names the
refusal.
"""

from __future__ import annotations

import os
import socket
import threading
from collections.abc import Callable
from pathlib import Path
from urllib.parse import urlsplit

from flight.output.durable import os_error_text

DEFAULT_VIEWER_PORT = 9876  # rerun's gRPC port when a URL names none
PROBE_TIMEOUT_S = 2.0
CHUNK = 1 << 16


class PipeFile:
    """A pipe that rerun writes a recording into (`writer_path`) and a thread that copies it
    to `path`. On the first OSError writing `path` it calls on_error(text) once (the
    recorder's child then reports and exits) and drains the pipe from then on, so that rerun
    never blocks on it. close() waits for rerun's end to close (after its disconnect)."""

    def __init__(self, path: Path, on_error: Callable[[str], None]) -> None:
        self.path = Path(path)
        self._on_error = on_error
        self.error: str | None = None
        read_fd, self._write_fd = os.pipe()
        self._thread = threading.Thread(target=self._copy, args=(read_fd,),
                                        name="recording-file", daemon=True)
        self._thread.start()

    @property
    def writer_path(self) -> str:
        """A path rerun's file sink opens as a file: this process's end of the pipe."""
        return f"/proc/self/fd/{self._write_fd}"

    def opened(self) -> None:
        """rerun has opened writer_path: drop our copy of the writing end, so the pipe
        closes when rerun's does."""
        os.close(self._write_fd)

    def _copy(self, read_fd: int) -> None:
        out = None
        try:
            out = self.path.open("wb", buffering=0)
        except OSError as exc:
            self._fail(exc)
        with os.fdopen(read_fd, "rb", buffering=0) as pipe:
            while data := pipe.read(CHUNK):
                if self.error is not None:
                    continue  # drained, so rerun never waits on a full pipe
                try:
                    view = memoryview(data)
                    while view:
                        view = view[out.write(view):]
                except OSError as exc:
                    self._fail(exc)
        if out is not None:
            try:
                if self.error is None:
                    os.fsync(out.fileno())
                out.close()
            except OSError as exc:
                self._fail(exc)

    def _fail(self, exc: OSError) -> None:
        if self.error is None:
            self.error = f"writing {self.path.name}: {os_error_text(exc)}"
            self._on_error(self.error)

    def close(self, timeout: float) -> None:
        self._thread.join(timeout)


def viewer_address(url: str) -> tuple[str, int]:
    """(host, port) of a rerun viewer URL such as rerun+http://127.0.0.1:9876/proxy."""
    parts = urlsplit(url)
    if not parts.hostname:
        raise ValueError(f"not a rerun viewer URL: {url!r} (e.g. "
                         f"rerun+http://127.0.0.1:{DEFAULT_VIEWER_PORT}/proxy)")
    return parts.hostname, parts.port or DEFAULT_VIEWER_PORT


def probe_viewer(url: str) -> str | None:
    """None if something listens at the viewer's address, else why not (one line)."""
    host, port = viewer_address(url)
    try:
        with socket.create_connection((host, port), timeout=PROBE_TIMEOUT_S):
            return None
    except OSError as exc:
        return f"the rerun viewer at {url} is not reachable: {os_error_text(exc)}"
