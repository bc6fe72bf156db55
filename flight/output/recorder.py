"""The rerun recording of a flight: `FlightRecorder` writes (or streams) it from a child
process, so that logging costs the flight's own thread almost nothing.

The rerun work (colormaps, Arrow conversion, rr calls; flight.output.rerun_logger) runs in
a spawned child process: each FlightRecorder method takes from the caller's objects what the
child needs (the belief's new observations, the candidates' splines) and queues plain
arrays; a thread sends them down a pipe, off the caller's thread. `RecorderProcess` is that
child and its channel; it can be started ahead of the flight so that its imports (rerun,
matplotlib, the GP) overlap the caller's own set-up. A child that cannot start or go on (a
full disk, a viewer not there or gone: flight.output.sink_watch) reports it and exits; the
flight goes on without a recording and close() raises the error (RecorderError, one line).
close() waits for the child, so a file is complete when it returns; if this process dies
instead, the child sees its pipe close and still finishes the file.
"""

from __future__ import annotations

import queue
import shutil
import sys
import threading
import time
import types
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flight.lifeline import sigint_ignored

MODES = ("file", "spawn", "connect", "off")
STATUS_POLL_S = 0.1  # how often a call looks at what the child reported
CLOSE_TIMEOUT_S = 60.0


def viewer_executable() -> Path | None:
    """The rerun viewer binary rerun-sdk installs: `rerun` beside this Python (a venv's
    bin/, which need not be on PATH), else on PATH; None if there is none."""
    beside = Path(sys.executable).parent / "rerun"
    if beside.is_file() and shutil.which(str(beside)):
        return beside
    found = shutil.which("rerun")
    return Path(found) if found else None


@dataclass(frozen=True)
class VizConfig:
    """mode: "file" (write `path`), "spawn" (open a live viewer: `viewer`, the binary),
    "connect" (stream to the viewer at `url`) or "off". grid: belief grid resolution per
    side."""

    mode: str = "file"
    path: Path | None = None
    url: str | None = None
    grid: int = 40
    viewer: Path | None = None

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"--rerun must be one of {', '.join(MODES)}, got {self.mode!r}")
        if self.mode == "file" and self.path is None:
            raise ValueError("--rerun file needs a path")
        if self.mode == "connect" and not self.url:
            raise ValueError("--rerun connect needs a URL")
        if self.mode == "spawn" and self.viewer is None:
            raise ValueError("--rerun spawn needs the rerun viewer, and there is no `rerun` "
                             "beside this Python or on PATH (pip install rerun-sdk installs "
                             "it); use --rerun file and open the recording later")
        if self.grid < 2:
            raise ValueError(f"the belief grid needs at least 2 points a side, got {self.grid}")


class RecorderError(OSError):
    """The rerun recorder's process failed (could not start, died, or did not finish); an
    OSError so the CLI reports it as its usual one-line error."""


class RecorderProcess:
    """The recorder's child process (spawn) and its channel: `open` starts a recording in
    it, `call` queues one RerunLogger call (raising any error the child reported), `finish`
    waits for the child to log everything and close the file. stop() ends a process no
    recording ever took."""

    def __init__(self) -> None:
        # Lazy, these two: 80 ms of `bopomdp --help`, which reads MODES from this module.
        import multiprocessing as mp

        from flight.output.rerun_logger import child_main

        ctx = mp.get_context("spawn")
        inbox, self.pipe = ctx.Pipe(duplex=False)
        self.status, status_end = ctx.Pipe(duplex=False)
        self.proc = ctx.Process(target=child_main, name="rerun-recorder", daemon=True,
                                args=(inbox, status_end))
        # The child needs the recorder alone: hide __main__ so spawn does not re-run the
        # caller's script in it (slow, and fatal to a script without a __main__ guard).
        main = sys.modules["__main__"]
        sys.modules["__main__"] = types.ModuleType("__main__")
        try:
            with sigint_ignored():  # Ctrl-C is the flight's: no traceback from the child
                self.proc.start()
        finally:
            sys.modules["__main__"] = main
        inbox.close()  # the child holds the only reading end: it sees EOF if we die
        status_end.close()
        self.taken = False
        self.ready = self.done = False
        self.error: str | None = None
        self._next_poll = 0.0
        self._outbox: queue.SimpleQueue = queue.SimpleQueue()
        self._sender: threading.Thread | None = None

    def stop(self) -> None:
        """End the process if no recording took it: killed, not waited for (it holds no
        file yet; waiting, a refused flag took the second the child spends importing rerun
        before it sees its pipe closed)."""
        if self.taken:
            return
        self.taken = True
        self.pipe.close()
        self.status.close()
        self.proc.kill()
        self.proc.join()

    def open(self, config: VizConfig, altitude: float, recording_id: str | None) -> None:
        """Start the recording in the child (its answer comes with the next calls)."""
        self.taken = True
        self._outbox.put(("open", (config, altitude, recording_id)))
        self._sender = threading.Thread(target=self._send_all, name="rerun-recorder-send",
                                        daemon=True)
        self._sender.start()

    def _send_all(self) -> None:
        """The sender thread: pickle and write each queued message to the child, in order."""
        while True:
            message = self._outbox.get()
            try:
                self.pipe.send(message)
            except OSError:  # the child is gone; poll_status says why
                return
            if message is None:
                return

    def poll_status(self) -> None:
        """Take what the child reported: ready, done, or its first error."""
        try:
            while self.status.poll():
                kind, text = self.status.recv()
                if kind == "ready":
                    self.ready = True
                elif kind == "done":
                    self.done = True
                elif self.error is None:
                    self.error = text
        except (EOFError, OSError):  # the child has exited
            self.done = True
            if not self.ready and self.error is None:
                self.error = "the rerun recorder process ended before it started recording"

    def call(self, name: str, *args) -> None:
        """Queue one RerunLogger call, after raising any error the child has reported."""
        now = time.monotonic()
        if now >= self._next_poll:  # a few times a second is soon enough
            self._next_poll = now + STATUS_POLL_S
            self.poll_status()
        if self.error is not None:
            error, self.error = self.error, None
            self.finish(timeout=5.0)
            self.status.close()
            raise RecorderError(error)
        self._outbox.put((name, args))

    def finish(self, timeout: float) -> bool:
        """Send the sentinel and wait for the child; False if it had to be stopped."""
        self._outbox.put(None)
        deadline = time.monotonic() + timeout
        if self._sender is not None:
            self._sender.join(timeout)
        while not self.done and self.status.poll(max(deadline - time.monotonic(), 0.0)):
            self.poll_status()  # "done" once the file is complete; EOF if the child died
        proc = self.proc
        proc.join(max(deadline - time.monotonic(), 1.0))
        finished = not proc.is_alive()
        if not finished:
            proc.terminate()  # the child finishes the recording on SIGTERM
            proc.join(10.0)
            if proc.is_alive():
                proc.kill()
                proc.join()
        self.pipe.close()
        return finished


class FlightRecorder:
    """Writes (or streams) one mission's recording; every method is a no-op when off.

    config: where it goes. altitude: the mapping altitude in metres (where plans and
    candidates are drawn). process: a RecorderProcess started earlier (its imports done by
    now), else a new one.
    """

    CLOSE_TIMEOUT_S = CLOSE_TIMEOUT_S

    def __init__(self, config: VizConfig, altitude: float = 0.0,
                 recording_id: str | None = None,
                 process: RecorderProcess | None = None) -> None:
        self.config = config
        self.altitude = float(altitude)
        self._process: RecorderProcess | None = None
        self.failure: str | None = None  # why the recording stopped, kept for close()
        self._grid_sent = False
        self._copy: tuple | None = None  # (gp, epoch, n) the child's copy of the belief holds
        if config.mode == "off":
            if process is not None:
                process.stop()
            return
        if config.mode == "file":  # the usual failures, at once and in this process
            path = Path(config.path)
            path.parent.mkdir(parents=True, exist_ok=True)
            with open(path, "ab"):
                pass
        process = process if process is not None and not process.taken else RecorderProcess()
        process.open(config, self.altitude, recording_id)
        self._process = process

    @property
    def enabled(self) -> bool:
        return self._process is not None

    def _call(self, name: str, *args) -> None:
        """Queue a call; a recorder that failed (its disk full, its viewer gone) is dropped
        and its error kept for close(): a recording never stops a flight."""
        try:
            self._process.call(name, *args)
        except RecorderError as exc:
            self._process = None
            self.failure = str(exc)

    # --- what is logged ------------------------------------------------------------------
    def terrain(self, terrain) -> None:
        """Ground truth as a static mesh coloured by height; also sets the viewer's camera
        on the area (flight.output.viewer_layout)."""
        if not self.enabled:
            return
        xs, ys = terrain.node_xy()
        self._call("terrain", np.array(xs, dtype=float), np.array(ys, dtype=float),
                   np.array(terrain.heights, dtype=float))

    def belief(self, step: int, terrain, gp) -> None:
        """The belief mean as a surface coloured by std, std and |error| as images, and RMSE,
        WRMSE and MNLL (planner.metrics) on the same grid. The child keeps its own copy of
        the belief, of the flight's kind, so this sends only the observations added since the
        last step; when the copy must start again (by the rule of planner.gp.PosteriorCache:
        another belief, or its `epoch` changed by a refit or a truncate) an exact GP's copy
        gets the hyper-parameters and every observation, a sparse map's its statistics
        (SparseGP.statistics_copy: O(M^2), whatever the readings). The flight's thread does
        no grid query at all."""
        if not self.enabled:
            return
        if not self._grid_sent:
            n = self.config.grid
            pts = terrain.grid(n)
            self._call("grid", np.linspace(*terrain.x_range, n),
                       np.linspace(*terrain.y_range, n), pts,
                       np.array(terrain.height(pts), dtype=float),
                       np.array(terrain.gradient(pts), dtype=float))
            self._grid_sent = True
        held = self._copy
        current = (held is not None and held[0] is gp and held[1] == gp.epoch
                   and gp.n >= held[2])
        from planner.sparse import SparseGP  # lazy: as multiprocessing above

        sparse = isinstance(gp, SparseGP)
        if not current and sparse:
            self._call("belief_reset", "sparse", gp.statistics_copy())
        elif not current:
            self._call("belief_reset", "exact",
                       (gp.kernel, gp.noise_var, gp.prior_mean, gp.jitter_max))
        k = held[2] if current else (gp.n if sparse else 0)
        self._call("belief", int(step), np.array(gp.X[k:]), np.array(gp.y[k:]),
                   float(gp.prior_mean), np.array(gp.prior_slope))
        self._copy = (gp, gp.epoch, gp.n)

    def vehicle(self, sim_time: np.ndarray | float, est_position: np.ndarray,
                est_quat_wxyz: np.ndarray, true_position: np.ndarray | None = None,
                true_quat_wxyz: np.ndarray | None = None) -> None:
        """Body poses on `sim_time`: the estimate always, the truth when the world knows it.
        One pose (positions (3,), quaternions (4,) w-first) or a trace of k at once
        (sim_time (k,), positions (k, 3), quaternions (k, 4)), sent as one column batch."""
        if not self.enabled:
            return
        t = np.array(np.atleast_1d(sim_time), dtype=float)
        poses = [(name, np.array(np.atleast_2d(pos), dtype=float),
                  np.array(np.atleast_2d(quat), dtype=float))
                 for name, pos, quat in (("estimate", est_position, est_quat_wxyz),
                                         ("true", true_position, true_quat_wxyz))
                 if pos is not None]
        self._call("vehicle", t, poses)

    def rays(self, sim_time: float, origins: np.ndarray, hits: np.ndarray) -> None:
        """Rangefinder rays from origins (k, 3) to hits (k, 3), metres."""
        if not self.enabled or len(origins) == 0:
            return
        self._call("rays", float(sim_time), np.array(origins, dtype=float),
                   np.array(hits, dtype=float))

    def decision(self, step: int, decision) -> None:
        """The `step`-th action's candidate first actions coloured by their value (plasma:
        dark low, yellow high; labelled with it on hover) and the chosen spline as the plan,
        at the mapping altitude, drawn from the step before (rerun_logger says why)."""
        if not self.enabled:
            return
        u = np.linspace(0.0, 1.0, 25)
        z = np.full((len(u), 1), self.altitude)
        strips = np.array([np.hstack([a.position(u), z]) for a in decision.candidates],
                          dtype=float).reshape(-1, len(u), 3)
        self._call("decision", int(step), strips, np.array(decision.values, dtype=float),
                   [a is decision.action for a in decision.candidates],
                   [str(a.name) for a in decision.candidates],
                   np.hstack([decision.action.position(u), z]).astype(float))

    def flown(self, step: int, positions: np.ndarray) -> None:
        """Extend the flown path by positions (k, 3), metres."""
        if not self.enabled or len(positions) == 0:
            return
        self._call("flown", int(step), np.array(positions, dtype=float))

    def scalars(self, step: int, values: dict[str, float]) -> None:
        """One point per named scalar on the `step` timeline (non-finite values skipped)."""
        if not self.enabled:
            return
        self._call("scalars", int(step), [(str(name), float(value))
                                          for name, value in values.items()
                                          if value is not None and np.isfinite(value)])

    def close(self) -> None:
        """Finish the recording: wait for the child to log everything queued and close the
        file (complete when this returns). Raises RecorderError (once) for what the child
        reported, during the flight or now, or if it did not finish within CLOSE_TIMEOUT_S."""
        if self._process is None:
            if self.failure is not None:
                failure, self.failure = self.failure, None
                raise RecorderError(failure)
            return
        process, self._process = self._process, None
        finished = process.finish(self.CLOSE_TIMEOUT_S)
        process.poll_status()
        process.status.close()
        if process.error is not None:
            raise RecorderError(process.error)
        if not finished:
            raise RecorderError(f"the rerun recorder did not finish within "
                                f"{self.CLOSE_TIMEOUT_S:.0f} s; it was stopped")
        if process.proc.exitcode != 0:
            raise RecorderError(f"the rerun recorder process failed (exit code "
                                f"{process.proc.exitcode})")
