"""The fault campaign (`bopomdp faults`): every fault at a few strengths over several
seeds, each a short twin mission with the defences on (flight.mission.defence), against the
fault-free mission of the same seed, on the experiments' executors.

Per run: completed (flew every step), failed safe (the pose stayed unusable past the
defence's max_hold and the mission landed early), failsafe (a link failsafe stopped it: the
twin's minimum-height one, held and landed), crashed (the true vehicle came within
`clearance` metres of the terrain under it while flying, or the simulation diverged),
readings rejected (by the defence: pose, stuck, gate; the sensor's own invalid readings are
not counted), observations lost (readings the link returned that are missing from
observations.csv), final RMSE (m, belief mean vs the true terrain on the evaluation grid)
and its difference to the fault-free run's. Each run's logs go into a sub-folder named by
its case (case_folder).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from flight.config import read_capped
from flight.experiments.campaign_record import OutcomeLog
from flight.experiments.executors import RunOptions, run_tasks
from flight.links.failsafe import FailsafeError
from flight.links.twin import mission_twin_link
from flight.mission.build import build_planner, make_learner, mission_terrain
from flight.mission.config import MissionConfig
from flight.mission.defence import DefenceConfig
from flight.mission.loop import OBSERVATIONS_FILE, STEPS_FILE, run_mission
from flight.mission.streams import learning_stream, mission_streams, planner_index
from flight.output.durable import DISK_STATUS_NAMES, can_write_file, status_errno
from flight.output.progress import Progress
from twin.faults import FaultSpec, parse_fault
from twin.sim import SimDivergence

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
COLUMNS = ("fault", "strength", "duration_s", "runs", "completed", "failed_safe", "failsafe",
           "crashed", "readings_rejected", "observations_lost", "rmse_m",
           "rmse_vs_fault_free_m")


# The link failsafes' statuses (flight.links.failsafe); the twin has the minimum height only.
LINK_FAILSAFES = ("low_altitude", "geofence_breach", "link_lost")


def default_cases() -> tuple[FaultSpec, ...]:
    cases = [FaultSpec(name, strength=x) for name, xs in DEFAULT_STRENGTHS.items() for x in xs]
    return tuple(cases) + tuple(parse_fault(c) for c in EXTRA_CASES)


@dataclass(frozen=True)
class RunOutcome:
    """One campaign run. fault: the spec's text ("none" for the fault-free run)."""

    fault: str
    seed: int
    status: str          # completed | failed_safe | crashed | a failsafe's (low_altitude)
    rejected: int
    produced: int
    logged: int
    rmse: float
    min_clearance: float

    @property
    def lost(self) -> int:
        return self.produced - self.logged


class TruthWatch:
    """A DroneLink proxy over a TwinLink that counts the readings the link produced and
    tracks the true vehicle's lowest clearance over the terrain (from the twin's truth: the
    10 Hz true-pose trace and each reading's true position; for the campaign only)."""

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
        try:
            samples = self.link.fly(action)
        except FailsafeError as exc:  # cut short (too low): what it flew counts as well
            if exc.samples is not None:
                self._flown(exc.samples)
            raise
        self._flown(samples)
        return samples

    def _flown(self, samples) -> None:
        self.produced += len(samples.z)
        info = samples.info
        self._clear(info.truth.position)
        if info.trace is not None and info.trace.true_position is not None:
            self._clear(info.trace.true_position)
        self._check_now()

    def hold(self, duration=None):
        self.link.hold(duration)
        self._check_now()

    def land(self):
        self.link.land()

    def close(self):
        self.link.close()

    def real_time_factor(self):
        return self.link.real_time_factor()


def case_folder(fault: FaultSpec | None, seed: int) -> str:
    """The sub-folder name of one campaign run: the fault's name, strength, start and
    duration, and the seed ("none-seed0" for the fault-free run)."""
    if fault is None:
        return f"none-seed{seed}"
    return (f"{fault.name}-{fault.strength:g}-start{fault.start:g}s-"
            f"{fault.duration:g}s-seed{seed}")


def run_one(fault: FaultSpec | None, seed: int, steps: int, iterations: int, depth: int,
            clearance: float, out: str | Path) -> RunOutcome:
    """Fly one short defended twin mission with `fault` (None: fault-free), its logs into
    the folder `out`."""
    config = MissionConfig(steps=steps, iterations=iterations, depth=depth, seed=seed)
    terrain = mission_terrain(config)
    index = planner_index(config.planner)
    start_rng, planner_rng, sensor_rng = mission_streams(seed, 0, index)
    planner = build_planner(config, planner_rng)
    learner = make_learner(config, learning_stream(seed, 0, index))
    link = mission_twin_link(terrain, config, sensor_rng, (fault,) if fault else ())
    watch = TruthWatch(link, terrain)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    status, rejected, rmse = "crashed", 0, math.nan
    try:
        result = run_mission(config, watch, planner, terrain, start_rng, out_dir=out,
                             defence=DefenceConfig(), learner=learner)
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
    if status in DISK_STATUS_NAMES:  # not an outcome of the fault: stop the campaign
        raise OSError(status_errno(status), f"{out.name}: {result.reason}")  # its logs' words
    with (out / OBSERVATIONS_FILE).open() as fh:
        logged = sum(1 for _ in fh) - 1
    return RunOutcome(str(fault) if fault else "none", seed, status, rejected,
                      watch.produced, logged, rmse, watch.min_clearance)


@dataclass(frozen=True)
class CampaignRun:
    """One campaign flight, as an executor task (flight.experiments.executors)."""

    fault: FaultSpec | None
    seed: int
    steps: int
    iterations: int
    depth: int
    clearance: float
    out: str

    @property
    def key(self) -> tuple[str, int]:
        """(fault text, seed), as its RunOutcome names it."""
        return (str(self.fault) if self.fault else "none", self.seed)

    def run(self) -> RunOutcome:
        return run_one(self.fault, self.seed, self.steps, self.iterations, self.depth,
                       self.clearance, self.out)


def run_campaign(cases: tuple[FaultSpec, ...], seeds: list[int], steps: int,
                 iterations: int, depth: int, clearance: float, out: Path, workers: int,
                 progress: bool = True, log: OutcomeLog | None = None
                 ) -> dict[tuple[str, int], RunOutcome]:
    """Every case (and the fault-free mission) at every seed, on a local process pool of
    `workers`, each into its own sub-folder of `out` (case_folder); {(fault, seed): outcome}.
    log: each outcome is appended to it as its run finishes, and the runs it already holds
    are not run again (a resumed campaign); a run without one starts afresh, the logs a
    killed attempt left in its sub-folder removed first (it is a pure function of its
    seed, so it writes them again as they would have been)."""
    done_before = {} if log is None else {k: RunOutcome(**v) for k, v in log.finished.items()}
    every = [CampaignRun(spec, s, steps, iterations, depth, clearance,
                         str(out / case_folder(spec, s))) for spec in (None, *cases)
             for s in seeds]
    tasks = [t for t in every if (t.key not in done_before)]
    for task in tasks:
        for name in (OBSERVATIONS_FILE, STEPS_FILE):
            (Path(task.out) / name).unlink(missing_ok=True)
    bar = Progress(len(every), "faults", enabled=progress, unit="flights",
                   done=len(every) - len(tasks))

    def done(i: int, outcome: RunOutcome) -> None:
        if log is not None:
            log.append(asdict(outcome))
        bar.tick(f"{case_folder(tasks[i].fault, tasks[i].seed)}: {outcome.status}")

    results = run_tasks(RunOptions(workers=workers), tasks, done)
    return {**done_before, **{(r.fault, r.seed): r for r in results}}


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
            "failsafe": sum(r.status in LINK_FAILSAFES for r in runs),
            "crashed": sum(r.status == "crashed" for r in runs),
            "readings_rejected": sum(r.rejected for r in runs),
            "observations_lost": sum(r.lost for r in runs),
            "rmse_m": float(np.nanmean(rm)) if any(map(math.isfinite, rm)) else math.nan,
            "rmse_vs_fault_free_m": float(np.mean(finite)) if finite else math.nan,
        })
    return rows


def markdown(rows: list[dict], baseline_rmse: float) -> str:
    head = ("| fault | strength | duration (s) | runs | completed | failed safe | failsafe | "
            "crashed | readings rejected | observations lost | final RMSE (m) | "
            "RMSE - fault-free (m) |")
    lines = [head, "|" + "---|" * 12]
    for r in rows:
        lines.append(f"| {r['fault']} | {r['strength']:g} | {r['duration_s']:g} | {r['runs']} "
                     f"| {r['completed']} | {r['failed_safe']} | {r['failsafe']} "
                     f"| {r['crashed']} "
                     f"| {r['readings_rejected']} | {r['observations_lost']} "
                     f"| {r['rmse_m']:.3f} | {r['rmse_vs_fault_free_m']:+.3f} |")
    lines.append(f"\nFault-free runs: mean final RMSE {baseline_rmse:.3f} m.")
    return "\n".join(lines) + "\n"


DOC_BEGIN, DOC_END = "<!-- campaign -->", "<!-- /campaign -->"
MAX_DOC_BYTES = 16 << 20  # a markdown page (README.md: 130 kB)


def doc_text(path: Path) -> str:
    """The text of --doc's file (a new one's if missing), checked before the campaign runs
    so that a bad --doc is refused at once, not after an hour of flights: ValueError unless
    it can be read and written and has the campaign markers."""
    begin, end = DOC_BEGIN, DOC_END
    if not can_write_file(path):
        raise ValueError(f"--doc {path}: not a file that can be written (its folder must "
                         f"exist)")
    try:
        if path.exists():  # capped: --doc /dev/zero read until memory ran out
            data = read_capped(path, MAX_DOC_BYTES)
            if data is None:
                raise ValueError(f"--doc {path}: more than {MAX_DOC_BYTES >> 20} MiB: not a "
                                 f"markdown page")
            text = data.decode()
        else:
            text = f"# Fault campaign\n\n{begin}\n{end}\n"
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"--doc {path}: cannot read it: {exc}") from None
    if begin not in text or end not in text:
        raise ValueError(f"{path} has no {begin} ... {end} section to write the table into")
    return text


def write_doc(path: Path, table: str, command: str) -> None:
    """Replace the text between the campaign markers of `path` with the table."""
    begin, end = DOC_BEGIN, DOC_END
    text = doc_text(path)
    head, rest = text.split(begin, 1)
    _, tail = rest.split(end, 1)
    body = f"{begin}\nProduced by `{command}`:\n\n{table}{end}"
    path.write_text(head + body + tail)
