"""The mission's defences against bad sensors: screen range readings, hold on a bad pose.

A reading is rejected (logged, counted, never added to the belief) when, in this order:
  invalid  the sensor itself flagged it (out of range, dropped) or it is not finite;
  pose     it was taken from a pose whose position std (the square root of the largest
           eigenvalue of the filter's position covariance, `RangeSamples.info
           .position_std_m`) exceeds `max_pose_std`: the ground point is wherever the
           coasting filter thinks the drone is, not where it is;
  stuck    its range is exactly the previous reading's: a noisy sensor never repeats a
           float, a frozen driver does (with a noise-free sensor over flat ground this would
           reject good readings; no real sensor is noise-free);
  gate     the belief is confident there (posterior std < `confident_std`, and readings
           have shrunk its variance below `confident_share` of its prior variance) and the
           reading disagrees with it beyond the Mahalanobis gate:
           |z - mu| / sqrt(var + noise_var) > gate (a 1-D chi test on the predictive
           distribution of a new observation, GPML Eq. 2.23-2.24 plus the noise).
Before planning each step, `wait_for_pose` hovers in `hold_step` slices while the link's
position covariance is too large, at most `max_hold` seconds; if it stays too large the
mission fails safe (lands) instead of flying blind.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flight.config import Rule, is_number, number, setting, validate
from flight.links.protocol import RangeSamples
from planner.gp import GaussianProcess

REASONS = ("invalid", "pose", "stuck", "gate")
SHARE = Rule("a number in (0, 1]", lambda v: is_number(v) and 0 < v <= 1, float)


@dataclass(frozen=True)
class DefenceConfig:
    """gate: Mahalanobis gate, in predictive standard deviations (> 0; 4 keeps a good
    Gaussian reading with probability 1 - 6e-5). confident_std: the gate applies only where
    the belief's posterior std is below this, m (> 0). confident_share: ... and where the
    readings have brought its variance below this share of its prior variance (in (0, 1];
    0.25: its std halved). Without it a learned belief whose signal std is itself under
    confident_std (0.15 m is common on gentle ground) is "confident" on ground it has never
    seen, and refuses every reading beyond a step it has not crossed yet. max_pose_std:
    readings (and flying) need a position std at most this, m (> 0). hold_step: hover slice
    while waiting for the pose, s (> 0). max_hold: longest wait before failing safe, s
    (>= 0)."""

    gate: float = setting(4.0, number(0, strict=True))
    confident_std: float = setting(0.3, number(0, strict=True))
    confident_share: float = setting(0.25, SHARE)
    max_pose_std: float = setting(0.1, number(0, strict=True))
    hold_step: float = setting(0.5, number(0, strict=True))
    max_hold: float = setting(8.0, number(0))

    def __post_init__(self) -> None:
        validate(self)


@dataclass(frozen=True)
class Screening:
    """accepted: whether each reading may update the belief, (n,) bool. reason: "" where
    accepted, else one of REASONS, (n,) str. last_range: the last finite range seen, m (for
    the next step's stuck check)."""

    accepted: np.ndarray
    reason: np.ndarray
    last_range: float

    def counts(self) -> dict[str, int]:
        """Rejections by reason."""
        return {r: int(np.sum(self.reason == r)) for r in REASONS}


def screen(belief: GaussianProcess, samples: RangeSamples, config: DefenceConfig,
           noise_var: float, last_range: float = math.nan) -> Screening:
    """Screen one action's readings against the belief before this action (see the module
    docstring). noise_var: the belief's observation-noise variance, m^2. last_range: the
    previous action's last finite range, m (NaN for none)."""
    n = len(samples.z)
    reason = np.full(n, "", dtype=object)
    finite = np.isfinite(samples.z) & np.all(np.isfinite(samples.xy), axis=1)
    reason[~(samples.valid & finite)] = "invalid"
    pose_std = samples.info.position_std_m
    if pose_std is not None:
        bad_pose = ~(np.asarray(pose_std, dtype=float) <= config.max_pose_std)  # NaN is bad
        reason[(reason == "") & bad_pose] = "pose"
    prev = last_range
    for i in range(n):
        r = float(samples.range_m[i])
        if not math.isfinite(r):
            continue
        if reason[i] == "" and r == prev:
            reason[i] = "stuck"
        prev = r
    todo = np.flatnonzero(reason == "")
    if len(todo) and belief.n:
        post = belief.posterior(samples.xy[todo], grad=False)
        var = np.asarray(post.var, dtype=float)
        confident = ((np.sqrt(np.maximum(var, 0.0)) < config.confident_std)
                     & (var < config.confident_share * belief.kernel.diag(samples.xy[todo])))
        # Eq. above: |z - mu| / sqrt(var + noise) > gate, only where the belief is confident.
        score = np.abs(samples.z[todo] - post.mean) / np.sqrt(var + noise_var)
        reason[todo[confident & (score > config.gate)]] = "gate"
    return Screening(reason == "", reason.astype(str), prev)


def wait_for_pose(link, config: DefenceConfig) -> tuple[bool, float]:
    """Hover while the link's position std exceeds max_pose_std, at most max_hold s.

    Returns (usable, seconds held). A link without `position_covariance` (the kinematic
    point robot) always has a usable pose."""
    cov_of = getattr(link, "position_covariance", None)
    if cov_of is None:
        return True, 0.0
    held = 0.0
    while True:
        std = float(np.sqrt(np.max(np.linalg.eigvalsh(np.asarray(cov_of())))))
        if std <= config.max_pose_std:
            return True, held
        if held >= config.max_hold - 1e-9:
            return False, held
        step = min(config.hold_step, config.max_hold - held)
        link.hold(step)
        held += step
