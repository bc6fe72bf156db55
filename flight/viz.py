"""Rerun recording of a mission: what the drone believes, where it is unsure, where it flew
and why it chose the next spline.

Entity paths (all in the ENU world frame, metres):
  world/terrain            ground truth, a static mesh
  world/belief             the belief mean as a surface, coloured by its std (per step)
  world/vehicle/true       the true body pose (twin only) with the body as a box
  world/vehicle/estimate   the estimated body pose
  world/path               the flown path (estimated positions)
  world/plan               the spline about to be flown, at the mapping altitude
  world/rays               rangefinder rays of the last action, world/hits their hit points
  world/candidates         the candidate first actions, coloured by their value in the
                           tree (dark low, yellow high); the chosen one thick, labelled
  maps/std, maps/error     images of the belief std and of |mean - truth| over the area
  plots/<name>             scalars: reward, accumulated_reward, rmse, wrmse, mnll,
                           planning_time_s, tracking_error_m
Timelines: `step` (mission step) for the belief, plan, candidates and scalars; `sim_time`
(seconds) for poses and rays.

The rerun SDK runs in a child process (FlightRecorder), which also keeps its own copy of the
belief, fed each step's new observations, and computes the map posterior and the metrics on
it: the flight's thread only queues plain arrays.
"""

from __future__ import annotations

import functools
import os
import sys
import time
import types
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from twin.models.terrain_gen import grid_mesh

MODES = ("file", "spawn", "connect", "off")
SCALARS = ("reward", "accumulated_reward", "rmse", "wrmse", "mnll", "planning_time_s",
           "tracking_error_m")
ENTITIES = ("world/terrain", "world/belief", "world/vehicle/true", "world/vehicle/estimate",
            "world/path", "world/plan", "world/rays", "world/hits", "world/candidates",
            "maps/std", "maps/error") + tuple(f"plots/{s}" for s in SCALARS)


@functools.cache
def _lut(name: str) -> np.ndarray:
    """A matplotlib colormap as a 256 x 3 uint8 table (looked up once per name)."""
    from matplotlib import colormaps

    return (colormaps[name](np.linspace(0.0, 1.0, 256))[:, :3] * 255).astype(np.uint8)


def _colormap(values: np.ndarray, lo: float | None = None, hi: float | None = None,
              name: str = "viridis") -> np.ndarray:
    """RGB uint8 colours of values by a matplotlib colormap, shape (*values.shape, 3)."""
    v = np.asarray(values, dtype=float)
    lo = float(np.nanmin(v)) if lo is None else lo
    hi = float(np.nanmax(v)) if hi is None else hi
    t = np.clip((v - lo) / (hi - lo), 0.0, 1.0) if hi > lo else np.zeros_like(v)
    return _lut(name)[np.nan_to_num(t * 255).astype(np.intp)]


@dataclass(frozen=True)
class VizConfig:
    """mode: "file" (write `path`), "spawn" (open a live viewer), "connect" (stream to the
    viewer at `url`) or "off". grid: belief grid resolution per side."""

    mode: str = "file"
    path: Path | None = None
    url: str | None = None
    grid: int = 40

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"--rerun must be one of {', '.join(MODES)}, got {self.mode!r}")
        if self.mode == "file" and self.path is None:
            raise ValueError("--rerun file needs a path")
        if self.mode == "connect" and not self.url:
            raise ValueError("--rerun connect needs a URL")
        if self.grid < 2:
            raise ValueError(f"the belief grid needs at least 2 points a side, got {self.grid}")


def blueprint():
    """A 3-D view beside the two maps, the plots below: readable as soon as it opens."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(
                rrb.Spatial3DView(origin="world", name="World"),
                rrb.Vertical(rrb.Spatial2DView(origin="maps/std", name="Belief std"),
                             rrb.Spatial2DView(origin="maps/error", name="Abs. error")),
                column_shares=[3, 1],
            ),
            rrb.Horizontal(
                rrb.TimeSeriesView(origin="plots", name="Rewards and errors",
                                   contents=["plots/reward", "plots/accumulated_reward",
                                             "plots/rmse", "plots/wrmse", "plots/mnll"]),
                rrb.TimeSeriesView(origin="plots", name="Timing and tracking",
                                   contents=["plots/planning_time_s",
                                             "plots/tracking_error_m"]),
            ),
            row_shares=[3, 1],
        ),
        collapse_panels=True,
    )


class RecorderError(OSError):
    """The rerun recorder's process failed (could not start, died, or did not finish); an
    OSError so the CLI reports it as its usual one-line error."""


class _Logger:
    """The rerun side of a FlightRecorder, run in its child process: colormaps, Arrow
    conversion and every rr call. Its methods take the arrays the parent sends, in order."""

    def __init__(self, config: VizConfig, altitude: float, recording_id: str | None) -> None:
        import rerun as rr

        self._rr = rr
        self.altitude = altitude
        self._path_xyz: list[np.ndarray] = []
        self._bodies: set[str] = set()
        self._belief_faces_logged = False
        self._current_step: int | None = None
        rec = rr.RecordingStream("bopomdp", recording_id=recording_id)
        if config.mode == "file":
            rec.save(str(config.path), default_blueprint=blueprint())
        elif config.mode == "spawn":
            rec.spawn(default_blueprint=blueprint())
        else:
            rec.connect_grpc(config.url, default_blueprint=blueprint())
        self._rec = rec

    def _step(self, step: int) -> None:
        self._current_step = int(step)
        self._rec.set_time("step", sequence=int(step))

    def terrain(self, xs: np.ndarray, ys: np.ndarray, heights: np.ndarray) -> None:
        vertices, faces = grid_mesh(xs, ys, heights)
        colours = _colormap(heights.ravel(), name="terrain")
        self._rec.log("world/terrain", self._rr.Mesh3D(vertex_positions=vertices,
                                                       triangle_indices=faces,
                                                       vertex_colors=colours), static=True)

    def grid(self, xs: np.ndarray, ys: np.ndarray, pts: np.ndarray, truth: np.ndarray,
             grad_truth: np.ndarray) -> None:
        """The belief's map grid (pts: n x n points over xs, ys) and the ground truth on it,
        once."""
        self._grid = (xs, ys, pts, truth, grad_truth)

    def belief_reset(self, kernel, noise_var: float, prior_mean: float,
                     jitter_max: float) -> None:
        """Start this process's copy of the flight's belief, empty, from its hyper-parameters
        (at the first step, or when the flight's belief was refitted or rewritten)."""
        from planner.gp import GaussianProcess, PosteriorCache

        self._gp = GaussianProcess(kernel, noise_var, prior_mean, jitter_max)
        self._cache = PosteriorCache(self._gp, self._grid[2])

    def belief(self, step: int, X: np.ndarray, y: np.ndarray) -> None:
        """Condition the copy of the belief on the step's new observations, then draw the mean
        as a surface coloured by std, std and |error| as images, and plot RMSE, WRMSE and
        MNLL (planner.metrics) on the same grid, from the same posterior."""
        from planner.metrics import mnll, rmse, wrmse

        rr = self._rr
        self._step(step)
        self._gp.add(X, y)
        xs, ys, pts, truth, grad_truth = self._grid
        n = len(xs)
        post = self._cache.posterior()
        std = post.std.reshape(n, n)
        error = np.abs(post.mean - truth).reshape(n, n)
        vertices = np.column_stack([pts, post.mean])
        std_rgb = _colormap(std, 0.0, float(np.sqrt(self._gp.kernel.variance)), "viridis")
        colours = std_rgb.reshape(-1, 3)
        if not self._belief_faces_logged:
            _, faces = grid_mesh(xs, ys, std)
            self._rec.log("world/belief", rr.Mesh3D(vertex_positions=vertices,
                                                    triangle_indices=faces,
                                                    vertex_colors=colours))
            self._belief_faces_logged = True
        else:  # the triangles never change: update the vertices and colours alone
            self._rec.log("world/belief", rr.Mesh3D.from_fields(vertex_positions=vertices,
                                                                vertex_colors=colours))
        # Images: row 0 is drawn at the top, so flip to put the smallest y at the bottom.
        self._rec.log("maps/std", rr.Image(std_rgb[::-1]))
        self._rec.log("maps/error", rr.Image(_colormap(error[::-1], 0.0, None, "magma")))
        self.scalars(step, [("rmse", rmse(post.mean, truth)),
                            ("wrmse", wrmse(post.mean, truth, grad_truth)),
                            ("mnll", mnll(post.mean, post.var, truth))])

    def _body(self, name: str, colour: tuple[int, int, int]) -> None:
        """The vehicle's body under its pose entity, logged once (static): the pose moves it."""
        if name in self._bodies:
            return
        rr = self._rr
        self._rec.log(f"world/vehicle/{name}/body", rr.Boxes3D(
            half_sizes=[[0.17, 0.17, 0.04]], colors=[[230, 230, 230]]), static=True)
        self._rec.log(f"world/vehicle/{name}/marker",
                      rr.Points3D([[0, 0, 0]], radii=0.05, colors=[colour]), static=True)
        self._bodies.add(name)

    def vehicle(self, t: np.ndarray, poses: list[tuple[str, np.ndarray, np.ndarray]]) -> None:
        rr = self._rr
        colours = {"estimate": (60, 160, 255), "true": (255, 120, 40)}
        for name, pos, quat in poses:
            self._body(name, colours[name])
            indexes = [rr.TimeColumn("sim_time", duration=t)]
            if self._current_step is not None:
                indexes.append(rr.TimeColumn("step",
                                             sequence=np.full(len(t), self._current_step)))
            self._rec.send_columns(
                f"world/vehicle/{name}", indexes=indexes,
                columns=rr.Transform3D.columns(translation=pos,
                                               quaternion=quat[:, [1, 2, 3, 0]]))  # x, y, z, w

    def rays(self, sim_time: float, origins: np.ndarray, hits: np.ndarray) -> None:
        rr = self._rr
        self._rec.set_time("sim_time", duration=sim_time)
        segs = np.stack([origins, hits], axis=1)
        self._rec.log("world/rays", rr.LineStrips3D(segs, colors=[[255, 60, 60]], radii=0.005))
        self._rec.log("world/hits", rr.Points3D(hits, colors=[[255, 230, 0]], radii=0.03))

    def decision(self, step: int, strips: np.ndarray, values: np.ndarray, chosen: list[bool],
                 names: list[str], plan: np.ndarray) -> None:
        rr = self._rr
        self._step(step)
        self._rec.log("world/candidates", rr.LineStrips3D(
            list(strips), colors=_colormap(values, name="plasma"),
            radii=[0.035 if c else 0.01 for c in chosen],
            labels=[f"{'chosen ' if c else ''}{a}: {v:.3g}"
                    for a, v, c in zip(names, values, chosen, strict=True)]))
        self._rec.log("world/plan", rr.LineStrips3D([plan], colors=[[0, 255, 120]], radii=0.02))

    def flown(self, step: int, positions: np.ndarray) -> None:
        self._step(step)
        self._path_xyz.append(positions)
        self._rec.log("world/path", self._rr.LineStrips3D([np.vstack(self._path_xyz)],
                                                          colors=[[20, 20, 20]], radii=0.015))

    def scalars(self, step: int, values: list[tuple[str, float]]) -> None:
        self._step(step)
        for name, value in values:
            self._rec.log(f"plots/{name}", self._rr.Scalars([value]))

    def close(self) -> None:
        self._rec.flush()
        self._rec.disconnect()


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def _recorder_process(inbox, status) -> None:
    """The child process: import what logging needs (while the parent sets its flight up),
    wait for ("open", (config, altitude, recording_id)), start the recording and report
    ("ready" or "error", text) on `status`, then log every (method, args) message from
    `inbox` until None, the parent's end of the pipe closing (the parent is gone: a crash)
    or SIGTERM; then finish the recording, so the file is complete in every case."""
    import signal

    def report(kind: str, text: str) -> None:
        try:
            status.send((kind, text))
        except OSError:  # the parent is gone: log what it sent all the same
            pass

    stop = []
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    signal.signal(signal.SIGTERM, lambda *_: stop.append(True))
    import rerun  # noqa: F401  (the imports the logger's first calls need, done up front)

    import planner.gp  # noqa: F401
    for name in ("terrain", "viridis", "magma", "plasma"):
        _lut(name)
    try:
        message = inbox.recv()
    except (EOFError, OSError):  # the parent is gone before it opened a recording
        os._exit(0)
    if message is None:
        os._exit(0)
    try:
        logger = _Logger(*message[1])
    except Exception as exc:
        report("error", f"cannot start the rerun recording ({message[1][0].mode}): "
                        f"{_one_line(exc)}")
        raise SystemExit(1) from None
    report("ready", "")
    failed = False
    try:
        while not stop:
            if not inbox.poll(0.25):
                continue
            try:
                message = inbox.recv()
            except (EOFError, OSError):  # the parent is gone
                break
            if message is None:
                break
            name, args = message
            try:
                getattr(logger, name)(*args)
            except Exception as exc:  # report the first, keep the rest of the recording
                if not failed:
                    report("error", f"rerun recorder: {name}: {_one_line(exc)}")
                    failed = True
    finally:
        logger.close()
    report("done", "")
    os._exit(0)  # the file is complete: skip the interpreter's slow teardown


class RecorderProcess:
    """The recorder's child process (spawn), started ahead of the flight so that its imports
    (rerun, matplotlib, the GP) overlap the caller's own set-up; a FlightRecorder then opens
    the recording in it. stop() ends one that no recording ever took."""

    def __init__(self) -> None:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        inbox, self.pipe = ctx.Pipe(duplex=False)
        self.status, status_end = ctx.Pipe(duplex=False)
        self.proc = ctx.Process(target=_recorder_process, name="rerun-recorder", daemon=True,
                                args=(inbox, status_end))
        # The child needs this module alone: hide __main__ so spawn does not re-run the
        # caller's script in it (slow, and fatal to a script without a __main__ guard).
        main = sys.modules["__main__"]
        sys.modules["__main__"] = types.ModuleType("__main__")
        try:
            self.proc.start()
        finally:
            sys.modules["__main__"] = main
        inbox.close()  # the child holds the only reading end: it sees EOF if we die
        status_end.close()
        self.taken = False

    def stop(self) -> None:
        """End the process if no FlightRecorder took it (it exits on the closed pipe)."""
        if self.taken:
            return
        self.taken = True
        self.pipe.close()
        self.status.close()
        self.proc.join(10.0)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join()


class FlightRecorder:
    """Writes (or streams) one mission's recording; every method is a no-op when off.

    altitude: the mapping altitude in metres (where plans and candidates are drawn).
    process: a RecorderProcess started earlier (its imports done by now), else a new one.

    The rerun work (colormaps, Arrow conversion, rr calls) runs in a child process (spawn):
    each method takes from the caller's objects what the child needs (the belief's new
    observations, the candidates' splines) and queues plain arrays; a thread sends them down a
    pipe, off the caller's thread. A child that cannot start reports it; the error is raised
    (RecorderError, one line) by the next call or by close(). close() waits for the child, so
    a file is complete when it returns; if this process dies instead, the child sees its
    pipe close and still finishes the file.
    """

    CLOSE_TIMEOUT_S = 60.0

    def __init__(self, config: VizConfig, altitude: float = 0.0,
                 recording_id: str | None = None,
                 process: RecorderProcess | None = None) -> None:
        self.config = config
        self.altitude = float(altitude)
        self._proc = None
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
        import queue
        import threading

        process = process if process is not None and not process.taken else RecorderProcess()
        process.taken = True
        self._proc, self._pipe, self._status = process.proc, process.pipe, process.status
        self._ready = self._done = False
        self._error: str | None = None
        self._next_poll = 0.0
        self._outbox: queue.SimpleQueue = queue.SimpleQueue()
        self._outbox.put(("open", (config, self.altitude, recording_id)))
        self._sender = threading.Thread(target=self._send_all, name="rerun-recorder-send",
                                        daemon=True)
        self._sender.start()

    @property
    def enabled(self) -> bool:
        return self._proc is not None

    def _send_all(self) -> None:
        """The sender thread: pickle and write each queued message to the child, in order."""
        while True:
            message = self._outbox.get()
            try:
                self._pipe.send(message)
            except OSError:  # the child is gone; _check says why
                return
            if message is None:
                return

    def _poll_status(self) -> None:
        try:
            while self._status.poll():
                kind, text = self._status.recv()
                if kind == "ready":
                    self._ready = True
                elif kind == "done":
                    self._done = True
                elif self._error is None:
                    self._error = text
        except (EOFError, OSError):  # the child has exited
            self._done = True
            if not self._ready and self._error is None:
                self._error = "the rerun recorder process ended before it started recording"

    def _send(self, name: str, *args) -> None:
        """Queue one call for the child, after raising any error it has reported."""
        now = time.monotonic()
        if now >= self._next_poll:  # a few times a second is soon enough
            self._next_poll = now + 0.1
            self._poll_status()
        if self._error is not None:
            self._fail()
        self._outbox.put((name, args))

    def _fail(self) -> None:
        error, self._error = self._error, None
        self._shutdown(timeout=5.0)
        self._status.close()
        raise RecorderError(error)

    def _shutdown(self, timeout: float) -> bool:
        """Send the sentinel and wait for the child; False if it had to be stopped."""
        proc, self._proc = self._proc, None
        self._outbox.put(None)
        deadline = time.monotonic() + timeout
        self._sender.join(timeout)
        while not self._done and self._status.poll(max(deadline - time.monotonic(), 0.0)):
            self._poll_status()  # "done" once the file is complete; EOF if the child died
        proc.join(max(deadline - time.monotonic(), 1.0))
        finished = not proc.is_alive()
        if not finished:
            proc.terminate()  # the child finishes the recording on SIGTERM
            proc.join(10.0)
            if proc.is_alive():
                proc.kill()
                proc.join()
        self._pipe.close()
        return finished

    # --- what is logged ------------------------------------------------------------------
    def terrain(self, terrain) -> None:
        """Ground truth as a static grey-brown mesh."""
        if not self.enabled:
            return
        xs, ys = terrain.node_xy()
        self._send("terrain", np.array(xs, dtype=float), np.array(ys, dtype=float),
                   np.array(terrain.heights, dtype=float))

    def belief(self, step: int, terrain, gp) -> None:
        """The belief mean as a surface coloured by std, std and |error| as images, and RMSE,
        WRMSE and MNLL (planner.metrics) on the same grid. The child keeps its own copy of
        the belief, so this sends only the observations added since the last step (all of
        them, with the hyper-parameters, when the copy must start again, by the rule of
        planner.gp.PosteriorCache: another GP, or its `epoch` changed by a refit or a
        truncate): the flight's thread does no grid query at all."""
        if not self.enabled:
            return
        if not self._grid_sent:
            n = self.config.grid
            pts = terrain.grid(n)
            self._send("grid", np.linspace(*terrain.x_range, n),
                       np.linspace(*terrain.y_range, n), pts,
                       np.array(terrain.height(pts), dtype=float),
                       np.array(terrain.gradient(pts), dtype=float))
            self._grid_sent = True
        held = self._copy
        current = (held is not None and held[0] is gp and held[1] == gp.epoch
                   and gp.n >= held[2])
        if not current:
            self._send("belief_reset", gp.kernel, gp.noise_var, gp.prior_mean,
                       gp.jitter_max)
        k = held[2] if current else 0
        self._send("belief", int(step), np.array(gp.X[k:]), np.array(gp.y[k:]))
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
        self._send("vehicle", t, poses)

    def rays(self, sim_time: float, origins: np.ndarray, hits: np.ndarray) -> None:
        """Rangefinder rays from origins (k, 3) to hits (k, 3), metres."""
        if not self.enabled or len(origins) == 0:
            return
        self._send("rays", float(sim_time), np.array(origins, dtype=float),
                   np.array(hits, dtype=float))

    def decision(self, step: int, decision) -> None:
        """The candidate first actions coloured by their value (plasma: dark low, yellow
        high), the chosen one marked thick and labelled, and the chosen spline as the plan,
        at the mapping altitude."""
        if not self.enabled:
            return
        u = np.linspace(0.0, 1.0, 25)
        z = np.full((len(u), 1), self.altitude)
        strips = np.array([np.hstack([a.position(u), z]) for a in decision.candidates],
                          dtype=float).reshape(-1, len(u), 3)
        self._send("decision", int(step), strips, np.array(decision.values, dtype=float),
                   [a is decision.action for a in decision.candidates],
                   [str(a.name) for a in decision.candidates],
                   np.hstack([decision.action.position(u), z]).astype(float))

    def flown(self, step: int, positions: np.ndarray) -> None:
        """Extend the flown path by positions (k, 3), metres."""
        if not self.enabled or len(positions) == 0:
            return
        self._send("flown", int(step), np.array(positions, dtype=float))

    def scalars(self, step: int, values: dict[str, float]) -> None:
        """One point per named scalar on the `step` timeline (non-finite values skipped)."""
        if not self.enabled:
            return
        self._send("scalars", int(step), [(str(name), float(value))
                                          for name, value in values.items()
                                          if value is not None and np.isfinite(value)])

    def close(self) -> None:
        """Finish the recording: wait for the child to log everything queued and close the
        file (complete when this returns). Raises RecorderError for what the child reported
        or if it did not finish within CLOSE_TIMEOUT_S."""
        if self._proc is None:
            return
        proc = self._proc
        finished = self._shutdown(self.CLOSE_TIMEOUT_S)
        self._poll_status()
        self._status.close()
        if self._error is not None:
            raise RecorderError(self._error)
        if not finished:
            raise RecorderError(f"the rerun recorder did not finish within "
                                f"{self.CLOSE_TIMEOUT_S:.0f} s; it was stopped")
        if proc.exitcode != 0:
            raise RecorderError(f"the rerun recorder process failed (exit code "
                                f"{proc.exitcode})")


def recording_complete(path: Path) -> bool:
    """Whether an .rrd file ends with the footer rerun writes on disconnect (a recording cut
    short by a crash has none, and rerun's reader then cannot index it as a store)."""
    import warnings

    from rerun.chunk import RrdReader

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            RrdReader(str(path)).store()
        except Exception:  # rerun raises its own kinds for a missing footer
            return False
    return True


def read_entities(path: Path) -> dict[str, dict]:
    """Per entity path of an .rrd file: rows per `step` value and whether it is static,
    read with rerun's own reader (for tests and `bopomdp view --check`)."""
    import warnings

    import pyarrow.compute as pc
    from rerun.chunk import RrdReader

    out: dict[str, dict] = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a missing footer: see recording_complete
        chunks = list(RrdReader(str(path)).stream())
    for chunk in chunks:
        entity = str(chunk.entity_path)
        info = out.setdefault(entity, {"rows": 0, "static": False, "steps": {}})
        info["rows"] += chunk.num_rows
        info["static"] |= chunk.is_static
        if "step" in chunk.timeline_names:
            batch = chunk.to_record_batch()
            steps = pc.cast(batch.column("step"), "int64").to_pylist()
            for s in steps:
                info["steps"][s] = info["steps"].get(s, 0) + 1
    return out


def _yaw_quat(heading: float) -> np.ndarray:
    """w-first quaternion of a rotation by `heading` rad about +z."""
    return np.array([np.cos(heading / 2), 0.0, 0.0, np.sin(heading / 2)])


class MissionViz:
    """Feeds a FlightRecorder from the mission loop's `on_step` records.

    Links may put a `trace` in `RangeSamples.info`: a dict of arrays t (k,), est_pos (k, 3),
    est_quat (k, 4) and optionally true_pos, true_quat (the twin does), and `ray_origins`
    (n, 3), the sensor position of each reading. Without them the vehicle is drawn at the
    end of each action and the rays drop vertically from the mapping altitude.
    """

    def __init__(self, recorder: FlightRecorder, terrain) -> None:
        self.recorder = recorder
        self.terrain = terrain
        recorder.terrain(terrain)

    def on_step(self, rec) -> None:
        r = self.recorder
        if not r.enabled:
            return
        alt = r.altitude
        if rec.decision is not None:
            r.decision(rec.step, rec.decision)
        info = rec.samples.info
        trace = info.get("trace")
        if trace is not None and len(trace["t"]):
            r.vehicle(trace["t"], trace["est_pos"], trace["est_quat"], trace.get("true_pos"),
                      trace.get("true_quat"))
            flown = np.asarray(trace["est_pos"])
        else:
            end = rec.action.end
            t_end = float(rec.samples.t[-1]) if len(rec.samples.t) else float(rec.step)
            r.vehicle(t_end, np.array([end.x, end.y, alt]), _yaw_quat(end.heading))
            flown = np.column_stack([rec.action.points, np.full(len(rec.action.points), alt)])
        r.flown(rec.step, flown)
        ok = rec.samples.valid & np.isfinite(rec.samples.z)
        hits = np.column_stack([rec.samples.xy, rec.samples.z])[ok]
        origins = np.asarray(info.get("ray_origins", np.column_stack(
            [rec.samples.xy, np.full(len(rec.samples.z), alt)])))[ok]
        if len(hits):
            r.rays(float(rec.samples.t[ok][-1]), origins, hits)
        if rec.belief is not None:
            r.belief(rec.step, self.terrain, rec.belief)
        r.scalars(rec.step, {"reward": rec.reward, "accumulated_reward": rec.accumulated,
                             "planning_time_s": rec.planning_time_s,
                             "tracking_error_m": info.get("tracking_error_m")})

    def close(self) -> None:
        self.recorder.close()
