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
EXIT_FAILSAFE = 3  # issue 6: a failsafe stopped the flight (link lost, too low, geofence)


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
    fly.add_argument("--link", type=_link_kind, default="twin",
                     help="kinematic: the paper's ideal point robot; twin: the MuJoCo "
                          "quadrotor (default); or a MAVLink vehicle: mavlink://HOST:PORT, "
                          "udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, /dev/TTY:BAUD")
    # Issue 6: MAVLink link options (flight/mavlink_link.py).
    fly.add_argument("--signing-key", default=None, metavar="FILE",
                     help="MAVLink 2 signing key: a 32-byte file, or a passphrase file "
                          "(SHA-256); unsigned frames are then refused")
    fly.add_argument("--link-timeout", type=float, default=10.0, metavar="S",
                     help="seconds to wait for the vehicle's heartbeat and acks (default 10)")
    fly.add_argument("--time-limit", type=float, default=None, metavar="S",
                     help="mission time limit, wall seconds from take-off: then hold and "
                          "land (status time_limit in summary.json)")
    fly.add_argument("--quiet", action="store_true", help="no per-step progress lines")
    fly.add_argument("--rerun", nargs="+", default=["file"], metavar="MODE",
                     help="file (flight.rrd in the run folder, default), spawn (a live "
                          "viewer), connect URL (stream to a running viewer), off")
    # Issue 8: fault injection and crash recovery (twin/faults.py, flight/resume.py).
    fly.add_argument("--fault", action="append", default=None, metavar="NAME[:PARAMS]",
                     help="inject a twin fault (repeatable): NAME[:start=S,duration=D,"
                          "strength=X] or NAME:S,D,X; S and D in sim seconds. Names: "
                          "pose-loss, pose-jump, range-dropout, range-spikes, range-stuck, "
                          "wind-gust, motor-weak (docs/faults.md)")
    fly.add_argument("--resume", default=None, metavar="RUN_DIR",
                     help="continue the interrupted flight in RUN_DIR (its run.json, "
                          "steps.csv and observations.csv) to its total number of steps")

    # Issue 6: the twin as a MAVLink vehicle (flight/sitl.py).
    sitl = sub.add_parser("sitl", help="run the MuJoCo twin as a PX4-like MAVLink vehicle")
    sitl.add_argument("--terrain", default="hills", help="terrain name or file (default hills)")
    sitl.add_argument("--terrain-size", default=None, help="WIDTHxDEPTH in metres")
    sitl.add_argument("--seed", type=int, default=0, help="terrain and sensor seed (default 0)")
    sitl.add_argument("--host", default="127.0.0.1", help="address to listen on (127.0.0.1)")
    sitl.add_argument("--port", type=int, default=14540, help="UDP port (default 14540)")
    sitl.add_argument("--speed", type=float, default=1.0, help="times real time (default 1)")
    sitl.add_argument("--start", default=None, metavar="X,Y", help="where the vehicle stands")
    sitl.add_argument("--signing-key", default=None, metavar="FILE", help="as for fly")
    sitl.add_argument("--duration", type=float, default=None, help="exit after S wall seconds")
    sitl.add_argument("--stats", default=None, metavar="FILE",
                      help="write setpoint timing and bad-frame counts as JSON on exit")
    # Issue 6, for the fault tests (tests/test_sitl_faults.py):
    sitl.add_argument("--stop-heartbeat-after", type=float, default=None, metavar="S",
                      help="testing: stop sending HEARTBEAT S wall seconds after arming")
    sitl.add_argument("--range-fault", default=None, metavar="KIND[@S]",
                      help="testing: DISTANCE_SENSOR goes stuck, invalid or low (under the "
                           "minimum height above ground) S sim seconds after arming")

    view = sub.add_parser("view", help="open a run's recording in the rerun viewer")
    view.add_argument("run", help="a run folder (or its flight.rrd)")
    view.add_argument("--check", action="store_true",
                      help="do not open a viewer: read the recording back and list what it "
                           "holds (entity, rows, steps)")

    from flight import campaign

    campaign.add_arguments(sub.add_parser("faults", help="the fault campaign: every fault "
                                          "at a few strengths over seeds; docs/faults.md"))
    exp = sub.add_parser("experiment", help="the paper's planner comparisons (Table I, "
                         "Figures accRewExp and compTraj)")
    experiment.add_arguments(exp)
    return parser


# --- fly ---------------------------------------------------------------------------------------
def _link_kind(text: str) -> str:
    """--link: kinematic, twin or a MAVLink address (checked by parse_link_spec)."""
    if text in ("kinematic", "twin"):
        return text
    from flight.mavlink_link import parse_link_spec

    try:
        parse_link_spec(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


_LINK_ARGS: dict[str, Any] = {}  # issue 6: --signing-key / --link-timeout, set by _fly


def _make_mavlink_link(spec: str, terrain, config, faults=()):
    """Issue 6: a MavlinkLink to `spec` with the geofence around the terrain."""
    from flight.mavlink_link import MavlinkConfig, MavlinkLink, load_signing_key

    if faults:
        raise UsageError("--fault needs the twin (--link twin)")
    timeout = float(_LINK_ARGS.get("link_timeout") or 10.0)
    if not timeout > 0:
        raise UsageError(f"--link-timeout must be > 0, got {timeout}")
    key_path = _LINK_ARGS.get("signing_key")
    key = load_signing_key(key_path) if key_path else None
    return MavlinkLink(spec, terrain.bounds, MavlinkConfig(link_timeout=timeout,
                                                           speed=config.speed), key)


def _sitl_faults(args: argparse.Namespace) -> dict:
    """Issue 6: SitlVehicle's test-only fault options from --stop-heartbeat-after and
    --range-fault KIND[@SIM_S]."""
    faults: dict[str, Any] = {}
    if args.stop_heartbeat_after is not None:
        if not args.stop_heartbeat_after >= 0:
            raise UsageError(f"--stop-heartbeat-after must be >= 0, got "
                             f"{args.stop_heartbeat_after}")
        faults["heartbeat_stop_s"] = args.stop_heartbeat_after
    if args.range_fault is not None:
        kind, _, start = args.range_fault.partition("@")
        try:
            faults["range_fault_start"] = float(start) if start else 0.0
        except ValueError:
            raise UsageError(f"--range-fault takes KIND[@SIM_S], got {args.range_fault!r}") \
                from None
        from flight.sitl import RANGE_FAULTS

        if kind not in RANGE_FAULTS:
            raise UsageError(f"--range-fault must be one of {', '.join(RANGE_FAULTS)}, got "
                             f"{kind!r}")
        faults["range_fault"] = kind
    return faults


def _sitl(args: argparse.Namespace) -> int:
    """Issue 6: `bopomdp sitl`."""
    from flight.mavlink_link import load_signing_key
    from flight.mission import terrain_stream
    from flight.sitl import serve
    from twin.models.terrain_gen import make_terrain

    if not 0 < args.port < 65536:
        raise UsageError(f"--port must be in 1..65535, got {args.port}")
    if not args.speed > 0:
        raise UsageError(f"--speed must be > 0, got {args.speed}")
    start = None
    if args.start is not None:
        try:
            x, y = (float(v) for v in args.start.split(","))
        except ValueError:
            raise UsageError(f"--start takes X,Y in metres, got {args.start!r}") from None
        start = (x, y)
    terrain = make_terrain(args.terrain, terrain_stream(args.seed), args.terrain_size)
    key = load_signing_key(args.signing_key) if args.signing_key else None
    print(f"sitl: {args.terrain} twin on udp {args.host}:{args.port} at {args.speed:g}x real "
          f"time{' (signed)' if key else ''}", flush=True)
    stats = serve(terrain, args.port, args.host, args.speed, key, start, args.seed,
                  args.duration, Path(args.stats) if args.stats else None,
                  faults=_sitl_faults(args))
    print(f"sitl: {stats.setpoints} setpoints, {stats.bad_frames} bad frames", flush=True)
    return 0


def _make_link(kind: str, terrain, config, rng: np.random.Generator, faults=()):
    if kind not in ("kinematic", "twin"):  # issue 6
        return _make_mavlink_link(kind, terrain, config, faults)
    if kind == "kinematic":
        from flight.kinematic import KinematicLink

        if faults:
            raise UsageError("--fault needs the twin (--link twin)")

        return KinematicLink(terrain, config.noise_std, rng, speed=config.speed)
    try:
        from flight.twin_link import mission_twin_link
    except ImportError as exc:
        raise UsageError(f"the MuJoCo twin link is not available ({exc}); "
                         f"use --link kinematic") from None
    return mission_twin_link(terrain, config, rng, faults)


def _fly(args: argparse.Namespace) -> int:
    from flight.viz import MODES, RecorderProcess

    # The recorder's process starts first, so that its imports (rerun, matplotlib, the GP)
    # run beside this process's own (MuJoCo, the planner) and the twin's build.
    mode = args.rerun[0]
    process = RecorderProcess() if mode in MODES and mode != "off" else None
    try:
        return _fly_with(args, process)
    finally:
        if process is not None:
            process.stop()  # only if no recording took it (a bad argument, say)


def _fly_with(args: argparse.Namespace, process) -> int:
    from flight import report
    from flight.experiment import prepare_out_dir
    from flight.mission import (
        MissionConfig,
        build_planner,
        check_altitude,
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
    resume, faults, link_kind, stored = _resume_and_faults(args)  # issue 8
    if stored is not None:
        config = MissionConfig.from_dict(stored, source=f"{args.resume}/run.json", **flags)
    elif args.config is not None:
        config = MissionConfig.from_toml(args.config, **flags)
    else:
        config = MissionConfig().override(**flags)
    terrain = make_terrain(config.terrain, terrain_stream(config.seed), config.terrain_size)
    check_altitude(config, terrain)
    out = prepare_out_dir(args.resume or args.out
                          or f"runs/fly-{time.strftime('%Y%m%d-%H%M%S')}")
    start_rng, planner_rng, sensor_rng = mission_streams(config.seed, 0,
                                                         planner_index(config.planner))
    planner = build_planner(config, planner_rng)
    viz_config = _viz_config(args.rerun, out)
    if resume is None:
        from flight.resume import write_run_info

        (out / "observations.csv").unlink(missing_ok=True)  # a new flight starts a new log
        (out / "steps.csv").unlink(missing_ok=True)
        write_run_info(out, {"config": _json_config(config), "link": link_kind,
                             "faults": [str(f) for f in faults]})
    elif viz_config.path is not None:  # keep the interrupted flight's recording
        from dataclasses import replace

        viz_config = replace(viz_config, path=out / "flight-resume.rrd")
    recorder = FlightRecorder(viz_config, altitude=config.altitude, process=process)
    _LINK_ARGS.update(signing_key=args.signing_key, link_timeout=args.link_timeout)  # issue 6
    try:
        link = _make_link(link_kind, terrain, config, sensor_rng, faults)
    except BaseException:
        recorder.close()
        raise
    mviz = MissionViz(recorder, terrain)

    sim_time_s = [0.0]  # the link's simulated clock after the last action, if it has one

    def progress(rec) -> None:
        sim_time_s[0] = float(rec.samples.info.get("sim_time", sim_time_s[0]))
        mviz.on_step(rec)
        if not args.quiet:
            print(f"step {rec.step:3d}/{config.steps}: reward {rec.reward:8.3f}, accumulated "
                  f"{rec.accumulated:9.3f}, planning {rec.planning_time_s:6.2f} s, "
                  f"end ({rec.action.end.x:+.2f}, {rec.action.end.y:+.2f}) m", flush=True)

    t0 = time.perf_counter()
    try:
        from flight.defence import DefenceConfig

        result = run_mission(config, link, planner, terrain, start_rng, out_dir=out,
                             on_step=progress, defence=DefenceConfig(), resume=resume,
                             guard=_mission_guard(args))  # issue 6: guard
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
        "accumulated_reward": float(result.accumulated[-1]) if len(result.accumulated) else 0.0,
        "steps_flown": int(len(result.rewards)),
        "rewards": [float(r) for r in result.rewards],
        "path": result.path.tolist(),
        "observations": int(len(result.samples_z)),
        "link": link_kind,
        "status": result.status,
        "rejected": result.rejected,
        # Issue 6: why a failsafe stopped the flight; telemetry the MAVLink link refused.
        "stop_reason": result.reason,
        "telemetry_rejected": dict(getattr(getattr(link, "telemetry", None), "rejected", {})),
        "faults": [str(f) for f in faults],
        "wall_time_s": wall,
        "config": _json_config(config),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    report.write_reconstruction_ply(out / "reconstruction.ply", grid)
    report.plot_belief(out / "belief.png", grid, terrain, result.path)
    print(f"RMSE {summary['rmse']:.4f} m (prior {summary['prior_rmse']:.4f} m), WRMSE "
          f"{summary['wrmse']:.4f} m, MNLL {summary['mnll']:.3f}; wrote {out}")
    return _failsafe_exit(result)  # issue 6


def _mission_guard(args: argparse.Namespace):
    """Issue 6: a MissionGuard for --time-limit, or None."""
    if getattr(args, "time_limit", None) is None:
        return None
    from flight.failsafe import FailsafeConfig, MissionGuard

    if not args.time_limit > 0:
        raise UsageError(f"--time-limit must be > 0, got {args.time_limit}")
    return MissionGuard(FailsafeConfig(mission_time_s=args.time_limit))


def _failsafe_exit(result) -> int:
    """Issue 6: 0, or EXIT_FAILSAFE with one line on stderr when a link failsafe (link
    lost, too low, geofence) stopped the flight; a time limit is a clean stop (a line on
    stdout, 0)."""
    if result.status == "time_limit":
        print(f"{PROG}: stopped: {result.reason}; landed")
    elif result.status in ("link_lost", "low_altitude", "geofence_breach"):
        print(f"{PROG}: error: failsafe {result.status}: {result.reason}", file=sys.stderr)
        return EXIT_FAILSAFE
    return 0


def _resume_and_faults(args: argparse.Namespace):
    """(ResumeState or None, faults, link kind, stored config dict or None) from --resume
    and --fault (issue 8). A resumed flight keeps its run.json link and, unless --fault is
    given again, its faults."""
    from twin.faults import parse_fault

    faults = tuple(parse_fault(f) for f in args.fault or ())
    if args.resume is None:
        return None, faults, args.link, None
    from flight.resume import load_resume, read_run_info

    info = read_run_info(args.resume)
    if not faults:
        faults = tuple(parse_fault(f) for f in info.get("faults", []))
    return load_resume(args.resume), faults, info["link"], info["config"]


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
        if args.command == "sitl":  # issue 6
            return _sitl(args)
        if args.command == "faults":
            from flight import campaign

            return campaign.main(args)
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
