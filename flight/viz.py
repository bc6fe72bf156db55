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
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from planner.gp import PosteriorCache
from planner.metrics import mnll, rmse, wrmse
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


class FlightRecorder:
    """Writes (or streams) one mission's recording; every method is a no-op when off.

    altitude: the mapping altitude in metres (where plans and candidates are drawn).
    """

    def __init__(self, config: VizConfig, altitude: float = 0.0,
                 recording_id: str | None = None) -> None:
        self.config = config
        self.altitude = float(altitude)
        self._rec = None
        self._path_xyz: list[np.ndarray] = []
        self._bodies: set[str] = set()
        self._grid: tuple | None = None  # points, truth, true gradient, PosteriorCache
        self._belief_faces_logged = False
        self._current_step: int | None = None
        if config.mode == "off":
            return
        import rerun as rr

        self._rr = rr
        rec = rr.RecordingStream("bopomdp", recording_id=recording_id)
        if config.mode == "file":
            Path(config.path).parent.mkdir(parents=True, exist_ok=True)
            rec.save(str(config.path), default_blueprint=blueprint())
        elif config.mode == "spawn":
            rec.spawn(default_blueprint=blueprint())
        else:
            rec.connect_grpc(config.url, default_blueprint=blueprint())
        self._rec = rec

    @property
    def enabled(self) -> bool:
        return self._rec is not None

    def _step(self, step: int) -> None:
        self._current_step = int(step)
        self._rec.set_time("step", sequence=int(step))

    def _time(self, sim_time: float) -> None:
        self._rec.set_time("sim_time", duration=float(sim_time))

    # --- what is logged ------------------------------------------------------------------
    def terrain(self, terrain) -> None:
        """Ground truth as a static grey-brown mesh."""
        if not self.enabled:
            return
        rr = self._rr
        xs, ys = terrain.node_xy()
        vertices, faces = grid_mesh(xs, ys, terrain.heights)
        colours = _colormap(terrain.heights.ravel(), name="terrain")
        self._rec.log("world/terrain", rr.Mesh3D(vertex_positions=vertices,
                                                 triangle_indices=faces,
                                                 vertex_colors=colours), static=True)

    def belief(self, step: int, terrain, gp) -> dict[str, float]:
        """The belief mean as a surface coloured by std; std and |error| as images. Returns
        RMSE, WRMSE and MNLL (planner.metrics) on the same grid, from the same posterior, so
        the per-step plots cost no second query."""
        if not self.enabled:
            return {}
        rr = self._rr
        self._step(step)
        n = self.config.grid
        xs = np.linspace(*terrain.x_range, n)
        ys = np.linspace(*terrain.y_range, n)
        if self._grid is None or self._grid[3].gp is not gp:
            gx, gy = np.meshgrid(xs, ys)
            pts = np.column_stack([gx.ravel(), gy.ravel()])
            self._grid = (pts, terrain.height(pts), terrain.gradient(pts),
                          PosteriorCache(gp, pts))
        pts, truth, grad_truth, cache = self._grid
        post = cache.posterior()
        mean, std = post.mean.reshape(n, n), post.std.reshape(n, n)
        prior_std = float(np.sqrt(gp.kernel.variance))
        std_rgb = _colormap(std, 0.0, prior_std, "viridis")  # (n, n, 3)
        colours = std_rgb.reshape(-1, 3)
        vertices = np.column_stack([pts, post.mean])
        if not self._belief_faces_logged:
            _, faces = grid_mesh(xs, ys, mean)
            self._rec.log("world/belief", rr.Mesh3D(vertex_positions=vertices,
                                                    triangle_indices=faces,
                                                    vertex_colors=colours))
            self._belief_faces_logged = True
        else:  # the triangles never change: update the vertices and colours alone
            self._rec.log("world/belief", rr.Mesh3D.from_fields(vertex_positions=vertices,
                                                                vertex_colors=colours))
        # Images: row 0 is drawn at the top, so flip to put the smallest y at the bottom.
        error = np.abs(post.mean - truth).reshape(n, n)
        self._rec.log("maps/std", rr.Image(std_rgb[::-1]))
        self._rec.log("maps/error", rr.Image(_colormap(error[::-1], 0.0, None, "magma")))
        return {"rmse": rmse(post.mean, truth), "wrmse": wrmse(post.mean, truth, grad_truth),
                "mnll": mnll(post.mean, post.var, truth)}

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

    def vehicle(self, sim_time: np.ndarray | float, est_position: np.ndarray,
                est_quat_wxyz: np.ndarray, true_position: np.ndarray | None = None,
                true_quat_wxyz: np.ndarray | None = None) -> None:
        """Body poses on `sim_time`: the estimate always, the truth when the world knows it.
        One pose (positions (3,), quaternions (4,) w-first) or a trace of k at once
        (sim_time (k,), positions (k, 3), quaternions (k, 4)), sent as one column batch."""
        if not self.enabled:
            return
        rr = self._rr
        t = np.atleast_1d(np.asarray(sim_time, dtype=float))
        step = self._current_step
        for name, pos, quat, colour in (("estimate", est_position, est_quat_wxyz, (60, 160, 255)),
                                        ("true", true_position, true_quat_wxyz, (255, 120, 40))):
            if pos is None:
                continue
            self._body(name, colour)
            q = np.atleast_2d(np.asarray(quat, dtype=float))
            indexes = [rr.TimeColumn("sim_time", duration=t)]
            if step is not None:
                indexes.append(rr.TimeColumn("step", sequence=np.full(len(t), step)))
            self._rec.send_columns(
                f"world/vehicle/{name}", indexes=indexes,
                columns=rr.Transform3D.columns(
                    translation=np.atleast_2d(np.asarray(pos, dtype=float)),
                    quaternion=q[:, [1, 2, 3, 0]]))  # rerun wants x, y, z, w

    def rays(self, sim_time: float, origins: np.ndarray, hits: np.ndarray) -> None:
        """Rangefinder rays from origins (k, 3) to hits (k, 3), metres."""
        if not self.enabled or len(origins) == 0:
            return
        rr = self._rr
        self._time(sim_time)
        segs = np.stack([origins, hits], axis=1)
        self._rec.log("world/rays", rr.LineStrips3D(segs, colors=[[255, 60, 60]], radii=0.005))
        self._rec.log("world/hits", rr.Points3D(hits, colors=[[255, 230, 0]], radii=0.03))

    def decision(self, step: int, decision) -> None:
        """The candidate first actions coloured by their value (plasma: dark low, yellow
        high), the chosen one marked thick and labelled, and the chosen spline as the plan,
        at the mapping altitude."""
        if not self.enabled:
            return
        rr = self._rr
        self._step(step)
        u = np.linspace(0.0, 1.0, 25)
        z = np.full((len(u), 1), self.altitude)
        strips = [np.hstack([a.position(u), z]) for a in decision.candidates]
        values = np.asarray(decision.values, dtype=float)
        chosen = [a is decision.action for a in decision.candidates]
        self._rec.log("world/candidates", rr.LineStrips3D(
            strips, colors=_colormap(values, name="plasma"),
            radii=[0.035 if c else 0.01 for c in chosen],
            labels=[f"{'chosen ' if c else ''}{a.name}: {v:.3g}"
                    for a, v, c in zip(decision.candidates, values, chosen, strict=True)]))
        plan = np.hstack([decision.action.position(u), z])
        self._rec.log("world/plan", rr.LineStrips3D([plan], colors=[[0, 255, 120]], radii=0.02))

    def flown(self, step: int, positions: np.ndarray) -> None:
        """Extend the flown path by positions (k, 3), metres."""
        if not self.enabled or len(positions) == 0:
            return
        rr = self._rr
        self._step(step)
        self._path_xyz.append(np.asarray(positions, dtype=float))
        self._rec.log("world/path", rr.LineStrips3D([np.vstack(self._path_xyz)],
                                                    colors=[[20, 20, 20]], radii=0.015))

    def scalars(self, step: int, values: dict[str, float]) -> None:
        """One point per named scalar on the `step` timeline (non-finite values skipped)."""
        if not self.enabled:
            return
        rr = self._rr
        self._step(step)
        for name, value in values.items():
            if value is not None and np.isfinite(value):
                self._rec.log(f"plots/{name}", rr.Scalars([float(value)]))

    def close(self) -> None:
        """Finish the recording (a file is only complete after this)."""
        if self._rec is not None:
            self._rec.flush()
            self._rec.disconnect()
            self._rec = None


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
        metrics = {} if rec.belief is None else r.belief(rec.step, self.terrain, rec.belief)
        values = {"reward": rec.reward, "accumulated_reward": rec.accumulated,
                  "planning_time_s": rec.planning_time_s,
                  "tracking_error_m": info.get("tracking_error_m"), **metrics}
        r.scalars(rec.step, values)

    def close(self) -> None:
        self.recorder.close()
