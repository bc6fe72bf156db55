"""The mission loop shared by every link: plan -> fly -> observe -> update belief.

One loop flies the paper's ideal point robot (flight.links.kinematic), the MuJoCo twin and a
real vehicle. Each step (paper, section "A myopic continuous planning solution" and
Algorithm BO-POMDP):

1. the planner picks an action from the link's *estimated* pose and the GP belief only;
2. the reward of that action under the belief at planning time is recorded
   (Eq. traj_val_belief: sum_i ||grad mu(p_i)|| + kappa sigma(p_i));
3. the link flies it and returns range samples, which are logged at once to
   `observations.csv` (appended and flushed, so a crash loses nothing);
4. the valid samples (with a defence: the accepted ones) update the belief;
5. with a learner (hyper "learned", planner.hyper), the belief's prior mean is re-estimated
   and, on its schedule, its hyper-parameters refitted, before the next plan.

Ground truth (the `Terrain`) is used only after the loop, for RMSE, WRMSE (Eq. wrmse) and
MNLL on `terrain.grid()`; the planner never sees it.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from flight.links.failsafe import FailsafeError
from flight.links.protocol import DroneLink, RangeSamples, StalePlan
from flight.mission.build import check_altitude, make_action_set, make_belief
from flight.mission.config import MissionConfig
from flight.mission.defence import REASONS, DefenceConfig, screen, wait_for_pose
from flight.mission.guard import MissionGuard
from flight.mission.logs import ObservationLog, StepLog, drop_rows_after
from flight.mission.replay import replay, replayable
from flight.mission.resume import ResumeState
from planner.actions import Action, ActionSet, Pose
from planner.gp import GaussianProcess
from planner.hyper import HyperLearner, LearningStep
from planner.metrics import mnll, rmse, wrmse
from planner.planners import Decision
from planner.reward import reward_units, trajectory_reward
from twin.models.terrain_gen import Terrain

OBSERVATIONS_FILE, STEPS_FILE = "observations.csv", "steps.csv"


def draw_start_pose(terrain: Terrain, margin: float, rng: np.random.Generator,
                    clearance: float = 1.0) -> Pose:
    """A start pose uniform over the terrain shrunk by margin + clearance metres (so the
    first actions fit), heading uniform in [-pi, pi)."""
    x0, x1, y0, y1 = terrain.bounds
    inset = min(margin + clearance, 0.45 * (x1 - x0), 0.45 * (y1 - y0))
    x = rng.uniform(x0 + inset, x1 - inset)
    y = rng.uniform(y0 + inset, y1 - inset)
    heading = rng.uniform(-np.pi, np.pi)
    return Pose(float(x), float(y), float(heading))


def _decide(link: DroneLink, planner, belief: GaussianProcess,
            actions: ActionSet) -> tuple[Pose, Decision, float]:
    """The planner's decision from the link's pose now: (pose, decision, wall s)."""
    pose = link.pose()
    t0 = time.perf_counter()
    decision = planner.decide(belief, pose, actions)
    return pose, decision, time.perf_counter() - t0


def action_reward(belief: GaussianProcess, action: Action, config: MissionConfig) -> float:
    """Eq. traj_val_belief of `action` under `belief`: sum over its sample points of
    ||grad mu|| + kappa sigma, in the mission's reward units (planner/reward.py)."""
    units = reward_units(belief.kernel, config.reward_units, config.sigma)
    return float(trajectory_reward(belief.posterior(action.points), config.kappa,
                                   sigma=config.sigma, kind="bopomdp", units=units))




# --- results -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class StepRecord:
    """One step, as passed to `on_step`.

    step: 1-based step number. pose: where the action started (estimated). reward: Eq.
    traj_val_belief of the action under the belief at planning time. accumulated: sum of
    rewards up to this step. planning_time_s: wall time of planner.decide, seconds.
    decision: the planner's candidates and their values. belief: the GP after this step's
    observations and learning (live: read it in the callback, do not keep it). learning:
    what the learner did after the step (None with fixed hyper-parameters).
    """

    step: int
    pose: Pose
    action: Action
    reward: float
    accumulated: float
    planning_time_s: float
    samples: RangeSamples
    decision: Decision | None = None
    belief: GaussianProcess | None = field(default=None, repr=False)
    learning: LearningStep | None = None


@dataclass(frozen=True)
class MissionResult:
    """What a mission produced.

    start: the start pose.
    path: estimated poses (x m, y m, heading rad) at the start and after every step,
        shape (steps + 1, 3).
    rewards: reward of each chosen action under the belief at planning time, shape (steps,).
    accumulated: cumulative sum of rewards, shape (steps,).
    planning_time_s: wall time of each decision, seconds, shape (steps,).
    fit_time_s: wall time the learner spent after each step (refit and prior mean),
        seconds, shape (steps,); zeros with fixed hyper-parameters.
    samples_xy: every valid observation's ground point, metres, shape (n, 2).
    samples_z: their heights, metres, shape (n,).
    metrics: final belief vs ground truth on terrain.grid(config.grid): rmse (m), wrmse (m),
        mnll (nats), prior_rmse (m), the RMSE of the initial prior mean alone, and
        flat_rmse (m), the RMSE of a flat plane at the true mean height (the map a user
        would get knowing nothing but the terrain's mean).
    belief: the final GP.
    status: "completed"; "failed_safe" when the pose stayed unusable past the defence's
        max_hold (the caller lands); "time_limit" (the guard); or a failsafe's kind
        ("link_lost", "low_altitude", "geofence_breach", "mode_changed").
    rejected: readings the defence kept out of the belief, by reason, over the whole log
        (a resumed flight's logged steps included).
    reason: why the mission stopped early, one line ("" when it completed).
    replay_mismatch: a resumed flight on a replayable link: the first logged step that
        flying it again did not reproduce (flight.mission.replay), 0 when none.
    telemetry_rejected: telemetry the link refused (a MAVLink link's checks), by reason,
        from take-off to the last finished step, as steps.csv logs it (a resumed flight's
        earlier sessions included); {} for a link that checks none.
    """

    start: Pose
    path: np.ndarray
    rewards: np.ndarray
    accumulated: np.ndarray
    planning_time_s: np.ndarray
    samples_xy: np.ndarray
    samples_z: np.ndarray
    metrics: dict[str, float]
    belief: GaussianProcess = field(repr=False)
    fit_time_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    status: str = "completed"
    rejected: dict[str, int] = field(default_factory=dict)
    reason: str = ""
    replay_mismatch: int = 0
    telemetry_rejected: dict[str, int] = field(default_factory=dict)


class TelemetryTally:
    """The link's telemetry refusals (its `telemetry.rejected`, cumulative for this link:
    only a MAVLink link has one) cut into what each steps.csv row logs: the refusals since
    the previous row; `total` sums the rows, from `logged` (a resumed flight's rows) on."""

    def __init__(self, link: DroneLink, logged: dict[str, int] | None = None) -> None:
        self.link = link
        self.total: Counter = Counter(logged or {})
        self._seen: Counter = Counter()

    def since_last_row(self) -> dict[str, int]:
        telemetry = getattr(self.link, "telemetry", None)
        now = Counter(telemetry.rejected) if telemetry is not None else Counter()
        delta, self._seen = now - self._seen, now
        self.total.update(delta)
        return dict(delta)


def evaluate(belief: GaussianProcess, terrain: Terrain, config: MissionConfig) -> dict[str, float]:
    """RMSE, WRMSE (Eq. wrmse), MNLL of the belief against ground truth on
    terrain.grid(config.grid), plus the prior mean's RMSE. Ground truth is read here only."""
    xg = terrain.grid(config.grid)
    f = terrain.height(xg)
    grad_f = terrain.gradient(xg)
    post = belief.posterior(xg, grad=False)
    return {
        "rmse": float(rmse(post.mean, f)),
        "wrmse": float(wrmse(post.mean, f, grad_f)),
        "mnll": float(mnll(post.mean, post.var, f)),
        "prior_rmse": float(rmse(np.full_like(f, config.prior_mean), f)),
        "flat_rmse": float(rmse(np.full_like(f, np.mean(f)), f)),
    }


def run_mission(config: MissionConfig, link: DroneLink, planner, terrain: Terrain,
                rng: np.random.Generator, out_dir: str | Path | None = None,
                on_step: Callable[[StepRecord], None] | None = None,
                defence: DefenceConfig | None = None, resume: ResumeState | None = None,
                guard: MissionGuard | None = None,
                learner: HyperLearner | None = None) -> MissionResult:
    """Fly `config.steps` actions with `planner` on `link` and return a MissionResult.

    rng draws the start pose when config.start is None (and nothing else); the planner and
    the link hold their own Generators. `terrain` gives the area's bounds to the action set
    and the ground truth to the final metrics only. With `out_dir`, observations.csv and
    steps.csv are appended there as the flight goes (flight.mission.logs). The link is left
    hovering (hold), not landed.

    defence: readings are screened (rejected ones logged but kept out of the belief) and the
    mission holds while the pose is unusable (status "failed_safe" when it stays so; the
    caller lands). resume: continue a run (flight.mission.resume) from where its logs stop,
    by replaying them (flight.mission.replay: a simulated link flies the logged steps again,
    the belief and learner take their readings step by step), so that it goes on as a
    flight never killed; the steps go on from its count. guard: stop planning once
    it says so (the time limit: hold, status "time_limit"). learner: refits the belief
    after each step (flight.mission.build.make_learner; None keeps it fixed). A
    FailsafeError from the link (link lost, too low, geofence) stops the mission too: hold,
    status = its `status`, reason = its message; the caller lands.
    """
    check_altitude(config, terrain)
    actions = make_action_set(config, terrain)
    if resume is not None and resume.start is not None:
        start = resume.start
    elif config.start is not None:
        start = Pose(*config.start)
    else:
        start = draw_start_pose(terrain, config.margin, rng)
    belief = make_belief(config, terrain.bounds)
    again = resume is not None and replayable(link)  # the link flies the logged steps again
    if out_dir is not None and again and resume.cut is not None:
        drop_rows_after(Path(out_dir) / OBSERVATIONS_FILE, resume.step)
    log = (ObservationLog(Path(out_dir) / OBSERVATIONS_FILE, screened=defence is not None)
           if out_dir is not None else None)
    path = [(start.x, start.y, start.heading)]
    rewards: list[float] = []
    times: list[float] = []
    fit_times: list[float] = []
    # A real vehicle goes on from its last logged pose; a replayable one starts again.
    fly_from = (resume.pose if resume is not None and resume.pose is not None and not again
                else start)
    first, total, mismatch = 1, 0.0, 0
    steps_log = StepLog(Path(out_dir) / STEPS_FILE) if out_dir is not None else None
    status, last_range, reason = "completed", math.nan, ""
    rejected = {r: 0 for r in REASONS} if defence is not None else {}
    tally = TelemetryTally(link, resume.telemetry_rejected if resume is not None else None)

    def observe(step: int, samples: RangeSamples) -> None:
        """Screen (with a defence), log and add to the belief one step's readings."""
        nonlocal last_range
        screening = None
        if defence is not None:
            # The gate's predictive variance takes the belief's noise: the learned one
            # with hyper "learned", not the configured sensor noise it started from.
            screening = screen(belief, samples, defence, belief.noise_var, last_range)
            last_range = screening.last_range
            for key, count in screening.counts().items():
                rejected[key] += count
        if log is not None:
            log.write(step, samples, screening)
        if screening is not None:
            xy, z = samples.xy[screening.accepted], samples.z[screening.accepted]
        else:
            xy, z = samples.good
        if len(z):
            belief.add(xy, z)

    t_mission = time.monotonic()
    try:
        link.start(fly_from, config.altitude)
        if resume is None or resume.start is None:
            refused = tally.since_last_row()  # take-off's: the start row's
            if steps_log is not None:
                steps_log.write(0, start, telemetry_rejected=refused)
        if resume is not None:
            t_replay = time.monotonic()
            done = replay(resume, start, link, belief, planner, learner, actions, defence)
            t_mission += time.monotonic() - t_replay  # the time limit counts flying only
            path, rewards, times = done.path, done.rewards, done.planning_time_s
            fit_times, total, last_range = done.fit_time_s, done.accumulated, done.last_range
            rejected, mismatch, first = done.rejected, done.mismatch, resume.step + 1
        for step in range(first, config.steps + 1):
            if guard is not None and guard.should_stop(step, time.monotonic() - t_mission):
                status, reason = guard.status, guard.stop_reason
                link.hold()
                break
            if defence is not None and not wait_for_pose(link, defence)[0]:
                status = "failed_safe"  # the estimate never became usable: land, not fly
                break
            pose, decision, dt = _decide(link, planner, belief, actions)
            action = decision.action
            reward = action_reward(belief, action, config)
            try:
                try:
                    samples = link.fly(action)
                except StalePlan:  # the vehicle flew on while it planned: again, from rest
                    pose, decision, again_s = _decide(link, planner, belief, actions)
                    action, dt = decision.action, dt + again_s
                    reward = action_reward(belief, action, config)
                    samples = link.fly(action)
            except FailsafeError as exc:
                # A failsafe that cut the action short returns what it read up to then: the
                # step's rows (logged as a step cut short is, without its steps.csv row).
                if exc.samples is not None:
                    observe(step, exc.samples)
                raise
            observe(step, samples)
            learning = learner.after_step(belief, step) if learner is not None else None
            total += reward
            rewards.append(reward)
            times.append(dt)
            fit_times.append(learning.time_s if learning is not None else 0.0)
            end = link.pose()
            path.append((end.x, end.y, end.heading))
            refused = tally.since_last_row()
            if steps_log is not None:
                index = next((i for i, c in enumerate(decision.candidates) if c is action), -1)
                rng_state = getattr(getattr(planner, "rng", None), "bit_generator", None)
                steps_log.write(step, end, reward, total, dt, index, action.end,
                                rng_state.state if rng_state is not None else None,
                                belief_state(belief, learner), fit_times[-1], refused,
                                action.turn)
            if on_step is not None:
                on_step(StepRecord(step, pose, action, reward, total, dt, samples, decision,
                                   belief, learning))
    except FailsafeError as exc:  # the link refused or lost the vehicle: stop
        status, reason = exc.status, " ".join(str(exc).split())
        with contextlib.suppress(Exception):
            link.hold()
    except BaseException:
        # Never leave a vehicle flying a stale spline; the original error wins.
        with contextlib.suppress(Exception):
            link.hold()
        raise
    finally:
        if log is not None:
            log.close()
        if steps_log is not None:
            steps_log.close()
    if status == "completed":
        try:
            link.hold()
        except FailsafeError as exc:  # e.g. a low reading during the final hold
            status, reason = exc.status, " ".join(str(exc).split())
    n = belief.n
    sx = np.asarray(belief.X, dtype=float).reshape(n, 2) if n else np.zeros((0, 2))
    sz = np.asarray(belief.y, dtype=float).reshape(n) if n else np.zeros(0)
    rewards_a = np.asarray(rewards)
    return MissionResult(start=start, path=np.asarray(path), rewards=rewards_a,
                         accumulated=np.cumsum(rewards_a), planning_time_s=np.asarray(times),
                         fit_time_s=np.asarray(fit_times),
                         samples_xy=sx, samples_z=sz, metrics=evaluate(belief, terrain, config),
                         belief=belief, status=status, rejected=rejected, reason=reason,
                         replay_mismatch=mismatch,
                         telemetry_rejected={k: v for k, v in sorted(tally.total.items())
                                             if v})


def belief_state(belief: GaussianProcess, learner: HyperLearner | None) -> dict | None:
    """What a resumed flight needs to rebuild a learned belief exactly: the kernel's log
    parameters, the noise variance, the prior mean (c, s) and the learner's fit count;
    None with fixed hyper-parameters (the config has them)."""
    if learner is None:
        return None
    return {"theta": [float(v) for v in belief.kernel.theta], "noise_var": belief.noise_var,
            "mean": [belief.prior_mean, *map(float, belief.prior_slope)],
            "fits": learner.fits}
