"""Bringing a resumed mission back to where its logs stop, so that it goes on exactly as a
flight that was never killed.

The logs (flight.mission.resume.ResumeState) hold every reading and decision. They do not
hold the state of the link (the twin's physics, Kalman filter and sensor streams, the
kinematic robot's clock and noise stream) nor the belief's factorisation, which the flight
built one step at a time. `replay` rebuilds both by doing again what the flight did, step by
step, without planning:

- a replayable link (a simulation: the same seed and the same actions give the same
  readings bit for bit) is started at the logged start and flies each logged action again,
  with the defence's pose waits, so its random streams and physics reach the very state the
  flight had; every replayed reading and end pose is compared with the log;
- the belief takes each step's accepted readings from the log in the same blocks, and the
  learner runs its schedule after each step, as in the flight;
- the planner's Generator gets its logged state (its draws are the only state it keeps).

Draws per step from SeedSequence([seed, stream, step]) would have restored the noise but not
the twin's physics and filter, which depend on every step before; replaying restores all of
it, and leaves the seeded results of an uninterrupted flight as they were. Its cost is the
flights' simulation and fit time (the twin: about 0.1 s a step), never their planning.

A link that cannot be replayed (a real vehicle) is not flown again: it starts from the last
logged pose, and the readings of a step cut short by the kill are kept in the belief
(measured once, they cannot be measured again). With a replayable link that step's rows are
dropped from the log (flight.mission.logs.drop_rows_after): flying it again writes them
again, byte for byte.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flight.links.protocol import DroneLink, RangeSamples
from flight.mission.build import MissionError
from flight.mission.defence import REASONS, DefenceConfig, wait_for_pose
from flight.mission.resume import LoggedReadings, ResumeState
from planner.actions import Action, ActionSet, Pose
from planner.gp import GaussianProcess
from planner.hyper import HyperLearner


@dataclass(frozen=True)
class Replayed:
    """Where the replay left the mission.

    path: the start and every replayed step's end pose, as logged, [(x m, y m, heading rad)].
    rewards, planning_time_s, fit_time_s: per replayed step, as logged (the times are the
    interrupted flight's wall times). accumulated: the last step's accumulated reward.
    last_range: the last finite range, m (the defence's stuck check goes on from it).
    rejected: rejected readings in the log by reason ({} without a defence).
    mismatch: the first step whose replayed readings or end pose differ from the log, 0
    when none did (or the link was not replayed).
    """

    path: list[tuple[float, float, float]]
    rewards: list[float]
    planning_time_s: list[float]
    fit_time_s: list[float]
    accumulated: float
    last_range: float
    rejected: dict[str, int]
    mismatch: int = 0


def replayable(link: DroneLink) -> bool:
    """Whether flying the logged actions again on `link` measures the logged readings (its
    `replayable` attribute: the kinematic robot and the twin say so, a real vehicle not)."""
    return bool(getattr(link, "replayable", False))


def logged_action(actions: ActionSet, pose: Pose, end: Pose,
                  turn: float = math.nan) -> Action:
    """The logged action from `pose`: the offered one that ends at the logged `end`; else
    (a continuous planner's turn between the offered ones) the shape at the logged `turn`;
    in a log without turns, the offered action whose end is nearest `end`."""
    offered = actions.actions(pose)
    nearest = min(offered, key=lambda a: math.hypot(a.end.x - end.x, a.end.y - end.y))
    if nearest.end == end or not math.isfinite(turn):
        return nearest
    lo, hi = actions.turn_bounds
    if not lo <= turn <= hi:  # not a turn this action space makes: the replay will differ
        return nearest
    return actions.action_at(pose, turn)


def same_readings(samples: RangeSamples, logged: LoggedReadings) -> bool:
    """Whether `samples` are the logged rows, bit for bit (NaN equal to NaN)."""
    pairs = ((samples.xy, logged.xy), (samples.z, logged.z), (samples.t, logged.t),
             (samples.range_m, logged.range_m))
    return (len(samples.z) == len(logged.z) and np.array_equal(samples.valid, logged.valid)
            and all(np.array_equal(np.asarray(a, dtype=float), b, equal_nan=True)
                    for a, b in pairs))


def replay(resume: ResumeState, start: Pose, link: DroneLink, belief: GaussianProcess,
           planner, learner: HyperLearner | None, actions: ActionSet,
           defence: DefenceConfig | None) -> Replayed:
    """Replay `resume`'s finished steps (see the module docstring) on a link started at
    `start` (the logged start for a replayable link) and return where they left off."""
    fly = replayable(link)
    mismatch = 0
    counts = {r: 0 for r in REASONS}
    last_range = math.nan
    for logged in resume.steps:
        if fly:
            if defence is not None:
                wait_for_pose(link, defence)
            samples = link.fly(logged_action(actions, link.pose(), logged.action_end,
                                             logged.action_turn))
            if not mismatch and not (same_readings(samples, logged.readings)
                                     and link.pose() == logged.end):
                mismatch = logged.step
        _take(belief, logged.readings, counts)
        last_range = _last_range(last_range, logged.readings)
        if learner is not None:
            learner.after_step(belief, logged.step)
    if resume.cut is not None and not fly:  # readings no replay can measure again
        _take(belief, resume.cut, counts)
        last_range = _last_range(last_range, resume.cut)
    _restore_planner(planner, resume.rng_state)
    steps = resume.steps
    return Replayed(
        path=[(start.x, start.y, start.heading)] + [(s.end.x, s.end.y, s.end.heading)
                                                     for s in steps],
        rewards=[s.reward for s in steps], planning_time_s=[s.planning_time_s for s in steps],
        fit_time_s=[s.fit_time_s for s in steps],
        accumulated=steps[-1].accumulated if steps else 0.0, last_range=last_range,
        rejected=counts if defence is not None else {}, mismatch=mismatch)


def _take(belief: GaussianProcess, readings: LoggedReadings, counts: dict[str, int]) -> None:
    """One step's accepted readings into the belief, in one block as the flight added them;
    its rejections counted."""
    xy, z = readings.good
    if len(z):
        belief.add(xy, z)
    for reason, n in readings.counts().items():
        counts[reason] += n


def _last_range(previous: float, readings: LoggedReadings) -> float:
    last = readings.last_range
    return last if math.isfinite(last) else previous


def _restore_planner(planner, state: dict | None) -> None:
    if state is None or not hasattr(planner, "rng"):
        return
    try:
        planner.rng.bit_generator.state = state
    except (TypeError, KeyError, ValueError) as exc:
        raise MissionError(f"cannot restore the planner's random state: {exc}") from None
