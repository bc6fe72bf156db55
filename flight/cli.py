"""The `bopomdp` command: argparse and dispatch (flight.commands does the work).

Bad input (an unknown planner or terrain, a non-positive count, an unwritable or used output
folder, malformed TOML, an unknown config key, a flight altitude below the terrain, NaN
heights, an unreachable vehicle) prints one line `bopomdp: error: ...` on stderr and exits
with status 2, never a traceback; BOPOMDP_DEBUG=1 shows the traceback instead. A failsafe
that stopped a flight (a full disk among them) exits with status 3, an experiment with runs
that failed after their retries, or a flight whose recording alone failed, with status 1,
a Ctrl-C at any moment with one line and status 130 (flight.interrupt).
"""

from __future__ import annotations

import argparse
import atexit
import gc
import os
import re
import sys
from collections.abc import Sequence
from typing import NoReturn

from flight.output.console import open_closed_standard_streams

open_closed_standard_streams()  # before any file is opened: none may take their numbers
# At exit the interpreter's last garbage collections walk every object left (scipy's,
# matplotlib's, MuJoCo's: half a second of a flight's exit); the command has closed what it
# wrote by then (its files, run folders, the recorder joined), so they are skipped.
atexit.register(gc.freeze)

from flight.exits import EXIT_INTERRUPTED, EXIT_PARTIAL, EXIT_USAGE  # noqa: E402
from flight.interrupt import (  # noqa: E402
    INTERRUPTED,
    as_stop_signal,
    quiet_interrupt,
    stop_signals_interrupt,
)

with quiet_interrupt():  # a Ctrl-C during these imports: one line, not their traceback
    from flight.config import ConfigError
    from flight.environment import check_mujoco_gl, check_working_directory
    from flight.experiments.config import (
        BEHAVIOUR_DEFAULTS,
        DEFAULT_PLANNERS,
        DEFAULT_TRIALS,
        EXECUTORS,
        EXPERIMENT_DEFAULTS,
        EXPERIMENT_LINKS,
    )
    from flight.limits import describe_limits
    from flight.links.protocol import LinkError
    from flight.mission.config import BELIEFS, HYPER_MODES, LEARNING_FLAGS
    from flight.mission.config import MissionConfig as M
    from flight.output.console import guarded_streams, lost
    from flight.output.durable import os_error_line, os_error_text
    from flight.output.recorder import MODES
    from flight.output.run_folder import release_all
    from planner.hyper import MEAN_MODELS
    from planner.kernels import KERNELS
    from planner.planners import PLANNERS
    from planner.reward import REWARD_UNITS, SIGMA_READINGS
    from twin.faults import describe_faults
    from twin.models.terrain_gen import GENERATORS
    from twin.sitl.link_faults import RANGE_FAULTS

PROG = "bopomdp"
COMMANDS = ("fly", "experiment", "compare", "sitl", "faults", "view")
MUJOCO_COMMANDS = ("fly", "experiment", "sitl", "faults")  # those that may load the twin
TERRAINS = ", ".join(GENERATORS)
LIMITS_HELP = (f"Limits (flight.limits; past one, a one-line refusal before anything is "
               f"allocated): {describe_limits()}.")


class UsageError(ConfigError):
    """Bad command-line input (one-line message)."""


class _Parser(argparse.ArgumentParser):
    """argparse with a single-line error and exit status 2 (no multi-line usage dump), and
    defaults shown in the help."""

    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("formatter_class", argparse.RawDescriptionHelpFormatter)
        super().__init__(*args, **kwargs)
        # A value that starts with a minus and a number is a value, not a flag: argparse
        # knows only plain negative numbers, so `--terrain-size -5x5` (refused in our words
        # when written --terrain-size=-5x5), `sitl --start -1,0` (a start west of the
        # origin) and `--kappa -inf` were "expected one argument". No flag of ours looks so.
        self._negative_number_matcher = re.compile(r"^-(\.?\d|inf|nan)", re.IGNORECASE)

    def error(self, message: str) -> NoReturn:
        raise UsageError(" ".join(message.split()))


def _version() -> str:
    from importlib import metadata  # lazy: 25 ms of every command's start, for --version

    try:
        return metadata.version("bopomdp-twin")
    except metadata.PackageNotFoundError:  # run from a checkout without installing it
        return "unknown (not installed)"


class _VersionAction(argparse.Action):
    """--version, argparse's own but looking the version up only when asked."""

    def __init__(self, option_strings: list[str], dest: str = argparse.SUPPRESS) -> None:
        super().__init__(option_strings, dest, default=argparse.SUPPRESS, nargs=0,
                         help="show program's version number and exit")

    def __call__(self, parser, namespace, values, option_string=None) -> NoReturn:
        print(f"{PROG} {_version()}")
        parser.exit()


def _link_kind(text: str) -> str:
    """--link: kinematic, twin or a MAVLink address (checked by parse_link_spec)."""
    if text in ("kinematic", "twin"):
        return text
    from flight.links.mavlink.connection import parse_link_spec

    try:
        parse_link_spec(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def _mission_flags(p: argparse.ArgumentParser, defaults: dict) -> None:
    """The mission flags fly and experiment share; `defaults` where a command's differ from
    MissionConfig's (EXPERIMENT_DEFAULTS)."""
    d = {"steps": M.steps, "kappa": M.kappa, "terrain": M.terrain, "hyper": M.hyper,
         "terrain_scale": M.terrain_scale, **defaults}
    steps, kappa, terrain = d["steps"], d["kappa"], d["terrain"]
    p.add_argument("--terrain", default=None, metavar="NAME|FILE",
                   help=f"a generator ({TERRAINS}), a .npy/.png height map (with "
                        f"--terrain-size) or an .stl/.obj/.ply mesh (default {terrain})")
    p.add_argument("--terrain-size", default=None, metavar="WxD",
                   help="extent in metres, e.g. 20x20, of a generator or height map (a "
                        "mesh has its own; default: the generator's, 10x10; 3x3 for props)")
    p.add_argument("--steps", type=int, default=None,
                   help=f"actions per flight (default {steps})")
    p.add_argument("--kappa", type=float, default=None,
                   help=f"exploration weight of Eq. traj_val_belief (default {kappa:g})")
    p.add_argument("--depth", type=int, default=None,
                   help=f"MCTS look-ahead, actions (default {M.depth})")
    p.add_argument("--seed", type=int, default=None,
                   help=f"seed of every random stream (default {M.seed})")
    p.add_argument("--terrain-scale", type=float, default=None, metavar="K",
                   help=f"multiply every terrain height by K (default {d['terrain_scale']:g})")
    p.add_argument("--hyper", choices=HYPER_MODES, default=None,
                   help=f"the belief's kernel, noise and mean: fixed (the paper) or learned "
                        f"online by MAP (default {d['hyper']})")
    p.add_argument("--mean-model", choices=MEAN_MODELS, default=None,
                   help=f"a learned belief's prior mean (default {M.mean_model}: the "
                        f"generalised-least-squares constant; planner/hyper.py)")
    p.add_argument("--reward-units", choices=REWARD_UNITS, default=None,
                   help=f"the reward's units: kernel (slopes and sigma in the belief "
                        f"kernel's units, the paper's sum under its fixed kernel) or paper "
                        f"(metres as they are) (default {M.reward_units})")
    p.add_argument("--belief", choices=BELIEFS, default=None,
                   help=f"the terrain belief: exact (the dense GP), local (planned on its "
                        f"exact local posterior) or sparse (an inducing-point map bounded in "
                        f"memory) (default {M.belief})")
    p.add_argument("--samples-per-action", type=int, default=None, metavar="N",
                   help=f"readings the kinematic link takes along each action, the sensor's "
                        f"rate (default {M.samples_per_action}, the paper's)")
    p.add_argument("--range-rate-hz", type=float, default=None, metavar="HZ",
                   help=f"the twin's rangefinder readings a second of flight (default "
                        f"{M.range_rate_hz:g}; readings an action: its seconds x HZ)")
    p.add_argument("--reward-points", type=int, default=None, metavar="N",
                   help=f"the points of each action the reward sums over (default "
                        f"{M.reward_points}, the paper's)")
    p.add_argument("--max-turn-deg", type=float, default=None, metavar="DEG",
                   help=f"the widest turn of an action: the discrete set's 30 degree steps "
                        f"and the continuous turn reach it (default {M.max_turn_deg:g}: the "
                        f"paper's five)")
    p.add_argument("--discrete-turn-deg", type=float, default=None, metavar="DEG",
                   help="the widest turn of the discrete set alone, at most --max-turn-deg: "
                        "the continuous planners seed each node with it and widen over the "
                        "whole --max-turn-deg (default: --max-turn-deg)")
    p.add_argument("--widen-k", type=float, default=None, metavar="K",
                   help=f"the continuous planners' progressive widening: at most "
                        f"max(offered, floor(K sqrt N)) children a node after N visits "
                        f"(default {M.widen_k:g})")
    p.add_argument("--widen-batch", type=int, default=None, metavar="Q",
                   help=f"the continuous planners' widening proposes Q children at once "
                        f"(GP-BUCB), their first visits evaluated in one product "
                        f"(default {M.widen_batch})")
    p.add_argument("--refit-every", type=int, default=None, metavar="N",
                   help=f"refit a learned belief every N steps (default {M.refit_every})")
    p.add_argument("--first-fit-span", type=float, default=None, metavar="M",
                   help=f"a learned belief's first fit waits until the readings span M "
                        f"metres (largest pairwise distance; default {M.first_fit_span:g}: "
                        f"no wait)")
    p.add_argument("--config", default=None, metavar="TOML",
                   help="a mission TOML file of MissionConfig keys (flags override it; "
                        "examples/props.toml)")


def _fly_parser(sub) -> None:
    fly = sub.add_parser(
        "fly", help="fly one mapping mission and write a run folder",
        description="Fly one mapping mission (plan a spline with the planner, fly it, "
                    "measure the ground, update the GP belief) and write a run folder: "
                    "observations.csv, steps.csv, run.json, summary.json, "
                    "reconstruction.ply, belief.png, flight.rrd (docs/formats.md).",
        epilog=LIMITS_HELP)
    _mission_flags(fly, {})
    fly.add_argument("--planner", default=None,
                     help=f"{', '.join(PLANNERS)} (default {M.planner}; exhaustive: every "
                          f"action sequence, the oracle MCTS is tested against)")
    fly.add_argument("--kernel", default=None,
                     help=f"the GP's kernel: {', '.join(KERNELS)} (default {M.kernel})")
    fly.add_argument("--out", default=None, metavar="DIR",
                     help="run folder, missing or empty (default runs/fly-TIME)")
    fly.add_argument("--force", action="store_true",
                     help="fly into a --out that holds a finished flight, replacing its files (a "
                          "flight that did not finish is refused: --resume it)")
    fly.add_argument("--link", type=_link_kind, default=None,
                     help="kinematic: the paper's ideal point robot; twin: the MuJoCo "
                          "quadrotor (default); or a MAVLink vehicle: mavlink://HOST:PORT, "
                          "udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, /dev/TTY:BAUD")
    fly.add_argument("--signing-key", default=None, metavar="FILE",
                     help="MAVLink 2 signing key: a 32-byte file, or a passphrase file "
                          "(SHA-256); unsigned frames are then refused")
    fly.add_argument("--link-timeout", type=float, default=10.0, metavar="S",
                     help="seconds to wait for the vehicle's heartbeat and acks (default 10)")
    fly.add_argument("--time-limit", type=float, default=None, metavar="S",
                     help="mission time limit, wall seconds from take-off: then hold and "
                          "land (status time_limit in summary.json; default none)")
    fly.add_argument("--quiet", action="store_true", help="no per-step progress lines")
    fly.add_argument("--rerun", nargs="+", default=["file"], metavar="MODE",
                     help=f"{' | '.join(MODES)}: file writes flight.rrd in the run folder "
                          f"(default), spawn opens a live viewer (rerun's `rerun` binary), "
                          f"connect URL streams to a running viewer")
    fly.add_argument("--fault", action="append", default=None, metavar="NAME[:PARAMS]",
                     help="inject a twin fault (repeatable): NAME[:start=S,duration=D,"
                          "strength=X] or NAME:S,D,X, S and D in sim seconds (default start "
                          "4, duration 3). Names: " + describe_faults().replace("%", "%%")
                          + " (docs/faults.md)")
    fly.add_argument("--resume", default=None, metavar="RUN_DIR",
                     help="continue the interrupted flight in RUN_DIR (its run.json, "
                          "steps.csv and observations.csv) to its total number of steps, "
                          "writing what an uninterrupted flight would have; mission flags, "
                          "--config, --link and --fault must equal the recorded ones; a "
                          "MAVLink vehicle still in the air is taken back there, not armed "
                          "or taken off again")


def _experiment_parser(sub) -> None:
    exp = sub.add_parser(
        "experiment", help="the paper's planner comparisons (Table I, Figures accRewExp "
                           "and compTraj)",
        description="Trials x planners on the paper's ideal point robot, on a local process "
                    "pool or Ray; writes trials.csv, trial_metrics.csv, summary.json, "
                    "table1.md and accumulated_reward.png (docs/formats.md). Crash-safe: "
                    "--resume continues an interrupted run to the same files.",
        epilog=LIMITS_HELP)
    e = EXPERIMENT_DEFAULTS
    _mission_flags(exp, e)
    exp.add_argument("--planners", default=None, metavar="A,B,...",
                     help=f"comma-separated, from {', '.join(PLANNERS)} (default "
                          f"{','.join(DEFAULT_PLANNERS)})")
    exp.add_argument("--link", choices=EXPERIMENT_LINKS, default=None,
                     help="what every trial flies: kinematic (the paper's point robot, "
                          "undefended) or twin (the MuJoCo twin, far slower, flying `bopomdp "
                          "fly`'s mission with its defence) (default kinematic)")
    exp.add_argument("--trials", type=int, default=None,
                     help=f"trials per planner (default {DEFAULT_TRIALS})")
    exp.add_argument("--sigma", choices=SIGMA_READINGS, default=None,
                     help=f"the reward's sigma: posterior std or variance (default {M.sigma})")
    exp.add_argument("--iterations", type=int, default=None,
                     help=f"MCTS iterations per decision (default {M.iterations})")
    exp.add_argument("--workers", type=int, default=None,
                     help="concurrent runs (default: every core, or every CPU of the Ray "
                          "cluster)")
    exp.add_argument("--executor", choices=EXECUTORS, default="local",
                     help="local: a process pool on this machine (default); ray: one Ray "
                          "task per (planner, trial) (needs the 'cluster' extra)")
    exp.add_argument("--address", default=None,
                     help="Ray cluster: auto (the cluster of `ray start`) or "
                          "ray://HOST:PORT (Ray client); default a private local Ray")
    exp.add_argument("--retries", type=int, default=2,
                     help="further attempts of a failing run before it is reported "
                          "(default 2)")
    exp.add_argument("--sweep", default=None, metavar="TOML",
                     help="a grid of terrains, kappas, depths, sigmas and planners, one "
                          "sub-folder per cell and sweep.md (README: Sweeps)")
    exp.add_argument("--resume", default=None, metavar="DIR",
                     help="continue the interrupted run in DIR (its config.json defines "
                          "it; flags may not change it)")
    b = BEHAVIOUR_DEFAULTS
    exp.add_argument("--figure", choices=("behaviour",), default=None,
                     help=f"draw Figure compTraj (myopic explorer beside myopic, trial 0's "
                          f"start) into behaviour.png instead; its defaults: terrain "
                          f"{b['terrain']}, {b['steps']} steps, kappa {b['kappa']:g}")
    exp.add_argument("--out", default=None, metavar="DIR",
                     help="output folder (default runs/experiment-TIME, runs/sweep-TIME or "
                          "runs/behaviour-TIME)")
    exp.add_argument("--quiet", action="store_true", help="no progress")


def _sitl_parser(sub) -> None:
    sitl = sub.add_parser(
        "sitl", help="run the MuJoCo twin as a PX4-like MAVLink vehicle",
        description="The MuJoCo twin as a PX4-like MAVLink 2 vehicle on a UDP port: fly it "
                    "with `bopomdp fly --link mavlink://HOST:PORT`, MAVSDK or a ground "
                    "station (README: Flying a real drone over MAVLink).")
    sitl.add_argument("--terrain", default="hills", help="terrain name or file (default hills)")
    sitl.add_argument("--terrain-size", default=None, metavar="WxD",
                      help="extent in metres (default: the generator's)")
    sitl.add_argument("--seed", type=int, default=0, help="terrain and sensor seed (default 0)")
    sitl.add_argument("--host", default="127.0.0.1",
                      help="address to listen on (default 127.0.0.1)")
    sitl.add_argument("--port", type=int, default=14540, help="UDP port (default 14540)")
    sitl.add_argument("--speed", type=float, default=1.0,
                      help="sim seconds per wall second (default 1)")
    sitl.add_argument("--start", default=None, metavar="X,Y",
                      help="where the vehicle stands, m (default the terrain's centre)")
    sitl.add_argument("--autopilot", default="px4", metavar="px4|ardupilot",
                      help="announce itself as PX4 (OFFBOARD) or ArduCopter (GUIDED) "
                           "(default px4)")
    sitl.add_argument("--signing-key", default=None, metavar="FILE", help="as for fly")
    sitl.add_argument("--duration", type=float, default=None,
                      help="exit after S wall seconds (default: run until stopped)")
    sitl.add_argument("--stats", default=None, metavar="FILE",
                      help="write setpoint timing and bad-frame counts as JSON on exit")
    sitl.add_argument("--stop-heartbeat-after", type=float, default=None, metavar="S",
                      help="testing: stop sending HEARTBEAT S wall seconds after arming")
    sitl.add_argument("--range-fault", default=None, metavar="KIND[@S|@Dm]",
                      help=f"testing: DISTANCE_SENSOR goes {', '.join(RANGE_FAULTS)} (under "
                           f"the minimum height above ground) S sim seconds after arming, "
                           f"or once the vehicle is D m from where it armed (e.g. low@1.5m)")
    sitl.add_argument("--param", action="append", default=None, metavar="NAME=VALUE",
                      help="set one of the PX4 parameters it obeys at boot, as a ground "
                           "station would (repeatable), e.g. COM_OBL_RC_ACT=0: after an "
                           "offboard loss it hovers in POSCTL instead of landing")
    sitl.add_argument("--pilot-takeover", type=float, default=None, metavar="D",
                      help="testing: a pilot takes over (an RC switch to POSCTL, ArduPilot "
                           "LOITER) once the vehicle is D m from where it armed")


def _faults_parser(sub) -> None:
    faults = sub.add_parser(
        "faults", help="the fault campaign: every fault at a few strengths over seeds",
        description="Every twin fault at two strengths (and a 30 s tracking loss) over "
                    "seeds, each a short defended twin mission against the fault-free one: "
                    "faults.csv, faults.md and one sub-folder of logs per run, named by "
                    "its case (docs/faults.md). Faults: " + describe_faults().replace("%", "%%"))
    faults.add_argument("--seeds", type=int, default=None, help="seeds per case (default 3)")
    faults.add_argument("--steps", type=int, default=None,
                        help="actions per mission (default 8)")
    faults.add_argument("--iterations", type=int, default=None,
                        help="MCTS iterations per decision (default 20)")
    faults.add_argument("--depth", type=int, default=None,
                        help="MCTS look-ahead (default 2)")
    faults.add_argument("--fault", action="append", default=None, metavar="NAME[:PARAMS]",
                        help="run only these cases (repeatable; default: every fault at "
                             "two strengths, plus a 30 s tracking loss)")
    faults.add_argument("--clearance", type=float, default=None,
                        help="a true clearance over the terrain below this is a crash, m "
                             "(default 0.15: the frame's half height plus margin; below "
                             "0.3, what the altitude keeps over the highest point)")
    faults.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    faults.add_argument("--out", default=None, help="output folder (default runs/faults-TIME)")
    faults.add_argument("--resume", default=None, metavar="DIR",
                        help="continue the campaign in DIR (killed, or stopped by Ctrl-C): "
                             "run only what it had not finished, then write its tables; a "
                             "flag that would change the campaign is refused")
    faults.add_argument("--doc", default=None, metavar="MD",
                        help="also write the table into this markdown file between "
                             "<!-- campaign --> and <!-- /campaign --> (docs/faults.md)")
    faults.add_argument("--quiet", action="store_true", help="no progress")


def _compare_parser(sub) -> None:
    compare = sub.add_parser(
        "compare", help="one planner of an experiment run against another, trial by trial",
        description="Pair one planner's trials in one experiment run (or sweep cell: "
                    "SWEEP/CELL) with another planner's in the same run or another, trial "
                    "by trial (trial i starts every planner of a seed from one pose): A minus "
                    "B on accumulated reward, RMSE, WRMSE and MNLL, with 95 %% intervals, "
                    "Wilcoxon p-values and the trials higher and lower. Runs whose trials "
                    "fly other flights (terrain, steps, seed, sensor, ...) are refused; the "
                    "settings that differ are listed. The folders are only read.")
    compare.add_argument("run_a", metavar="RUN_A", help="an experiment's run folder")
    compare.add_argument("planner_a", metavar="PLANNER_A", help="a planner it ran")
    compare.add_argument("run_b", metavar="RUN_B",
                         help="the same run folder or another")
    compare.add_argument("planner_b", metavar="PLANNER_B", help="a planner that ran")
    compare.add_argument("--json", action="store_true",
                         help="print the comparison as JSON (summary.json's paired entry, "
                              "the settings that differ, the median planning times)")


def _view_parser(sub) -> None:
    view = sub.add_parser(
        "view", help="open a run's recording in the rerun viewer",
        description="Open a run's recordings in rerun's viewer: flight.rrd, and "
                    "flight-resume.rrd too when the flight was resumed.")
    view.add_argument("run", help="a run folder (or one .rrd file)")
    instead = view.add_mutually_exclusive_group()
    instead.add_argument("--check", action="store_true",
                         help="do not open a viewer: read the recordings back and list what "
                              "they hold (entity, rows, steps)")
    instead.add_argument("--screenshot", metavar="PNG", default=None,
                         help="do not open a viewer: write a picture of the recordings in "
                              "rerun's web viewer, drawn in headless Chromium (needs "
                              "Playwright and /usr/bin/chromium; about a minute)")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of `bopomdp` with its subcommands."""
    parser = _Parser(prog=PROG, description="A quadrotor digital twin that maps terrain "
                     "with BO-POMDP (Morere, Marchant, Ramos, ICRA 2017). `bopomdp COMMAND "
                     "--help` lists a command's flags.")
    parser.add_argument("--version", action=_VersionAction)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for add in (_fly_parser, _experiment_parser, _compare_parser, _sitl_parser, _faults_parser,
                _view_parser):
        add(sub)
    return parser


def _signing_key(path: str | None) -> bytes | None:
    if path is None:
        return None
    from flight.links.mavlink.connection import load_signing_key

    return load_signing_key(path)


def _dispatch(args: argparse.Namespace, argv: Sequence[str] | None) -> int:
    if args.command is None:
        raise UsageError(f"a command is required: one of {', '.join(COMMANDS)} (bopomdp "
                         f"--help, bopomdp COMMAND --help)")
    check_working_directory()
    if args.command in MUJOCO_COMMANDS:
        check_mujoco_gl()
    for flag in ("out", "resume"):  # "" is the working directory to Path: never meant
        if getattr(args, flag, None) == "":
            raise UsageError(f"--{flag} must name a folder, got ''")
    if args.command == "fly":
        from flight.commands import fly

        flags = dict(terrain=args.terrain, terrain_size=args.terrain_size,
                     planner=args.planner, steps=args.steps, depth=args.depth,
                     kappa=args.kappa, kernel=args.kernel, seed=args.seed,
                     **{key: getattr(args, key) for key in LEARNING_FLAGS})
        return fly.run(args, flags, _signing_key(args.signing_key))
    if args.command == "experiment":
        from flight.commands import experiment

        return experiment.run(args)
    if args.command == "compare":
        from flight.commands import compare

        return compare.run(args)
    if args.command == "sitl":
        from flight.commands import sitl

        return sitl.run(args, _signing_key(args.signing_key))
    if args.command == "faults":
        from flight.commands import faults

        return faults.run(args, list(argv) if argv is not None else None)
    from flight.commands import view

    return view.run(args)


def main(argv: Sequence[str] | None = None) -> int:
    """Run `bopomdp`; returns the exit status (0, or 2 on bad input). Its stdout or stderr
    refusing lines (a reader gone, a full device) drops them, never the run
    (flight.output.console); a device that refused them turns status 0 into 1, said on
    stderr when stderr is not the one."""
    with guarded_streams():
        status = _main(argv)
        gone = lost()
        if not gone or status != 0:
            return status
        if sys.stderr not in gone:
            print(f"{PROG}: error: {gone[0].name} refused its lines "
                  f"({os_error_text(gone[0].error)}): they were dropped; the run's files "
                  f"are whole", file=sys.stderr)
        return EXIT_PARTIAL


def _main(argv: Sequence[str] | None) -> int:
    debug = os.environ.get("BOPOMDP_DEBUG") == "1"
    try:
        with stop_signals_interrupt():
            return _dispatch(build_parser().parse_args(argv), argv)
    except (ValueError, OSError, LinkError) as exc:  # ConfigError, TerrainError, ...
        if debug:
            raise
        text = os_error_line(exc) if isinstance(exc, OSError) else str(exc)
        message = " ".join(text.split()) or type(exc).__name__
        print(f"{PROG}: error: {message}", file=sys.stderr)
        return EXIT_USAGE
    except MemoryError:
        if debug:
            raise
        print(f"{PROG}: error: out of memory (a terrain, an area or a flight too large for "
              f"this machine)", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt as exc:
        stop = as_stop_signal(exc)  # SIGTERM, SIGHUP: as a Ctrl-C (flight.interrupt)
        print(INTERRUPTED if stop is None else stop.line, file=sys.stderr)
        return EXIT_INTERRUPTED if stop is None else stop.status
    finally:
        release_all()  # the run folders' writer locks end with the command


if __name__ == "__main__":
    sys.exit(main())
