"""Real-time factor of the MuJoCo twin flying actions, beside the raw physics limit.

Flies actions through `TwinLink.fly` (physics, controller, estimator, rangefinder; no
planning) and times them, then times bare `mj_step` on the same compiled model in the same
run, and prints both real-time factors and their ratio. Target: >= 100x real time on one
core. Then flies the same `bopomdp fly` mission with rerun logging to a file and with
`--rerun off`, and times the recorder's own calls inside the logged flights. Target
(issue 5): logging at most 10% of a flight's wall time.
The runs are interleaved over several rounds and the best round of each is kept, so a
busy machine slows both alike rather than skewing the ratio.

    .venv/bin/python benchmarks/bench_twin.py [--terrain hills] [--actions 20]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import tempfile
import time

import mujoco
import numpy as np

from flight.cli import main as bopomdp
from flight.twin_link import TwinLink, make_twin_link
from planner.actions import ActionSet, Pose
from twin.models.terrain_gen import make_terrain


def fly_rtf(link: TwinLink, aset: ActionSet, n_actions: int) -> float:
    """Sim seconds per wall second over n_actions actions, turning to stay near the centre."""
    sim_t0, wall0 = link.sim.time, time.perf_counter()
    for i in range(n_actions):
        actions = aset.actions(link.pose())
        link.fly(actions[i % len(actions)])
    return (link.sim.time - sim_t0) / (time.perf_counter() - wall0)


def raw_rtf(model: mujoco.MjModel, altitude: float, n_steps: int) -> float:
    """Sim seconds per wall second of bare mj_step at hover thrust, the physics limit."""
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("hover").id)
    data.qpos[2] = altitude
    wall0 = time.perf_counter()
    mujoco.mj_step(model, data, n_steps)
    return n_steps * model.opt.timestep / (time.perf_counter() - wall0)


def mission_wall_time(rerun: str, steps: int, out: str, planner: str) -> float:
    """Wall seconds of one `bopomdp fly` on the twin (terrain, kernel, depth: defaults)."""
    argv = ["fly", "--steps", str(steps), "--planner", planner, "--seed", "3", "--out", out,
            "--quiet", "--rerun", rerun]
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        status = bopomdp(argv)
    if status != 0:
        raise SystemExit(f"bopomdp fly failed with status {status}")
    return time.perf_counter() - t0


def logging_overhead(steps: int, rounds: int, planner: str) -> tuple[float, float, float]:
    """The same flight with and without the rerun file, `rounds` times each, interleaved,
    after one warm-up flight (imports and first calls count for neither). Returns the
    median wall time with logging, without, and the median share of the logged flights'
    wall time spent inside the recorder itself (timed around every FlightRecorder and
    MissionViz call: the direct measure, immune to the run-to-run noise of whole flights,
    which on this VM swing by +-20% with disk-sync latency)."""
    from flight import viz

    spent = [0.0]

    def timed(fn):
        def wrapper(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                spent[0] += time.perf_counter() - t0
        return wrapper

    originals = {(cls, name): getattr(cls, name)
                 for cls, names in ((viz.FlightRecorder, ("__init__", "terrain", "close")),
                                    (viz.MissionViz, ("on_step",)))
                 for name in names}
    with_log, without, shares = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        mission_wall_time("file", 1, f"{tmp}/warm", planner)
        for (cls, name), fn in originals.items():
            setattr(cls, name, timed(fn))
        try:
            for i in range(rounds):
                without.append(mission_wall_time("off", steps, f"{tmp}/off{i}", planner))
                spent[0] = 0.0
                with_log.append(mission_wall_time("file", steps, f"{tmp}/file{i}", planner))
                shares.append(spent[0] / with_log[-1])
        finally:
            for (cls, name), fn in originals.items():
                setattr(cls, name, fn)
    return float(np.median(with_log)), float(np.median(without)), float(np.median(shares))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--terrain", default="hills")
    ap.add_argument("--actions", type=int, default=20, help="actions per round")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--control-rate", type=float, default=50.0)
    ap.add_argument("--mission-steps", type=int, default=10,
                    help="steps of the flight timed with and without logging")
    ap.add_argument("--planner", default="bopomdp",
                    help="planner of that flight (default: the default flight's)")
    args = ap.parse_args()

    terrain = make_terrain(args.terrain, np.random.default_rng(0))
    altitude = float(np.max(terrain.heights)) + 1.5
    link = make_twin_link(terrain, altitude, np.random.default_rng(1),
                          control_rate=args.control_rate)
    link.start(Pose(*terrain.centre, 0.0), altitude)
    x0, x1, y0, y1 = terrain.bounds
    aset = ActionSet(length=1.0, bounds=(x0, x1, y0, y1), margin=1.0)
    fly, raw = [], []
    for _ in range(args.rounds):
        fly.append(fly_rtf(link, aset, args.actions))
        raw.append(raw_rtf(link.model, altitude, 20_000))
    best_fly, best_raw = max(fly), max(raw)
    print(f"terrain {terrain.name} {terrain.shape[1]}x{terrain.shape[0]} hfield, control "
          f"{args.control_rate:.0f} Hz, physics {1 / link.model.opt.timestep:.0f} Hz")
    print(f"fly actions (physics+control+estimation+rangefinder): {best_fly:8.1f} x real time")
    print(f"raw mj_step, same model (the limit):                  {best_raw:8.1f} x real time")
    print(f"ratio fly / raw: {best_fly / best_raw:.3f}   target >= 100x real time: "
          f"{'met' if best_fly >= 100 else 'NOT met'}")
    logged, bare, share = logging_overhead(args.mission_steps, args.rounds, args.planner)
    print(f"bopomdp fly --planner {args.planner}, {args.mission_steps} steps, median of "
          f"{args.rounds}: {bare:.2f} s with --rerun off, {logged:.2f} s writing flight.rrd "
          f"({(logged / bare - 1) * 100:+.1f}%)")
    print(f"time inside the rerun recorder: {share * 100:.1f}% of the logged flight's wall "
          f"time (target <= 10%: {'met' if share <= 0.10 else 'NOT met'})")

if __name__ == "__main__":
    main()
