"""`bopomdp faults`: the fault campaign. Every fault at a few strengths over several seeds,
each a short twin mission with the defences on (flight.defence), against the fault-free
mission of the same seed.

Per run: completed (flew every step), failed safe (the pose stayed unusable past the
defence's max_hold and the mission landed early), crashed (the true vehicle came within
`clearance` metres of the terrain under it while flying, or the simulation diverged),
readings rejected (by the defence: pose, stuck, gate; the sensor's own invalid readings are
not counted), observations lost (readings the link returned that are missing from
observations.csv), final RMSE (m, belief mean vs the true terrain on the evaluation grid)
and its difference to the fault-free run's.
"""

from __future__ import annotations

import argparse
import csv
import io
import math
import shlex
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from twin.faults import FaultSpec, parse_fault

# (fault, strengths) of the default campaign, start 4 s (two seconds into the first
# action), duration 3 s; plus a 30 s tracking loss, longer than the defence will wait.
DEFAULT_STRENGTHS: dict[str, tuple[float, ...]] = {
    "pose-loss": (0.5, 1.0),
    "pose-jump": (0.3, 1.0),
    "range-dropout": (0.3, 0.8),
    "range-spikes": (0.2, 0.5),
    "range-stuck": (0.5, 1.0),
    "wind-gust": (3.0, 6.0),
    "motor-weak": (0.2, 0.4),
}
EXTRA_CASES = ("pose-loss:start=4,duration=30,strength=1",)
COLUMNS = ("fault", "strength", "duration_s", "runs", "completed", "failed_safe", "crashed",
           "readings_rejected", "observations_lost", "rmse_m", "rmse_vs_fault_free_m")


def default_cases() -> tuple[FaultSpec, ...]:
    cases = [FaultSpec(name, strength=x) for name, xs in DEFAULT_STRENGTHS.items() for x in xs]
    return tuple(cases) + tuple(parse_fault(c) for c in EXTRA_CASES)


@dataclass(frozen=True)
class RunOutcome:
    """One campaign run. fault: the spec's text ("none" for the fault-free run)."""

    fault: str
    seed: int
    status: str          # completed | failed_safe | crashed
    rejected: int
    produced: int
    logged: int
    rmse: float
    min_clearance: float

    @property
    def lost(self) -> int:
        return self.produced - self.logged


class _Watch:
    """A DroneLink proxy that counts the readings the link produced and tracks the true
    vehicle's lowest clearance over the terrain (from the twin's diagnostics: the 10 Hz
    true-pose trace and each reading's true position; ground truth for the campaign only)."""

    def __init__(self, link, terrain) -> None:
        self.link, self.terrain = link, terrain
        self.produced = 0
        self.min_clearance = math.inf

    def _clear(self, p: np.ndarray) -> None:
        p = np.asarray(p, dtype=float).reshape(-1, 3)
        if len(p):
            c = p[:, 2] - self.terrain.height(p[:, :2])
            self.min_clearance = min(self.min_clearance, float(np.min(c)))

    def _check_now(self) -> None:
        self._clear(self.link.true_state().position)

    def start(self, pose, altitude):
        self.link.start(pose, altitude)
        self._check_now()

    def pose(self):
        return self.link.pose()

    def position_covariance(self):
        return self.link.position_covariance()

    def fly(self, action):
        samples = self.link.fly(action)
        self.produced += len(samples.z)
        self._clear(samples.info["true_position"])
        self._clear(samples.info["trace"].get("true_pos", np.zeros((0, 3))))
        self._check_now()
        return samples

    def hold(self, duration=None):
        self.link.hold(duration)
        self._check_now()

    def land(self):
        self.link.land()

    def close(self):
        self.link.close()


def run_one(fault: FaultSpec | None, seed: int, steps: int, iterations: int, depth: int,
            clearance: float, work_dir: str) -> RunOutcome:
    """Fly one short defended twin mission with `fault` (None: fault-free)."""
    from flight.defence import DefenceConfig
    from flight.mission import (
        MissionConfig,
        build_planner,
        mission_streams,
        planner_index,
        run_mission,
        terrain_stream,
    )
    from flight.twin_link import mission_twin_link
    from twin.models.terrain_gen import make_terrain
    from twin.sim import SimDivergence

    config = MissionConfig(steps=steps, iterations=iterations, depth=depth, seed=seed)
    terrain = make_terrain(config.terrain, terrain_stream(seed), config.terrain_size)
    start_rng, planner_rng, sensor_rng = mission_streams(seed, 0, planner_index(config.planner))
    planner = build_planner(config, planner_rng)
    link = mission_twin_link(terrain, config, sensor_rng, (fault,) if fault else ())
    watch = _Watch(link, terrain)
    out = Path(tempfile.mkdtemp(prefix="run-", dir=work_dir))
    status, rejected, rmse = "crashed", 0, math.nan
    try:
        result = run_mission(config, watch, planner, terrain, start_rng, out_dir=out,
                             defence=DefenceConfig())
        status = result.status
        rejected = sum(v for k, v in result.rejected.items() if k != "invalid")
        rmse = float(result.metrics["rmse"])
    except SimDivergence:
        status = "crashed"
    if watch.min_clearance < clearance:
        status = "crashed"
    if status != "crashed":
        link.land()
    link.close()
    with (out / "observations.csv").open() as fh:
        logged = sum(1 for _ in fh) - 1
    return RunOutcome(str(fault) if fault else "none", seed, status, rejected,
                      watch.produced, logged, rmse, watch.min_clearance)


def _run_args(item):
    return run_one(*item)


def tabulate(cases: tuple[FaultSpec, ...], outcomes: dict[tuple[str, int], RunOutcome],
             seeds: list[int]) -> list[dict]:
    """One row per case (COLUMNS), aggregated over seeds."""
    rows = []
    for spec in cases:
        runs = [outcomes[(str(spec), s)] for s in seeds]
        base = [outcomes[("none", s)].rmse for s in seeds]
        rm = [r.rmse for r in runs]
        delta = [a - b for a, b in zip(rm, base, strict=True)]
        finite = [d for d in delta if math.isfinite(d)]
        rows.append({
            "fault": spec.name, "strength": spec.strength, "duration_s": spec.duration,
            "runs": len(runs),
            "completed": sum(r.status == "completed" for r in runs),
            "failed_safe": sum(r.status == "failed_safe" for r in runs),
            "crashed": sum(r.status == "crashed" for r in runs),
            "readings_rejected": sum(r.rejected for r in runs),
            "observations_lost": sum(r.lost for r in runs),
            "rmse_m": float(np.nanmean(rm)) if any(map(math.isfinite, rm)) else math.nan,
            "rmse_vs_fault_free_m": float(np.mean(finite)) if finite else math.nan,
        })
    return rows


def markdown(rows: list[dict], baseline_rmse: float) -> str:
    head = ("| fault | strength | duration (s) | runs | completed | failed safe | crashed | "
            "readings rejected | observations lost | final RMSE (m) | RMSE - fault-free (m) |")
    lines = [head, "|" + "---|" * 11]
    for r in rows:
        lines.append(f"| {r['fault']} | {r['strength']:g} | {r['duration_s']:g} | {r['runs']} "
                     f"| {r['completed']} | {r['failed_safe']} | {r['crashed']} "
                     f"| {r['readings_rejected']} | {r['observations_lost']} "
                     f"| {r['rmse_m']:.3f} | {r['rmse_vs_fault_free_m']:+.3f} |")
    lines.append(f"\nFault-free runs: mean final RMSE {baseline_rmse:.3f} m.")
    return "\n".join(lines) + "\n"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seeds", type=int, default=3, help="seeds per case (default 3)")
    parser.add_argument("--steps", type=int, default=8, help="actions per mission (default 8)")
    parser.add_argument("--iterations", type=int, default=20,
                        help="MCTS iterations per decision (default 20)")
    parser.add_argument("--depth", type=int, default=2, help="MCTS look-ahead (default 2)")
    parser.add_argument("--fault", action="append", default=None, metavar="NAME[:PARAMS]",
                        help="run only these cases (repeatable; default: every fault at "
                             "two strengths, plus a 30 s tracking loss)")
    parser.add_argument("--clearance", type=float, default=0.15,
                        help="a true clearance over the terrain below this is a crash, m "
                             "(default 0.15: the frame's half height plus margin)")
    parser.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    parser.add_argument("--out", default=None, help="output folder (default runs/faults-TIME)")
    parser.add_argument("--doc", default=None, metavar="MD",
                        help="also write the table into this markdown file between "
                             "<!-- campaign --> and <!-- /campaign --> (docs/faults.md)")


def main(args: argparse.Namespace, argv: list[str] | None = None) -> int:
    from flight.experiment import prepare_out_dir

    for name in ("seeds", "steps", "iterations", "depth", "workers"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name} must be a positive integer, got {getattr(args, name)}")
    if not (math.isfinite(args.clearance) and args.clearance >= 0):
        raise ValueError(f"--clearance must be >= 0 m, got {args.clearance}")
    cases = (tuple(parse_fault(f) for f in args.fault) if args.fault else default_cases())
    out = prepare_out_dir(args.out or f"runs/faults-{time.strftime('%Y%m%d-%H%M%S')}")
    seeds = list(range(args.seeds))
    items = [(spec, s, args.steps, args.iterations, args.depth, args.clearance, str(out))
             for spec in (None, *cases) for s in seeds]
    t0 = time.perf_counter()
    if args.workers > 1:
        with ProcessPoolExecutor(args.workers) as pool:
            results = list(pool.map(_run_args, items))
    else:
        results = [_run_args(it) for it in items]
    outcomes = {(r.fault, r.seed): r for r in results}
    rows = tabulate(cases, outcomes, seeds)
    base = [outcomes[("none", s)] for s in seeds]
    base_rmse = float(np.mean([b.rmse for b in base]))
    md = markdown(rows, base_rmse)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=COLUMNS)
    writer.writeheader()
    writer.writerows(rows)
    (out / "faults.csv").write_text(buf.getvalue())
    (out / "faults.md").write_text(md)
    lost_base = sum(b.lost for b in base)
    crashed_base = sum(b.status == "crashed" for b in base)
    print(md, end="")
    print(f"fault-free: {len(base)} runs, {crashed_base} crashed, {lost_base} observations "
          f"lost; {len(results)} runs in {time.perf_counter() - t0:.0f} s; wrote {out}")
    if args.doc:
        cmd = "bopomdp " + shlex.join(argv if argv is not None else sys.argv[1:])
        _write_doc(Path(args.doc), md, cmd)
    return 0


def _write_doc(path: Path, table: str, command: str) -> None:
    """Replace the text between the campaign markers of `path` with the table."""
    begin, end = "<!-- campaign -->", "<!-- /campaign -->"
    text = path.read_text() if path.exists() else f"# Fault campaign\n\n{begin}\n{end}\n"
    if begin not in text or end not in text:
        raise ValueError(f"{path} has no {begin} ... {end} section to write the table into")
    head, rest = text.split(begin, 1)
    _, tail = rest.split(end, 1)
    body = f"{begin}\nProduced by `{command}`:\n\n{table}{end}"
    path.write_text(head + body + tail)
