"""`bopomdp fly`: one mapping mission into a run folder.

Everything that can be refused is checked before the folder is touched: the config, the
terrain and altitude, the link and its faults, the rerun mode (a live viewer needs the rerun
binary), the signing key. Then the folder (new, or --force to replace a finished flight's
files, or --resume to continue one: a flight that did not finish is only ever written by
--resume), run.json, the recording, the link, the mission; at the
end summary.json, reconstruction.ply and belief.png (docs/formats.md has every column and
key), and only then is the recording closed: a recording that failed (a full disk, a viewer
not there or gone) costs itself alone, one line and status 1. A disk that fills under the
logs is a failsafe (status 3: landed, the rows written before whole). A flight that fails
before it measured anything leaves nothing behind.
"""

from __future__ import annotations

import contextlib
import json
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from flight.config import ConfigError, known_keys, load_toml, record_differences, reject_unknown
from flight.exits import EXIT_PARTIAL, EXIT_SAFE_STOP
from flight.links.protocol import DroneLink
from flight.mission.build import (
    build_planner,
    check_altitude,
    make_learner,
    mission_terrain,
    terrain_digest,
)
from flight.mission.config import MissionConfig
from flight.mission.defence import DefenceConfig
from flight.mission.guard import MissionGuard
from flight.mission.loop import OBSERVATIONS_FILE, STEPS_FILE, MissionResult, run_mission
from flight.mission.resume import (
    RUN_INFO,
    ResumeState,
    load_resume,
    read_run_info,
    write_run_info,
)
from flight.mission.streams import learning_stream, mission_streams, planner_index
from flight.output import pictures
from flight.output.durable import (
    DISK_REFUSED_ERRNOS,
    DISK_STATUS_NAMES,
    disk_status,
    disk_words,
    os_error_text,
    refused_errno,
    write_json,
)
from flight.output.mission_viz import MissionViz
from flight.output.recorder import (
    MODES,
    FlightRecorder,
    RecorderError,
    RecorderProcess,
    VizConfig,
    viewer_executable,
)
from flight.output.rrd import RECORDING, RESUMED_RECORDING, next_recording
from flight.output.run_folder import RunFolder, open_new_folder
from twin.faults import FaultSpec, parse_fault
from twin.models.terrain_gen import Terrain

SUMMARY, RECONSTRUCTION, BELIEF = "summary.json", "reconstruction.ply", "belief.png"
FLY_FILES = (OBSERVATIONS_FILE, STEPS_FILE, RUN_INFO, SUMMARY, RECONSTRUCTION, BELIEF,
             RECORDING, RESUMED_RECORDING, "flight-resume-*.rrd")
LINK_KINDS = ("kinematic", "twin")  # besides MAVLink addresses
DEFAULT_LINK = "twin"
FAILSAFE_STATUSES = ("link_lost", "low_altitude", "geofence_breach", "mode_changed",
                     *DISK_STATUS_NAMES)
DEFAULT_LINK_TIMEOUT_S = 10.0


@dataclass(frozen=True)
class LinkOptions:
    """How to reach the vehicle: `kind` (kinematic, twin, or a MAVLink address), the MAVLink
    signing key (bytes) and link timeout (wall s)."""

    kind: str = "twin"
    signing_key: bytes | None = None
    link_timeout: float = DEFAULT_LINK_TIMEOUT_S

    def __post_init__(self) -> None:
        if not self.link_timeout > 0:
            raise ConfigError(f"--link-timeout must be > 0, got {self.link_timeout}")


def check_link(kind: str, faults: tuple[FaultSpec, ...]) -> None:
    """ConfigError unless `kind` can fly `faults` (only the twin injects them)."""
    if faults and kind != "twin":
        raise ConfigError("--fault needs the twin (--link twin)")


def mavlink_origin(terrain: Terrain) -> tuple[float, float, float]:
    """Where a MAVLink vehicle's local origin (its take-off point) is in the mission's world:
    on the ground at the terrain's centre, where `bopomdp sitl` stands by default and where a
    real vehicle is to be placed. z is the ground there: a vehicle's estimator starts a few
    millimetres to centimetres higher (the twin's 6 mm), an error the map inherits."""
    x, y = terrain.centre
    return float(x), float(y), float(terrain.height(np.array([[x, y]]))[0])


def make_link(options: LinkOptions, terrain: Terrain, config: MissionConfig,
              rng: np.random.Generator, faults: tuple[FaultSpec, ...] = (),
              progress=None) -> DroneLink:
    """The link `options.kind` names, over `terrain` for mission `config`; rng: the sensor
    stream (the kinematic robot's noise, the twin's streams); progress: a MAVLink link's
    one line per phase goes to it (None: silent)."""
    check_link(options.kind, faults)
    if options.kind == "kinematic":
        from flight.links.kinematic import KinematicLink

        return KinematicLink(terrain, config.noise_std, rng, speed=config.speed,
                             samples_per_action=config.samples_per_action)
    if options.kind == "twin":
        try:
            from flight.links.twin import mission_twin_link
        except ImportError as exc:
            raise ConfigError(f"the MuJoCo twin link is not available ({exc}); "
                              f"use --link kinematic") from None
        return mission_twin_link(terrain, config, rng, faults)
    from flight.links.mavlink.link import MavlinkConfig, MavlinkLink

    return MavlinkLink(options.kind, terrain.bounds,
                       MavlinkConfig(link_timeout=options.link_timeout, speed=config.speed,
                                     origin=mavlink_origin(terrain)),
                       options.signing_key, progress)


def viz_config(words: list[str], out: Path, resumed: bool) -> VizConfig:
    """VizConfig from `--rerun MODE [URL]`; a resumed flight records into flight-resume.rrd
    (flight-resume-2.rrd for a second resume, ...), beside the interrupted one's flight.rrd."""
    mode, rest = words[0], words[1:]
    if mode == "connect":
        if len(rest) != 1:
            raise ConfigError("--rerun connect takes one URL, e.g. "
                              "rerun+http://127.0.0.1:9876/proxy")
        return VizConfig("connect", url=rest[0])
    if rest:
        raise ConfigError(f"--rerun {mode} takes no further argument, got {' '.join(rest)}")
    if mode == "spawn":
        return VizConfig("spawn", viewer=viewer_executable())
    path = next_recording(out, resumed) if mode == "file" else None
    return VizConfig(mode, path=path)


@dataclass(frozen=True)
class FlightPlan:
    """What `bopomdp fly` will fly, every part checked: the mission, its terrain, the link,
    faults, the run it resumes (or None) and the recording."""

    config: MissionConfig
    terrain: Terrain
    link: LinkOptions
    faults: tuple[FaultSpec, ...]
    resume: ResumeState | None
    viz: VizConfig
    guard: MissionGuard | None


def plan_flight(args, flags: dict[str, Any], signing_key: bytes | None) -> FlightPlan:
    """Check everything the flags ask for (flags: the mission keys given on the command
    line). A resumed flight is the one its run.json records (`resumed_config`)."""
    faults = tuple(parse_fault(f) for f in args.fault or ())
    resume, kind = None, args.link or DEFAULT_LINK
    if args.resume is not None:
        info = read_run_info(args.resume)
        config, kind, faults = resumed_config(args, info, flags, faults)
        resume = load_resume(args.resume)
    elif args.config is not None:
        config = MissionConfig.from_toml(args.config, **flags)
    else:
        config = MissionConfig().override(**flags)
    terrain = mission_terrain(config)
    check_altitude(config, terrain)
    link = LinkOptions(kind, signing_key, args.link_timeout)
    check_link(kind, faults)
    config.check_readings(kind)
    out = Path(args.resume or args.out or ".")
    viz = viz_config(args.rerun, out, resumed=resume is not None)
    guard = MissionGuard(args.time_limit) if args.time_limit is not None else None
    return FlightPlan(config, terrain, link, faults, resume, viz, guard)


def resumed_config(args, info: dict[str, Any], flags: dict[str, Any],
                   faults: tuple[FaultSpec, ...]
                   ) -> tuple[MissionConfig, str, tuple[FaultSpec, ...]]:
    """(config, link, faults) of the flight `info` (run.json) records. A flag, a --config
    key, --link or --fault that differs from it is a ConfigError naming every differing
    key: a resumed flight is the recorded one (equal values are accepted). Options of this
    command only (--time-limit, --link-timeout, --rerun, ...) may change."""
    if args.out is not None and Path(args.out).resolve() != Path(args.resume).resolve():
        raise ConfigError(f"--out {args.out} differs from --resume {args.resume}: a resumed "
                          f"flight goes on in its own folder")
    if args.force:
        raise ConfigError("--force does not go with --resume: a resumed flight replaces "
                          "nothing")
    source = f"{args.resume}/{RUN_INFO}"
    recorded = MissionConfig.from_dict(info["config"], source=source)
    given = load_toml(args.config) if args.config is not None else {}
    reject_unknown(given, known_keys(MissionConfig), args.config)
    asked = MissionConfig.from_dict({**recorded.to_dict(), **given}, source=source, **flags)
    diffs = record_differences(recorded.to_dict(), asked.to_dict())
    recorded_faults = tuple(parse_fault(f) for f in info.get("faults", []))
    if args.link is not None and args.link != info["link"]:
        diffs.append(f"link ({info['link']!r} recorded, {args.link!r} now)")
    if faults and [str(f) for f in faults] != [str(f) for f in recorded_faults]:
        diffs.append(f"faults ({[str(f) for f in recorded_faults]} recorded, "
                     f"{[str(f) for f in faults]} now)")
    if "terrain_sha256" in info and info["terrain_sha256"] != terrain_digest(recorded.terrain):
        # (it flew on, its replay warning blaming "another machine or version")
        raise ConfigError(f"cannot resume {args.resume}: the terrain file {recorded.terrain} "
                          f"has changed (or gone) since the flight started (its SHA-256 "
                          f"differs): the steps left would fly another map")
    if diffs:
        raise ConfigError(f"cannot resume {args.resume}: the flags change {'; '.join(diffs)} "
                          f"(a resumed flight is the recorded one: fly a changed one into "
                          f"another --out)")
    return recorded, info["link"], recorded_faults


def flight_summary(result: MissionResult, plan: FlightPlan, link: DroneLink,
                   grid: dict[str, np.ndarray], wall_time_s: float) -> dict[str, Any]:
    """summary.json (docs/formats.md defines every key)."""
    config = plan.config
    return {
        **{k: result.metrics[k] for k in ("rmse", "wrmse", "mnll", "prior_rmse", "flat_rmse")},
        "real_time_factor": link.real_time_factor(),
        "planning_time_s": [float(t) for t in result.planning_time_s],
        **planning_medians(result.planning_time_s),
        "fit_time_s": [float(t) for t in result.fit_time_s],
        "belief": belief_summary(result.belief),
        "steps": int(config.steps),
        "reconstruction_error_mean": float(np.mean(grid["error"])),
        "reconstruction_error_var": float(np.var(grid["error"])),
        "accumulated_reward": float(result.accumulated[-1]) if len(result.accumulated) else 0.0,
        "steps_flown": int(len(result.rewards)),
        "rewards": [float(r) for r in result.rewards],
        "path": result.path.tolist(),
        "observations": int(len(result.samples_z)),
        "link": plan.link.kind,
        "status": result.status,
        "rejected": result.rejected,
        "stop_reason": result.reason,
        "telemetry_rejected": result.telemetry_rejected,  # steps.csv's, over the flight
        "late_plans": int(getattr(link, "late_plans", 0)),  # this session's (StalePlan)
        "faults": [str(f) for f in plan.faults],
        "airborne_start": airborne_start(plan, link),
        "wall_time_s": wall_time_s,
        "config": config.to_dict(),
    }


def airborne_start(plan: FlightPlan, link: DroneLink) -> dict[str, Any] | None:
    """How this session took back a vehicle it found in the air (a MAVLink link's
    `airborne`: no arming, no take-off), with the steps finished before it; None when it
    took off (or was placed) as a flight does."""
    airborne = getattr(link, "airborne", None)
    if airborne is None:
        return None
    return {"after_step": plan.resume.step if plan.resume is not None else 0, **airborne}


PLANNING_WINDOW = 20  # steps at each end of a flight whose planning times are compared


def planning_medians(times) -> dict[str, float | None]:
    """The median planning time of the first and of the last PLANNING_WINDOW steps (wall s;
    the same steps when fewer than twice that were flown; None before any): whether
    planning slows as the belief grows."""
    times = np.asarray(times, dtype=float)
    if not len(times):
        return {"planning_median_first_20_s": None, "planning_median_last_20_s": None}
    return {"planning_median_first_20_s": float(np.median(times[:PLANNING_WINDOW])),
            "planning_median_last_20_s": float(np.median(times[-PLANNING_WINDOW:]))}


def belief_summary(belief) -> dict[str, Any]:
    """The final belief's hyper-parameters (learned or fixed) for summary.json."""
    return {"kernel": belief.kernel.name, "variance": belief.kernel.variance,
            "lengthscale": belief.kernel.lengthscale, "noise_var": belief.noise_var,
            "prior_mean": belief.prior_mean,
            "prior_slope": [float(v) for v in belief.prior_slope]}


def check_replaceable(path: Path, force: bool) -> None:
    """ConfigError unless a new flight may go into the non-empty folder `path`: a flight
    that did not finish there (a flight's log without a summary.json of all its steps) is
    written only by --resume, never replaced, not even with --force; --force replaces a
    finished flight only (keeping any other file), never another command's run."""
    if not any((path / name).exists() for name in (RUN_INFO, OBSERVATIONS_FILE, STEPS_FILE)):
        if force:
            raise ConfigError(f"{path} holds no flight for --force to replace (it replaces "
                              f"only a finished flight): choose another --out")
        return
    try:
        summary = json.loads((path / SUMMARY).read_text())
        done = (summary["status"] == "completed"
                and int(summary["steps_flown"]) == int(summary["steps"]))
        why = f"status {summary['status']}, {summary['steps_flown']} of {summary['steps']} steps"
    except FileNotFoundError:
        done, why = False, "it stopped before writing summary.json"
    except (OSError, ValueError, KeyError, TypeError):
        done, why = False, "its summary.json is unreadable"
    if not done and not (path / RUN_INFO).exists():  # a campaign run's logs, say
        raise ConfigError(f"{path} holds a flight's logs without its {RUN_INFO} (a campaign "
                          f"run's, or a part copied), which cannot be resumed nor replaced: "
                          f"choose another --out")
    if not done:
        raise ConfigError(f"{path} holds a flight that did not finish ({why}): continue it "
                          f"with --resume {path}, or choose another --out")


def _measured(folder: RunFolder) -> bool:
    """Whether the flight logged any reading (then its folder is kept, whatever failed)."""
    path = folder / OBSERVATIONS_FILE
    try:
        with path.open() as fh:
            return sum(1 for _ in fh) > 1
    except OSError:  # not there, or not readable: nothing measured that could be kept
        return False


def run(args, flags: dict[str, Any], signing_key: bytes | None = None) -> int:
    """Fly; returns the exit status (0; EXIT_SAFE_STOP when a failsafe stopped it, a full
    disk included; EXIT_PARTIAL when only the rerun recording failed)."""
    # The recorder's process starts first, so that its imports (rerun, matplotlib, the GP)
    # run beside this process's own (MuJoCo, the planner) and the twin's build.
    # A spawn without a viewer is refused before any process starts (plan_flight says why).
    mode = args.rerun[0]
    wanted = mode in MODES and mode != "off" and (mode != "spawn" or viewer_executable())
    process = RecorderProcess() if wanted else None
    try:
        plan = plan_flight(args, flags, signing_key)
        if plan.resume is not None:
            folder = RunFolder(Path(args.resume), created=False)  # locked: one writer
        else:
            folder = open_new_folder(args.out, "fly", FLY_FILES, force=args.force,
                                     check=lambda path: check_replaceable(path, args.force))
            folder.note(*FLY_FILES)
        if plan.viz.path is not None:
            plan = replace(plan, viz=replace(plan.viz, path=folder.path / plan.viz.path.name))
        try:
            return _fly(args, plan, folder, process)
        except BaseException:
            if plan.resume is None and not _measured(folder):
                folder.discard()
            raise
    finally:
        if process is not None:
            process.stop()  # only if no recording took it (a bad argument, say)


def _fly(args, plan: FlightPlan, folder: RunFolder, process: RecorderProcess | None) -> int:
    config = plan.config
    out = folder.path
    index = planner_index(config.planner)
    start_rng, planner_rng, sensor_rng = mission_streams(config.seed, 0, index)
    planner = build_planner(config, planner_rng)
    learner = make_learner(config, learning_stream(config.seed, 0, index))
    if plan.resume is None:
        write_run_info(out, {"config": config.to_dict(), "link": plan.link.kind,
                             "faults": [str(f) for f in plan.faults],
                             "terrain_sha256": terrain_digest(config.terrain)})
    recorder = FlightRecorder(plan.viz, altitude=config.altitude, process=process)
    try:
        with contextlib.ExitStack() as stack:
            say = None if args.quiet else (lambda line: print(line, file=sys.stderr,
                                                               flush=True))
            link = make_link(plan.link, plan.terrain, config, sensor_rng, plan.faults, say)
            stack.callback(link.close)
            mviz = MissionViz(recorder, plan.terrain)

            def progress(rec) -> None:
                mviz.on_step(rec)
                if not args.quiet:
                    print(f"step {rec.step:3d}/{config.steps}: reward {rec.reward:8.3f}, "
                          f"accumulated {rec.accumulated:9.3f}, planning "
                          f"{rec.planning_time_s:6.2f} s, end ({rec.action.end.x:+.2f}, "
                          f"{rec.action.end.y:+.2f}) m", flush=True)

            t0 = time.perf_counter()
            result = run_mission(config, link, planner, plan.terrain, start_rng, out_dir=out,
                                 on_step=progress, defence=DefenceConfig(),
                                 resume=plan.resume, guard=plan.guard, learner=learner)
            link.land()
        wall = time.perf_counter() - t0
        if result.replay_mismatch:
            print(f"bopomdp: warning: replaying the logged steps did not reproduce step "
                  f"{result.replay_mismatch}'s readings (another machine or version?): the "
                  f"belief is the logged one, the flight from there differs from an "
                  f"uninterrupted one", file=sys.stderr)
        late = int(getattr(link, "late_plans", 0))  # summary.json has it, --quiet or not
        if late and not args.quiet:
            print(f"bopomdp: note: {late} of the actions were planned again from where the "
                  f"vehicle had stopped: their first plans came after it had flown on from "
                  f"where they were made (fewer --iterations or a smaller --depth plan in "
                  f"time)", file=sys.stderr)
        # The results first, the recording last: a recording that fails costs only itself.
        refused = _write_results(out, result, plan, link, wall)
    except BaseException:
        with contextlib.suppress(RecorderError):  # the flight's own error is the one to say
            recorder.close()
        raise
    print(f"RMSE {result.metrics['rmse']:.4f} m (flat plane at the true mean "
          f"{result.metrics['flat_rmse']:.4f} m, prior {result.metrics['prior_rmse']:.4f} m), "
          f"WRMSE {result.metrics['wrmse']:.4f} m, MNLL {result.metrics['mnll']:.3f}; "
          f"wrote {out}")
    lost = None
    try:
        recorder.close()
    except RecorderError as exc:
        lost = " ".join(str(exc).split())
    return _exit_status(result, out, refused, lost)


def _write_results(out: Path, result: MissionResult, plan: FlightPlan, link: DroneLink,
                   wall_time_s: float) -> dict[str, str]:
    """summary.json, reconstruction.ply and belief.png, each written atomically; returns
    those a full disk refused (name -> the OS error) after trying every one: the logs
    already hold the flight (resume rebuilds the rest)."""
    grid = pictures.grid_predictions(result.belief, plan.terrain, plan.config.grid)
    writes = ((SUMMARY, lambda path: write_json(
                  path, flight_summary(result, plan, link, grid, wall_time_s))),
              (RECONSTRUCTION, lambda path: pictures.write_reconstruction_ply(path, grid)),
              (BELIEF, lambda path: pictures.plot_belief(path, grid, plan.terrain,
                                                         result.path)))
    refused = {}
    for name, write in writes:
        try:
            write(out / name)
        except OSError as exc:
            if exc.errno not in DISK_REFUSED_ERRNOS:
                raise
            refused[name] = os_error_text(exc)
    return refused


def _kept(out: Path, refused: dict[str, str]) -> str:
    """'kept observations.csv, steps.csv, ... in D': the run folder's files a user has."""
    names = [n for n in (OBSERVATIONS_FILE, STEPS_FILE, SUMMARY, RECONSTRUCTION, BELIEF)
             if n not in refused and (out / n).is_file()]
    return f"kept {', '.join(names) or 'nothing'} in {out}"


def _exit_status(result: MissionResult, out: Path, refused: dict[str, str],
                 lost: str | None) -> int:
    """The exit status, with at most one line on stderr: a failsafe (3, a full disk among
    them: the logs or the results refused) wins over a lost recording (1, the flight's
    results kept); a time limit is a clean stop (a line on stdout, 0)."""
    recording = f"; the recording is lost ({lost})" if lost else ""
    if result.status in FAILSAFE_STATUSES or refused:
        if result.status in FAILSAFE_STATUSES:
            cause = f"failsafe {result.status}: {result.reason}"
        else:
            name, error = next(iter(refused.items()))
            cause = f"failsafe {disk_status(refused_errno(error))}: writing {name}: {error}"
        when = disk_words(refused_errno(cause))[1]
        resume = (f"; resume with --resume {out} {when}"
                  if result.status in DISK_STATUS_NAMES or refused else "")
        # link_lost says it already; mode_changed's vehicle is not ours to land
        landed = "" if cause.endswith("landed") or result.status == "mode_changed" else \
            "; landed"
        print(f"bopomdp: error: {cause}{landed}; {_kept(out, refused)}{recording}{resume}",
              file=sys.stderr)
        return EXIT_SAFE_STOP
    if lost:
        print(f"bopomdp: error: the flight finished but its recording failed: {lost}; "
              f"{_kept(out, refused)} (the flight's results are whole)", file=sys.stderr)
        return EXIT_PARTIAL
    if result.status == "time_limit":
        print(f"bopomdp: stopped: {result.reason}; landed")
    return 0
