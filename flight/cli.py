"""The `bopomdp` command: `bopomdp fly` and `bopomdp experiment`.

Bad input (unknown planner or terrain, non-positive counts, an unwritable output folder,
malformed TOML, an unknown config key, a flight altitude below the terrain, NaN heights)
prints one line `bopomdp: error: ...` on stderr and exits with status 2, never a traceback.
Set BOPOMDP_DEBUG=1 to get the traceback instead.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NoReturn

import numpy as np

PROG = "bopomdp"
EXIT_USAGE = 2


class UsageError(ValueError):
    """Bad command-line input (one-line message)."""


class _Parser(argparse.ArgumentParser):
    """argparse with a single-line error and exit status 2 (no multi-line usage dump)."""

    def error(self, message: str) -> NoReturn:
        raise UsageError(" ".join(message.split()))


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of `bopomdp` with its subcommands."""
    from flight import experiment

    parser = _Parser(prog=PROG, description="A quadrotor digital twin that maps terrain "
                     "with BO-POMDP (Morere, Marchant, Ramos, ICRA 2017).")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    fly = sub.add_parser("fly", help="fly one mapping mission and write a run folder")
    fly.add_argument("--terrain", default=None, help="terrain name (hills, two_pits, diagonal, "
                     "props) or a .npy/.png height map / .stl/.obj/.ply mesh (default hills)")
    fly.add_argument("--terrain-size", default=None, help="WIDTHxDEPTH in metres")
    fly.add_argument("--planner", default=None, help="random, explorer, myopic, sbo, bopomdp "
                     "(default bopomdp)")
    fly.add_argument("--steps", type=int, default=None, help="actions to fly (default 25)")
    fly.add_argument("--depth", type=int, default=None, help="MCTS look-ahead (default 3)")
    fly.add_argument("--kappa", type=float, default=None,
                     help="Eq. traj_val_belief kappa (default 10)")
    fly.add_argument("--kernel", default=None,
                     help="rbf, matern32, matern52, exponential (default rbf)")
    fly.add_argument("--seed", type=int, default=None, help="seed of every random stream")
    fly.add_argument("--config", default=None, help="mission TOML (flags override it)")
    fly.add_argument("--out", default=None, help="run folder (default runs/fly-TIME)")
    fly.add_argument("--link", choices=("kinematic", "twin"), default="twin",
                     help="kinematic: the paper's ideal point robot; twin: the MuJoCo "
                          "quadrotor (default)")
    fly.add_argument("--quiet", action="store_true", help="no per-step progress lines")
    fly.add_argument("--rerun", nargs="+", default=["file"], metavar="MODE",
                     help="file (flight.rrd in the run folder, default), spawn (a live "
                          "viewer), connect URL (stream to a running viewer), off")

    view = sub.add_parser("view", help="open a run's recording in the rerun viewer")
    view.add_argument("run", help="a run folder (or its flight.rrd)")
    view.add_argument("--check", action="store_true",
                      help="do not open a viewer: read the recording back and list what it "
                           "holds (entity, rows, steps)")

    exp = sub.add_parser("experiment", help="the paper's planner comparisons (Table I, "
                         "Figures accRewExp and compTraj)")
    experiment.add_arguments(exp)
    return parser


# --- fly ---------------------------------------------------------------------------------------
def _make_link(kind: str, terrain, config, rng: np.random.Generator):
    if kind == "kinematic":
        from flight.kinematic import KinematicLink

        return KinematicLink(terrain, config.noise_std, rng, speed=config.speed)
    try:
        from flight.twin_link import make_twin_link
    except ImportError as exc:
        raise UsageError(f"the MuJoCo twin link is not available ({exc}); "
                         f"use --link kinematic") from None
    # One home for the sensor noise and the speed: the mission config (the belief's
    # noise_var defaults to noise_std^2, so the GP knows the sensor it is fed by).
    return make_twin_link(terrain, config.altitude, rng, range_sigma=config.noise_std,
                          speed=config.speed)


def _fly(args: argparse.Namespace) -> int:
    from flight import report
    from flight.experiment import prepare_out_dir
    from flight.mission import (
        MissionConfig,
        build_planner,
        check_altitude,
        evaluate,
        mission_streams,
        planner_index,
        run_mission,
        terrain_stream,
    )
    from flight.viz import FlightRecorder, MissionViz
    from twin.models.terrain_gen import make_terrain

    flags = dict(terrain=args.terrain, terrain_size=args.terrain_size, planner=args.planner,
                 steps=args.steps, depth=args.depth, kappa=args.kappa, kernel=args.kernel,
                 seed=args.seed)
    if args.config is not None:
        config = MissionConfig.from_toml(args.config, **flags)
    else:
        config = MissionConfig().override(**flags)
    terrain = make_terrain(config.terrain, terrain_stream(config.seed), config.terrain_size)
    check_altitude(config, terrain)
    out = prepare_out_dir(args.out or f"runs/fly-{time.strftime('%Y%m%d-%H%M%S')}")
    start_rng, planner_rng, sensor_rng = mission_streams(config.seed, 0,
                                                         planner_index(config.planner))
    planner = build_planner(config, planner_rng)
    (out / "observations.csv").unlink(missing_ok=True)  # a new flight starts a new log
    viz_config = _viz_config(args.rerun, out)
    link = _make_link(args.link, terrain, config, sensor_rng)
    mviz = MissionViz(FlightRecorder(viz_config, altitude=config.altitude), terrain)

    sim_time_s = [0.0]  # the link's simulated clock after the last action, if it has one

    def progress(rec) -> None:
        sim_time_s[0] = float(rec.samples.info.get("sim_time", sim_time_s[0]))
        if mviz.recorder.enabled:
            metrics = evaluate(rec.belief, terrain, config)
            mviz.on_step(rec, {k: metrics[k] for k in ("rmse", "wrmse", "mnll")})
        if not args.quiet:
            print(f"step {rec.step:3d}/{config.steps}: reward {rec.reward:8.3f}, accumulated "
                  f"{rec.accumulated:9.3f}, planning {rec.planning_time_s:6.2f} s, "
                  f"end ({rec.action.end.x:+.2f}, {rec.action.end.y:+.2f}) m", flush=True)

    t0 = time.perf_counter()
    try:
        result = run_mission(config, link, planner, terrain, start_rng, out_dir=out,
                             on_step=progress)
        link.land()
    finally:
        link.close()
        mviz.close()
    wall = time.perf_counter() - t0
    grid = report.grid_predictions(result.belief, terrain, config.grid)
    rtf = _real_time_factor(link, sim_time_s[0])
    summary: dict[str, Any] = {
        **{k: result.metrics[k] for k in ("rmse", "wrmse", "mnll", "prior_rmse")},
        "real_time_factor": rtf,
        "planning_time_s": [float(t) for t in result.planning_time_s],
        "steps": int(config.steps),
        "reconstruction_error_mean": float(np.mean(grid["error"])),
        "reconstruction_error_var": float(np.var(grid["error"])),
        "accumulated_reward": float(result.accumulated[-1]),
        "rewards": [float(r) for r in result.rewards],
        "path": result.path.tolist(),
        "observations": int(len(result.samples_z)),
        "link": args.link,
        "wall_time_s": wall,
        "config": _json_config(config),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    report.write_reconstruction_ply(out / "reconstruction.ply", grid)
    report.plot_belief(out / "belief.png", grid, terrain, result.path)
    print(f"RMSE {summary['rmse']:.4f} m (prior {summary['prior_rmse']:.4f} m), WRMSE "
          f"{summary['wrmse']:.4f} m, MNLL {summary['mnll']:.3f}; wrote {out}")
    return 0


def _viz_config(words: list[str], out: Path):
    """VizConfig from `--rerun MODE [URL]`."""
    from flight.viz import VizConfig

    mode, rest = words[0], words[1:]
    if mode == "connect":
        if len(rest) != 1:
            raise UsageError("--rerun connect takes one URL, e.g. "
                             "rerun+http://127.0.0.1:9876/proxy")
        return VizConfig("connect", url=rest[0])
    if rest:
        raise UsageError(f"--rerun {mode} takes no further argument, got {' '.join(rest)}")
    return VizConfig(mode, path=out / "flight.rrd" if mode == "file" else None)


def _view(args: argparse.Namespace) -> int:
    """Open (or with --check, list) a run's flight.rrd."""
    import subprocess

    path = Path(args.run)
    if path.is_dir():
        path = path / "flight.rrd"
    if not path.is_file():
        raise UsageError(f"no recording at {path} (fly with --rerun file to write one)")
    if args.check:
        from flight.viz import read_entities

        try:
            entities = read_entities(path)
        except Exception as exc:  # rerun's reader raises its own kinds on a damaged file
            raise UsageError(f"cannot read recording {path}: {exc}") from None
        for name, info in sorted(entities.items()):
            kind = "static" if info["static"] else f"{len(info['steps'])} steps"
            print(f"{name}: {info['rows']} rows, {kind}")
        return 0
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise UsageError("no display to open the viewer on; copy the file to a machine "
                         f"with one and run `rerun {path}`, or use `bopomdp view --check`")
    return subprocess.call([sys.executable, "-m", "rerun", str(path)])


def _real_time_factor(link, sim_time_s: float) -> float | None:
    """Simulated seconds per wall-clock second of simulation: the link's own
    `real_time_factor` if it states one, else sim_time / link.wall_time (the twin), else None
    (the kinematic link has no clock)."""
    rtf = getattr(link, "real_time_factor", None)
    if rtf is not None:
        return float(rtf)
    wall = getattr(link, "wall_time", None)
    if wall and sim_time_s > 0:
        return sim_time_s / float(wall)
    return None


def _json_config(config) -> dict[str, Any]:
    from dataclasses import asdict

    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(config).items()}


# --- entry point -------------------------------------------------------------------------------
def main(argv: Sequence[str] | None = None) -> int:
    """Run `bopomdp`; returns the exit status (0, or 2 on bad input)."""
    debug = os.environ.get("BOPOMDP_DEBUG") == "1"
    try:
        args = build_parser().parse_args(argv)
        if args.command == "fly":
            return _fly(args)
        if args.command == "view":
            return _view(args)
        from flight import experiment

        return experiment.main(args)
    except (ValueError, OSError) as exc:  # TerrainError, ConfigError, MissionError, ...
        if debug:
            raise
        message = " ".join(str(exc).split()) or type(exc).__name__
        print(f"{PROG}: error: {message}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
