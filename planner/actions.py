"""The cubic-spline action set (paper, section "Experimental results", Eq. splineConst).

Every action is a 2-D cubic C(u) = beta [1, u, u^2, u^3]^T, u in [0, 1], that starts at
the pose, leaves it along the heading and has arc length `length` metres (the paper's
"unit total length", scaled). Five shapes are offered: straight, slight and sharp turns to
each side. Each shape is a cubic Hermite curve towards the end of a circular arc of the
same turn angle, then scaled so that its arc length is exactly `length`.

The shapes are built once in the pose's local frame; an action at a pose is that shape
rotated and translated, which keeps the tree search cheap.

The same construction at any turn between the sharpest two (`ActionSet.action_at`) is the
continuous action space that planner/bo_mcts.py searches; the five shapes are its points
at 0, +-30 and +-60 degrees, and `ActionSet.offers` applies the same bounds rule to it.
`turns_up_to` widens the set (and so the continuous space) past +-60 degrees; `turn_span`
widens the continuous space alone (a continuous tree seeded with the five over +-90).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

# Gauss-Legendre nodes on [0, 1] for arc-length integrals of the (polynomial) speed.
_GL_X, _GL_W = np.polynomial.legendre.leggauss(32)
_GL_U, _GL_W = (_GL_X + 1.0) / 2.0, _GL_W / 2.0
# Dense u table for inverting the arc length (the speed of these shapes varies < 2x).
_U_TABLE = np.linspace(0.0, 1.0, 1025)

# index of an Action at a turn outside the discrete set (planner/bo_mcts.py proposes them).
CONTINUOUS = -2


# How far, in action lengths, a walk of offered actions and turn-backs can stray outside
# the action set's bounds (the turn-back from a pose already outside them swings out
# 0.54 L at worst over 40 random walks of 3000 actions; tests/test_actions.py): bounds
# kept this much inside the mapped area keep every sample inside it.
TURN_BACK_SWING = 0.6
# The turn-back turns by this fraction of pi (171 degrees): a near U-turn.
TURN_BACK_FRACTION = 0.95
# The widest turn an action set may hold, degrees: the Hermite shape's curvature stays
# within 13 % of its arc's up to here (0.4 % at 60, 2.0 % at 90, 5.9 % at 120;
# tests/test_actions.py), and it stays apart from the 171 degree turn-back.
MAX_TURN_DEG = 150.0
# The discrete set's spacing, degrees (the paper's five: 0, +-30, +-60).
TURN_STEP_DEG = 30.0


def turns_up_to(max_turn_deg: float) -> tuple[float, ...]:
    """The discrete turns, rad, right to left: the multiples of 30 degrees within
    +-max_turn_deg, and +-max_turn_deg itself (60: the paper's five, the default's very
    floats; 90: seven). ValueError outside (0, MAX_TURN_DEG]."""
    if not (np.isfinite(max_turn_deg) and 0 < max_turn_deg <= MAX_TURN_DEG):
        raise ValueError(f"the widest turn must be in (0, {MAX_TURN_DEG:g}] degrees, "
                         f"got {max_turn_deg}")
    n = int(np.floor(max_turn_deg / TURN_STEP_DEG + 1e-9))
    # np.radians(30) and (60) are bit for bit the default's pi / 6 and pi / 3.
    left = [float(np.radians(k * TURN_STEP_DEG)) for k in range(1, n + 1)]
    if not np.isclose(n * TURN_STEP_DEG, max_turn_deg, rtol=0, atol=1e-9):
        left.append(float(np.radians(max_turn_deg)))
    return tuple([-t for t in reversed(left)] + [0.0] + left)


@dataclass(frozen=True)
class Pose:
    """A planar pose: position x, y (m, ENU) and heading (rad, from +x towards +y)."""

    x: float
    y: float
    heading: float

    @property
    def xy(self) -> np.ndarray:
        return np.array([self.x, self.y])


def _powers(u: np.ndarray, order: int = 0) -> np.ndarray:
    """Rows [1, u, u^2, u^3] differentiated `order` times w.r.t. u: shape (4, len(u))."""
    if order == 1 and u is _GL_U:  # the two tables every shape needs, computed once
        return _GL_U_D1
    if order == 1 and u is _U_TABLE:
        return _U_TABLE_D1
    return _powers_of(u, order)


def _powers_of(u: np.ndarray, order: int) -> np.ndarray:
    u = np.atleast_1d(np.asarray(u, dtype=float))
    one, zero = np.ones_like(u), np.zeros_like(u)
    if order == 0:
        return np.stack([one, u, u**2, u**3])
    if order == 1:
        return np.stack([zero, one, 2 * u, 3 * u**2])
    if order == 2:
        return np.stack([zero, zero, 2 * one, 6 * u])
    raise ValueError(f"derivative order {order} not supported")


_GL_U_D1, _U_TABLE_D1 = _powers_of(_GL_U, 1), _powers_of(_U_TABLE, 1)


def arc_length(beta: np.ndarray, u_end: float = 1.0) -> float:
    """Arc length in metres of C over [0, u_end]; beta shape (2, 4)."""
    u = _GL_U * u_end
    speed = np.linalg.norm(beta @ _powers(u, 1), axis=0)
    return float(u_end * np.sum(_GL_W * speed))


def _hermite_shape(turn: float) -> np.ndarray:
    """Local-frame beta (2, 4) of unit arc length turning by `turn` rad (left positive)."""
    if abs(turn) < 1e-9:
        beta = np.array([[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]])
    else:
        # End point and tangent of a unit-length circular arc turning by `turn`.
        p1 = np.array([np.sin(turn), 1.0 - np.cos(turn)]) / turn
        t1 = np.array([np.cos(turn), np.sin(turn)])
        t0 = np.array([1.0, 0.0])
        # A cubic Bezier follows an arc of radius R through angle t best with handles of
        # length h = 4/3 R tan(t/4); a Hermite cubic's end tangents are three times its
        # Bezier handles (C'(0) = 3 (b1 - b0)), so m = 4 R tan(t/4), R = 1/|t| for unit
        # length. Curvature then stays within 0.5 % of the arc's 1/R for |t| <= 60 deg,
        # 2.0 % at 90, 5.9 % at 120, 13 % at 150 (tests/test_actions.py), 20 % for the
        # 171 deg turn-back.
        alpha = 4.0 * np.tan(abs(turn) / 4.0) / abs(turn)
        m0, m1 = alpha * t0, alpha * t1
        # Hermite basis in power form: C = p0 + m0 u + (3(p1-p0) - 2 m0 - m1) u^2
        #                                  + (2(p0-p1) + m0 + m1) u^3, with p0 = 0.
        beta = np.column_stack([np.zeros(2), m0, 3 * p1 - 2 * m0 - m1, -2 * p1 + m0 + m1])
    return beta / arc_length(beta)


def _accepts(violation: np.ndarray, start_violation: float) -> np.ndarray:
    """The bounds rule on the sample points' violations (..., M), metres: all zero from a
    start inside the bounds; from outside, never farther out and ending closer in."""
    if start_violation == 0.0:
        return np.all(violation == 0.0, axis=-1)
    return np.all(violation <= start_violation, axis=-1) & (violation[..., -1] < start_violation)


@dataclass(frozen=True)
class Action:
    """One spline from `start`.

    beta: world-frame coefficients, metres, shape (2, 4).
    points: sample points at equal arc-length spacing (the sensor fires at a fixed rate at
        constant speed), metres, shape (M, 2); the start itself is not sampled.
    sample_u: the spline parameter of each sample point, shape (M,).
    end: the pose after the action.
    index: which shape of the action set (0 .. n_shapes-1), -1 for the turn-back, or
        CONTINUOUS for a turn between them (ActionSet.action_at).
    turn: the heading change, rad (left positive): the end heading is the start's plus
        turn, since the Hermite end tangent is the circular arc's.
    """

    beta: np.ndarray
    points: np.ndarray
    sample_u: np.ndarray
    start: Pose
    end: Pose
    length: float
    index: int
    name: str
    turn: float = float("nan")

    def position(self, u: np.ndarray) -> np.ndarray:
        """C(u), metres, shape (len(u), 2)."""
        return (self.beta @ _powers(u, 0)).T

    def derivative(self, u: np.ndarray, order: int = 1) -> np.ndarray:
        """d^order C / du^order, shape (len(u), 2)."""
        return (self.beta @ _powers(u, order)).T

    def u_at_distance(self, s: np.ndarray) -> np.ndarray:
        """Spline parameter u at arc length s metres along the action (clipped to [0, L])."""
        s = np.clip(np.asarray(s, dtype=float), 0.0, self.length)
        return np.interp(s, self._arc_table, _U_TABLE)

    @cached_property
    def _arc_table(self) -> np.ndarray:
        speed = np.linalg.norm(self.beta @ _powers(_U_TABLE, 1), axis=0)
        # Trapezoid rule on a 1025-point table: error ~1e-7 L on these smooth cubics.
        steps = 0.5 * (speed[1:] + speed[:-1]) * np.diff(_U_TABLE)
        table = np.concatenate([[0.0], np.cumsum(steps)])
        return table * (self.length / table[-1])


@dataclass(frozen=True)
class ActionSet:
    """The five actions of the paper from any pose, restricted to a rectangle.

    length: arc length of every action, metres (> 0).
    samples: sample points per action (the paper: 8).
    turns: heading change of each shape, rad (left positive).
    bounds: (x_min, x_max, y_min, y_max) of the mapped area, or None for no limit.
    margin: how far inside the bounds every sample point and end point must stay, metres.
    turn_span: (low, high) heading changes, rad, the continuous space spans (turn_bounds),
        holding every discrete turn and within +-MAX_TURN_DEG; None: the discrete turns'
        own span (the default, and every seeded result before this field).
    """

    length: float = 1.0
    samples: int = 8
    turns: tuple[float, ...] = (-np.pi / 3, -np.pi / 6, 0.0, np.pi / 6, np.pi / 3)
    bounds: tuple[float, float, float, float] | None = None
    margin: float = 0.0
    turn_span: tuple[float, float] | None = None
    _shapes: list = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not (np.isfinite(self.length) and self.length > 0):
            raise ValueError(f"action length must be positive, got {self.length}")
        if int(self.samples) != self.samples or self.samples < 1:
            raise ValueError(f"samples per action must be a positive integer, got {self.samples}")
        if len(self.turns) < 1:
            raise ValueError("the action set needs at least one turn angle")
        if not all(abs(t) <= np.radians(MAX_TURN_DEG) + 1e-12 for t in self.turns):
            raise ValueError(f"every turn must be within +-{MAX_TURN_DEG:g} degrees, got "
                             f"{np.degrees(self.turns).round(1).tolist()}")
        if self.turn_span is not None:
            lo, hi = self.turn_span
            widest = np.radians(MAX_TURN_DEG) + 1e-12
            if not (-widest <= lo <= min(self.turns) and max(self.turns) <= hi <= widest):
                raise ValueError(f"the turn span must hold every discrete turn and stay "
                                 f"within +-{MAX_TURN_DEG:g} degrees, got "
                                 f"{np.degrees(self.turn_span).round(1).tolist()}")
        if self.bounds is not None:
            x0, x1, y0, y1 = self.bounds
            if not (x1 - x0 > 2 * self.margin and y1 - y0 > 2 * self.margin):
                raise ValueError(f"bounds {self.bounds} leave no room inside margin {self.margin}")
        shapes = [self._local(turn) for turn in self.turns]
        object.__setattr__(self, "_shapes", shapes)
        object.__setattr__(self, "_grids", {})  # offered_turns' local sample points
        object.__setattr__(self, "_turn_back", {side: self._local(side * np.pi
                                                                  * TURN_BACK_FRACTION)
                                                for side in (-1, 1)})

    def _local(self, turn: float):
        """(beta, sample points, sample u, end point, end heading) in the local frame."""
        beta = _hermite_shape(turn) * self.length
        speed = np.linalg.norm(beta @ _powers(_U_TABLE, 1), axis=0)
        table = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1])
                                                  * np.diff(_U_TABLE))])
        s = np.arange(1, self.samples + 1) / self.samples * table[-1]
        u = np.interp(s, table, _U_TABLE)
        pts = (beta @ _powers(u)).T
        tangent = beta @ _powers(np.array([1.0]), 1)
        return beta, pts, u, pts[-1], float(np.arctan2(tangent[1, 0], tangent[0, 0]))

    def _place(self, local, pose: Pose, index: int, name: str, turn: float) -> Action:
        beta_l, pts_l, u, end_l, dheading = local
        c, s = np.cos(pose.heading), np.sin(pose.heading)
        rot = np.array([[c, -s], [s, c]])
        beta = rot @ beta_l
        beta[:, 0] += (pose.x, pose.y)
        pts = pts_l @ rot.T + (pose.x, pose.y)
        end_xy = rot @ end_l + (pose.x, pose.y)
        heading = float(np.angle(np.exp(1j * (pose.heading + dheading))))
        return Action(beta, pts, u, pose, Pose(float(end_xy[0]), float(end_xy[1]), heading),
                      self.length, index, name, float(turn))

    def _violation(self, xy: np.ndarray) -> np.ndarray:
        """How far each point (k, 2) lies outside the bounds shrunk by the margin, metres."""
        if self.bounds is None:
            return np.zeros(len(xy))
        x0, x1, y0, y1 = self.bounds
        m = self.margin
        dx = np.maximum(np.maximum(x0 + m - xy[:, 0], xy[:, 0] - (x1 - m)), 0.0)
        dy = np.maximum(np.maximum(y0 + m - xy[:, 1], xy[:, 1] - (y1 - m)), 0.0)
        return np.hypot(dx, dy)

    def _acceptable(self, action: Action, start_violation: float) -> bool:
        """Inside the bounds all along; or, from a pose already outside them (after a
        turn-back), never farther out than the start and ending closer in."""
        return bool(_accepts(self._violation(action.points), start_violation))

    @property
    def size(self) -> int:
        return len(self._shapes)

    # --- the continuous action space: one shape per turn in turn_bounds -----------------
    @property
    def turn_bounds(self) -> tuple[float, float]:
        """The interval of heading changes (rad) the continuous space spans: turn_span, or
        that of the discrete turns (+-60 degrees by default), where every shape follows its circular
        arc (the Hermite curvature stays within 0.5 % of turn / length at 60 degrees, 2.0 %
        at 90, 5.9 % at 120; it reaches 20 % at the turn-back's 171 degrees) and the twin
        flies it at the cruise speed up to 1.59 m/s at 90 degrees
        (vehicle.reference.cornering_speed)."""
        if self.turn_span is not None:
            return float(self.turn_span[0]), float(self.turn_span[1])
        return float(min(self.turns)), float(max(self.turns))

    def action_at(self, pose: Pose, turn: float) -> Action:
        """The shape turning by `turn` rad (within turn_bounds) from `pose`, ignoring the
        bounds (`offers` says whether actions() would accept it). A turn of the discrete
        set gives exactly that action, its index and name included."""
        lo, hi = self.turn_bounds
        turn = float(turn)
        if not lo <= turn <= hi:
            raise ValueError(f"turn {turn} rad lies outside the action space [{lo}, {hi}]")
        if turn in self.turns:
            i = self.turns.index(turn)
            return self._place(self._shapes[i], pose, i, f"turn{np.degrees(turn):+.0f}", turn)
        return self._place(self._local(turn), pose, CONTINUOUS,
                           f"turn{np.degrees(turn):+.1f}", turn)

    def offered_turns(self, pose: Pose, turns: np.ndarray) -> np.ndarray:
        """Whether each of `turns` (k,) rad, within turn_bounds, gives an action `offers`
        accepts from `pose`, (k,) bool, in one vectorised check (a grid's local sample
        points are built once per set of turns and kept)."""
        key = tuple(float(t) for t in turns)
        local = self._grids.get(key)
        if local is None:
            local = self._grids[key] = np.stack([self._local(t)[1] for t in key])  # (k, M, 2)
        c, s = np.cos(pose.heading), np.sin(pose.heading)
        points = local @ np.array([[c, s], [-s, c]]) + (pose.x, pose.y)
        v = self._violation(points.reshape(-1, 2)).reshape(len(key), -1)
        return _accepts(v, float(self._violation(pose.xy[None])[0]))

    def offers(self, action: Action) -> bool:
        """Whether `action` keeps the rule of actions(): every sample inside the bounds, or,
        from a start outside them (after a turn-back), never farther out and ending closer
        in."""
        return self._acceptable(action, float(self._violation(action.start.xy[None])[0]))

    def all_actions(self, pose: Pose) -> list[Action]:
        """Every shape from `pose`, ignoring the bounds."""
        return [self._place(local, pose, i, f"turn{np.degrees(t):+.0f}", t)
                for i, (local, t) in enumerate(zip(self._shapes, self.turns, strict=True))]

    def actions(self, pose: Pose) -> list[Action]:
        """The actions offered at `pose`: those that stay inside the bounds (or, from
        outside, head back in); where none does, the single turn-back that strays least."""
        start = float(self._violation(pose.xy[None])[0])
        offered = [a for a in self.all_actions(pose) if self._acceptable(a, start)]
        if offered:
            return offered
        return [self.turn_back(pose)]

    def turn_back(self, pose: Pose) -> Action:
        """A near U-turn to the side that strays least outside the bounds (ties: the one
        ending closer to their centre)."""
        if self.bounds is None:
            centre = pose.xy
        else:
            x0, x1, y0, y1 = self.bounds
            centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
        options = [self._place(self._turn_back[side], pose, -1, "turn-back",
                               side * np.pi * TURN_BACK_FRACTION) for side in (-1, 1)]
        return min(options, key=lambda a: (round(float(self._violation(a.points).max()), 9),
                                           float(np.linalg.norm(a.end.xy - centre))))
