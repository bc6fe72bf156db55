"""The rerun side of a flight's recording, run in the recorder's child process
(flight.output.recorder): colormaps, Arrow conversion and every rerun call.

`child_main` is the process: it imports rerun (while the parent sets its flight up), waits
for the recording to open, then applies every (call, args) message the parent sends to a
`RerunLogger`, whose public methods (CALLS) are the whole protocol; it finishes the file
when the parent says so, when the parent's end of the pipe closes (the parent is gone: a
crash) or on SIGTERM, so the recording is complete in every case.

Entity paths (all in the ENU world frame, metres):
  world/terrain            ground truth, a static mesh coloured by height
  world/belief             the belief mean as a surface, coloured by its std (per step),
                           with the viewer copy's kind and bytes (belief_kind, copy_bytes)
  world/north              static arrows off the area's north-west corner: N and E
  world/vehicle/true       the true body pose (twin only) with the body as a box
  world/vehicle/estimate   the estimated body pose
  world/path               the flown path (estimated positions)
  world/plan               a step's chosen spline, at the mapping altitude
  world/candidates         that step's candidate first actions, coloured by their value in
                           the tree (dark low, yellow high; the value on hover); the chosen
                           one is the plan. Both are logged on the step before theirs (the step
                           from whose end they start), so at any step they show what the
                           vehicle flies next
  world/rays               rangefinder rays of the last action, world/hits their hit points
  maps/<map>/image         the belief std and |mean - truth| over the area, placed in
                           metres, north up; maps/<map>/scale and /ticks: its colour bar;
                           maps/path: the flown path over both
  plots/<name>             scalars (flight.output.viewer_layout.PLOTS says which plot)
Timelines: `step` (mission step) for the belief, plan, candidates and scalars; `sim_time`
(seconds) for poses and rays. The blueprint (what the viewer shows, and from where) is
flight.output.viewer_layout's.
"""

from __future__ import annotations

import functools
import os
import threading
import time

import numpy as np

from flight.lifeline import ignore_ctrl_c
from flight.output.sink_watch import PipeFile, probe_viewer
from flight.output.viewer_layout import SCALARS, Area, blueprint, series_colour
from twin.models.terrain_gen import grid_mesh

MAPS = {"std": "viridis", "error": "magma"}  # map name -> its colormap

ENTITIES = ("world/terrain", "world/belief", "world/north", "world/vehicle/true",
            "world/vehicle/estimate", "world/path", "world/plan", "world/rays", "world/hits",
            "world/candidates", "maps/path") + tuple(
    f"maps/{m}/{part}" for m in MAPS for part in ("image", "scale", "ticks")) + tuple(
    f"plots/{s}" for s in SCALARS)
CALLS = ("terrain", "grid", "belief_reset", "belief", "vehicle", "rays", "decision", "flown",
         "scalars")
POLL_S = 0.25  # how often the child looks for a stop while it waits for messages
VIEWER_CHECK_S = 2.0  # how often a connected child checks that its viewer still listens
CLOSE_FLUSH_S = 10.0  # what a live viewer gets to take the rest of a recording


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



class RerunLogger:
    """The rerun side of a FlightRecorder, run in its child process. config: a
    flight.output.recorder.VizConfig; altitude: the mapping altitude, m. The methods named
    in CALLS take the arrays the parent sends, in order."""

    def __init__(self, config, altitude: float, recording_id: str | None,
                 on_sink_error=None) -> None:
        import rerun as rr

        self._rr = rr
        self.altitude = altitude
        self._path_xyz: list[np.ndarray] = []
        self._bodies: set[str] = set()
        self._series: set[str] = set()
        self._belief_faces_logged = False
        self._current_step: int | None = None
        self._scales: dict[str, tuple[float, float]] = {}
        self._error_hi: float | None = None
        self.config = config
        self.file: PipeFile | None = None
        rec = rr.RecordingStream("bopomdp", recording_id=recording_id)
        if config.mode == "file":  # written through a pipe: sink_watch says why
            self.file = PipeFile(config.path, on_sink_error or (lambda text: None))
            rec.save(self.file.writer_path, default_blueprint=blueprint())
            self.file.opened()
        elif config.mode == "spawn":
            from rerun.sinks import spawn

            # The viewer the parent found (a venv's bin/ need not be on PATH).
            spawn(executable_path=str(config.viewer), default_blueprint=blueprint(),
                  recording=rec)
        else:
            refused = probe_viewer(config.url)
            if refused is not None:
                raise ConnectionError(refused)
            rec.connect_grpc(config.url, default_blueprint=blueprint())
        self._rec = rec

    def _step(self, step: int) -> None:
        self._current_step = int(step)
        self._rec.set_time("step", sequence=int(step))

    def terrain(self, xs: np.ndarray, ys: np.ndarray, heights: np.ndarray) -> None:
        """Ground truth (static), the compass, and the blueprint with a camera on the area."""
        rr = self._rr
        area = Area((float(xs[0]), float(xs[-1])), (float(ys[0]), float(ys[-1])),
                    (float(heights.min()), float(heights.max())), self.altitude)
        vertices, faces = grid_mesh(xs, ys, heights)
        colours = _colormap(heights.ravel(), name="terrain")
        self._rec.log("world/terrain", rr.Mesh3D(vertex_positions=vertices,
                                                 triangle_indices=faces,
                                                 vertex_colors=colours), static=True)
        self._compass(area)
        self._rec.send_blueprint(blueprint(area), make_active=True, make_default=True)

    def _compass(self, area: Area) -> None:
        """North and east as labelled arrows off the area's north-west corner, on the ground
        (the far side from the default camera, so in view)."""
        length = 0.2 * area.span
        corner = [area.x_range[0] - 0.08 * area.span, area.y_range[1] - length,
                  area.z_range[0]]
        self._rec.log("world/north", self._rr.Arrows3D(
            origins=[corner, corner], vectors=[[0.0, length, 0.0], [length, 0.0, 0.0]],
            colors=[[200, 30, 30], [90, 90, 90]], labels=["N", "E"], radii=-2.0),
            static=True)

    def grid(self, xs: np.ndarray, ys: np.ndarray, pts: np.ndarray, truth: np.ndarray,
             grad_truth: np.ndarray) -> None:
        """The belief's map grid (pts: n x n points over xs, ys) and the ground truth on it,
        once; places the maps' images and colour bars in metres."""
        self._grid = (xs, ys, pts, truth, grad_truth)
        rr = self._rr
        n = len(xs)
        dx, dy = (xs[-1] - xs[0]) / (n - 1), (ys[-1] - ys[0]) / (n - 1)
        span = max(xs[-1] - xs[0], ys[-1] - ys[0])
        for name, cmap in MAPS.items():
            base = f"maps/{name}"
            self._rec.log(base, rr.ViewCoordinates.RIGHT_HAND_Y_UP, static=True)
            # Pixel (i, j) is the cell centred on grid point (xs[i], ys[j]): row 0 at ys[0].
            self._rec.log(f"{base}/image", rr.Transform3D(
                translation=[xs[0] - dx / 2, ys[0] - dy / 2, 0.0], scale=[dx, dy, 1.0]),
                static=True)
            bar_x = xs[-1] + 0.06 * span
            self._rec.log(f"{base}/scale", rr.Transform3D(
                translation=[bar_x, ys[0], 0.0],
                scale=[0.05 * span, (ys[-1] - ys[0]) / 256, 1.0]), static=True)
            self._rec.log(f"{base}/scale", rr.Image(_lut(cmap)[:, None, :]), static=True)

    def _map_scale(self, name: str, lo: float, hi: float) -> None:
        """Tick labels beside a map's colour bar (logged again only when the scale changes)."""
        if self._scales.get(name) == (lo, hi):
            return
        self._scales[name] = (lo, hi)
        xs, ys = self._grid[0], self._grid[1]
        span = max(xs[-1] - xs[0], ys[-1] - ys[0])
        ticks = np.linspace(0.0, 1.0, 5)
        self._rec.log(f"maps/{name}/ticks", self._rr.Points2D(
            np.column_stack([np.full(5, xs[-1] + 0.11 * span), ys[0] + ticks * (ys[-1] - ys[0])]),
            radii=0.0, labels=[f"{lo + t * (hi - lo):.2g}" for t in ticks],
            colors=[[0, 0, 0]], show_labels=True))

    def belief_reset(self, kind: str, state) -> None:
        """Start this process's copy of the flight's belief (at the first step, or when the
        flight's belief was refitted or rewritten), of the flight's kind: "exact", an empty
        exact GP from state = (kernel, noise_var, prior_mean, jitter_max), drawn through a
        PosteriorCache on the grid; "sparse", state the map's statistics_copy() (its M x M
        statistics, no readings), queried whole each step, so the copy's memory is the
        map's bound, not the n x n factor an exact copy of a dense flight would need."""
        from planner.gp import GaussianProcess, PosteriorCache

        if kind == "sparse":
            self._gp, self._cache = state, None
        elif kind == "exact":
            self._gp = GaussianProcess(*state)
            self._cache = PosteriorCache(self._gp, self._grid[2])
        else:
            raise ValueError(f"not a belief kind: {kind!r}")
        self._belief_kind = kind

    @property
    def copy_bytes(self) -> int:
        """Bytes held by this process's copy of the belief (and its grid cache)."""
        cache = 0 if self._cache is None else self._cache.memory_bytes
        return int(self._gp.memory_bytes + cache)

    def belief(self, step: int, X: np.ndarray, y: np.ndarray, prior_mean: float = 0.0,
               prior_slope: tuple[float, float] = (0.0, 0.0)) -> None:
        """Condition the copy of the belief on the step's new observations and give it the
        flight's prior mean (a learned one changes every step, the factor does not), then
        draw the mean as a surface coloured by std, std and |error| as maps with colour
        bars, and plot RMSE, WRMSE and MNLL (planner.metrics) on the same grid, from the same
        posterior."""
        from planner.metrics import mnll, rmse, wrmse

        rr = self._rr
        self._gp.set_prior_mean(prior_mean, prior_slope)
        self._step(step)
        self._gp.add(X, y)
        xs, ys, pts, truth, grad_truth = self._grid
        n = len(xs)
        post = (self._gp.posterior(pts, grad=False) if self._cache is None
                else self._cache.posterior())
        std = post.std.reshape(n, n)
        error = np.abs(post.mean - truth).reshape(n, n)
        if self._error_hi is None:  # the error of the belief before it saw much: fixed, so
            self._error_hi = max(float(error.max()), 1e-6)  # colours compare across steps
        std_hi = float(np.sqrt(self._gp.kernel.variance))  # the prior's std
        vertices = np.column_stack([pts, post.mean])
        std_rgb = _colormap(std, 0.0, std_hi, MAPS["std"])
        colours = std_rgb.reshape(-1, 3)
        # The copy's kind and size ride along (the selection panel shows them; tests read
        # them back).
        copy = rr.AnyValues(belief_kind=self._belief_kind, copy_bytes=self.copy_bytes)
        if not self._belief_faces_logged:
            _, faces = grid_mesh(xs, ys, std)
            self._rec.log("world/belief", rr.Mesh3D(vertex_positions=vertices,
                                                    triangle_indices=faces,
                                                    vertex_colors=colours), copy)
            self._belief_faces_logged = True
        else:  # the triangles never change: update the vertices and colours alone
            self._rec.log("world/belief", rr.Mesh3D.from_fields(vertex_positions=vertices,
                                                                vertex_colors=colours), copy)
        self._rec.log("maps/std/image", rr.Image(std_rgb))
        self._rec.log("maps/error/image",
                      rr.Image(_colormap(error, 0.0, self._error_hi, MAPS["error"])))
        self._map_scale("std", 0.0, std_hi)
        self._map_scale("error", 0.0, self._error_hi)
        self.scalars(step, [("rmse", rmse(post.mean, truth)),
                            ("wrmse", wrmse(post.mean, truth, grad_truth)),
                            ("mnll", mnll(post.mean, post.var, truth))])

    def _body(self, name: str, colour: tuple[int, int, int]) -> None:
        """The vehicle's body under its pose entity, logged once (static): the pose moves it.
        The marker's radius is in screen points, so the vehicle shows at any zoom."""
        if name in self._bodies:
            return
        rr = self._rr
        self._rec.log(f"world/vehicle/{name}/body", rr.Boxes3D(
            half_sizes=[[0.17, 0.17, 0.04]], colors=[[230, 230, 230]]), static=True)
        self._rec.log(f"world/vehicle/{name}/marker",
                      rr.Points3D([[0, 0, 0]], radii=-5.0, colors=[colour]), static=True)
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
        self._rec.log("world/rays", rr.LineStrips3D(segs, colors=[[255, 60, 60]], radii=-0.75))
        self._rec.log("world/hits", rr.Points3D(hits, colors=[[255, 230, 0]], radii=-2.5))

    def decision(self, step: int, strips: np.ndarray, values: np.ndarray, chosen: list[bool],
                 names: list[str], plan: np.ndarray) -> None:
        """The candidates and plan of the `step`-th action, drawn on the step before it: the
        vehicle's poses of a step are stamped with that step, so at any step the plan starts
        where the vehicle is, ahead of it."""
        rr = self._rr
        self._step(step - 1)
        self._rec.log("world/candidates", rr.LineStrips3D(
            list(strips), colors=_colormap(values, name="plasma"),
            radii=-2.5,
            labels=[f"{'chosen ' if c else ''}{a}: {v:.3g}"
                    for a, v, c in zip(names, values, chosen, strict=True)],
            show_labels=False))  # on hover: drawn, they would hide the splines
        # The chosen candidate is the plan, drawn over it thicker and in green.
        self._rec.log("world/plan", rr.LineStrips3D([plan], colors=[[0, 200, 90]], radii=-4.5))
        self._step(step)  # what follows (poses, rays) is the step's own

    def flown(self, step: int, positions: np.ndarray) -> None:
        rr = self._rr
        self._step(step)
        self._path_xyz.append(positions)
        path = np.vstack(self._path_xyz)
        self._rec.log("world/path", rr.LineStrips3D([path], colors=[[20, 20, 20]], radii=-1.5))
        self._rec.log("maps/path", rr.LineStrips2D([path[:, :2]], colors=[[255, 255, 255]],
                                                   radii=-1.0, draw_order=10.0))

    def scalars(self, step: int, values: list[tuple[str, float]]) -> None:
        self._step(step)
        for name, value in values:
            if name not in self._series:  # its colour on its plot, once
                self._rec.log(f"plots/{name}", self._rr.SeriesLines(
                    colors=[series_colour(name)], widths=[2.0], names=[name]), static=True)
                self._series.add(name)
            self._rec.log(f"plots/{name}", self._rr.Scalars([value]))

    def close(self) -> None:
        """Flush and disconnect (a file is complete after this); RuntimeError if a viewer
        did not take the rest within CLOSE_FLUSH_S."""
        self._rec.flush(timeout_sec=CLOSE_FLUSH_S)
        self._rec.disconnect()
        if self.file is not None:
            self.file.close(CLOSE_FLUSH_S)


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def child_main(inbox, status) -> None:
    """The child process: import what logging needs (while the parent sets its flight up),
    wait for ("open", (config, altitude, recording_id)), start the recording and report
    ("ready" or "error", text) on `status`, then log every (method, args) message from
    `inbox` until None, the parent's end of the pipe closing (the parent is gone: a crash)
    or SIGTERM; then finish the recording, so the file is complete in every case.

    A recording that cannot go on (its file refused by the disk, its viewer gone) is
    reported as one "error" line and the child exits at once (status 1): the parent's
    flight goes on without it. rerun's own log lines are off (RUST_LOG), so that the
    parent's one line is all the user sees."""
    import signal

    lock = threading.Lock()  # the file's thread reports too

    def report(kind: str, text: str) -> None:
        with lock:
            try:
                status.send((kind, text))
            except OSError:  # the parent is gone: log what it sent all the same
                pass

    def give_up(text: str) -> None:
        report("error", text)
        os._exit(1)  # rerun's flush and disconnect would wait on the dead sink

    stop = []
    ignore_ctrl_c()  # Ctrl-C is the parent's to handle
    signal.signal(signal.SIGTERM, lambda *_: stop.append(True))
    os.environ.setdefault("RUST_LOG", "off")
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
    config = message[1][0]
    try:
        logger = RerunLogger(*message[1], on_sink_error=give_up)
    except Exception as exc:
        give_up(f"cannot start the rerun recording ({config.mode}): {_one_line(exc)}")
    report("ready", "")
    failed = False
    next_check = time.monotonic() + VIEWER_CHECK_S
    while not stop:
        if config.mode == "connect" and time.monotonic() >= next_check:
            next_check = time.monotonic() + VIEWER_CHECK_S
            gone = probe_viewer(config.url)
            if gone is not None:
                give_up(gone)
        if not inbox.poll(POLL_S):
            continue
        try:
            message = inbox.recv()
        except (EOFError, OSError):  # the parent is gone
            break
        if message is None:
            break
        name, args = message
        try:
            if name not in CALLS:
                raise ValueError(f"not a recorder call: {name!r}")
            getattr(logger, name)(*args)
        except Exception as exc:  # report the first, keep the rest of the recording
            if not failed:
                report("error", f"rerun recorder: {name}: {_one_line(exc)}")
                failed = True
    try:
        logger.close()
    except Exception as exc:  # a viewer that stopped taking the recording
        where = f" to {config.url}" if config.mode == "connect" else ""
        give_up(f"finishing the rerun recording ({config.mode}{where}): {_one_line(exc)}")
    report("done", "")
    os._exit(0)  # the file is complete: skip the interpreter's slow teardown
