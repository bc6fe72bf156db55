"""Eq. splineConst on every action, and the bounded action set."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import quad

from planner.actions import CONTINUOUS, TURN_BACK_SWING, ActionSet, Pose, turns_up_to


def numeric_arc_length(action):
    def speed(u):
        return float(np.linalg.norm(action.derivative(np.array([u]))[0]))
    return quad(speed, 0.0, 1.0, epsabs=1e-12, epsrel=1e-12)[0]


@pytest.mark.parametrize("length", [1.0, 2.5])
@pytest.mark.parametrize("heading", [0.0, 1.0, -2.7])
def test_every_action_satisfies_the_spline_constraints(length, heading):
    pose = Pose(1.5, -2.0, heading)
    s = ActionSet(length=length)
    for a in s.all_actions(pose) + [s.turn_back(pose)]:
        # Starts at the pose (to rounding).
        np.testing.assert_allclose(a.position(np.array([0.0]))[0], pose.xy, atol=1e-12)
        # Leaves along the heading: the tangent's angle is the heading (Eq. splineConst).
        t = a.derivative(np.array([0.0]))[0]
        assert np.arctan2(t[1], t[0]) == pytest.approx(heading, abs=1e-9)
        # Arc length, checked by adaptive quadrature independent of the module's own rule.
        assert numeric_arc_length(a) == pytest.approx(length, abs=1e-6)
        # The end pose is the curve's end, heading along its end tangent.
        np.testing.assert_allclose(a.position(np.array([1.0]))[0], a.end.xy, atol=1e-9)
        te = a.derivative(np.array([1.0]))[0]
        assert np.angle(np.exp(1j * (np.arctan2(te[1], te[0]) - a.end.heading))) == \
            pytest.approx(0.0, abs=1e-9)


def test_samples_are_evenly_spaced_along_the_arc():
    a = ActionSet(length=2.0, samples=8).all_actions(Pose(0, 0, 0))[0]
    s = np.array([quad(lambda u: float(np.linalg.norm(a.derivative(np.array([u]))[0])),
                       0.0, ui)[0] for ui in a.sample_u])
    # A 1025-point arc-length table interpolated linearly: ~1e-6 m.
    np.testing.assert_allclose(s, np.arange(1, 9) / 8 * 2.0, atol=1e-5)
    np.testing.assert_allclose(a.points, a.position(a.sample_u), atol=1e-12)


def test_five_actions_go_straight_and_turn_both_ways():
    actions = ActionSet().all_actions(Pose(0, 0, 0))
    headings = [a.end.heading for a in actions]
    assert len(actions) == 5
    assert headings == sorted(headings)  # right sharp .. left sharp
    assert headings[2] == pytest.approx(0.0)
    assert headings[0] < headings[1] < 0 < headings[3] < headings[4]
    assert headings[0] == pytest.approx(-headings[4])


def test_actions_leaving_the_area_are_not_offered():
    s = ActionSet(bounds=(-5, 5, -5, 5))
    near_wall = s.actions(Pose(4.5, 0.0, 0.0))  # heading straight at the east wall
    assert 0 < len(near_wall) < 5
    for a in near_wall:
        assert np.all(np.abs(a.points) <= 5)
    # In a corner facing out, nothing fits: one turn-back towards the centre.
    cornered = s.actions(Pose(4.9, 4.9, np.pi / 4))
    assert [a.name for a in cornered] == ["turn-back"]
    back = cornered[0]
    end_dir = np.array([np.cos(back.end.heading), np.sin(back.end.heading)])
    assert end_dir @ (-back.end.xy) > 0  # it ends heading back towards the centre
    # The U-turn reaches 0.27 L ahead and 0.77 L to the side (checked below), so a mission
    # whose action bounds keep 0.8 L inside the mapped area never leaves it.
    assert np.all(np.abs(back.points) <= 5 + 0.8 * s.length)


def test_turn_backs_stay_within_eight_tenths_of_an_action_of_the_area():
    s = ActionSet(bounds=(-5, 5, -5, 5))
    rng = np.random.default_rng(0)
    for _ in range(300):
        pose = Pose(*rng.uniform(-5, 5, 2), rng.uniform(-np.pi, np.pi))
        for a in s.actions(pose):
            assert np.all(np.abs(a.points) <= 5 + 0.8 * s.length)


def test_bad_action_sets_are_refused():
    with pytest.raises(ValueError, match="length"):
        ActionSet(length=0.0)
    with pytest.raises(ValueError, match="samples"):
        ActionSet(samples=0)
    with pytest.raises(ValueError, match="no room"):
        ActionSet(bounds=(0, 1, 0, 1), margin=0.6)


@pytest.mark.parametrize("degrees", [60.0, 90.0, 120.0, 150.0])
def test_a_long_random_walk_never_leaves_the_area(degrees):
    # The mission's rule: action bounds TURN_BACK_SWING action lengths inside the mapped
    # area. From any pose the offered actions reach, a turn-back then stays inside: random
    # walks of 5 x 2000 actions (turn-backs included) keep every sample inside the area,
    # for the paper's five (60 degrees) and for the wider sets of max_turn_deg.
    s = ActionSet(bounds=(-AREA, AREA, -AREA, AREA), margin=TURN_BACK_SWING,
                  turns=turns_up_to(degrees))
    worst = 0.0
    for seed in range(5):
        rng = np.random.default_rng(seed)
        pose = Pose(0.0, 0.0, 0.0)
        for _ in range(2000):
            offered = s.actions(pose)
            a = offered[int(rng.integers(len(offered)))]
            worst = max(worst, float(np.abs(a.points).max()))
            pose = a.end
    assert worst <= AREA


def _curvature_by_three_points(action, n: int = 400) -> np.ndarray:
    """Signed curvature along the action from the circle through three neighbouring points
    of the curve (Menger curvature), independent of the spline's derivative formulas."""
    p = action.position(np.linspace(0.0, 1.0, n))
    a, b, c = p[:-2], p[1:-1], p[2:]
    cross = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    sides = (np.linalg.norm(b - a, axis=1) * np.linalg.norm(c - b, axis=1)
             * np.linalg.norm(c - a, axis=1))
    return 2.0 * cross / sides


@pytest.mark.parametrize("length", [0.75, 1.0, 2.0])
def test_every_shape_bends_like_its_circular_arc(length):
    """Each of the five shapes approximates the arc of the same turn and length: its
    curvature stays within 2 % of the arc's turn / length everywhere (the Hermite tangent
    must be 3x the Bezier handle; with 2x, the 60 degree shape ran 0.52-3.54 1/m)."""
    s = ActionSet(length=length)
    for a, turn in zip(s.all_actions(Pose(0.3, -0.2, 0.7)), s.turns, strict=True):
        k = _curvature_by_three_points(a)
        arc = turn / length
        # 400 points on a ~1 m curve: the three-point rule's own error is ~1e-5 relative.
        np.testing.assert_allclose(k, arc, atol=0.02 * abs(arc) + 1e-6)


def test_the_turn_back_bends_within_a_quarter_of_its_arc():
    """The 171 degree U-turn is one cubic too; it cannot follow its arc as closely, but its
    sharpest bend stays within 25 % of the arc's (it sets the cornering speed)."""
    s = ActionSet(length=1.0)
    a = s.turn_back(Pose(0.0, 0.0, 0.0))
    k = np.abs(_curvature_by_three_points(a))
    arc = 0.95 * np.pi
    assert arc * 0.75 < k.min() and k.max() < arc * 1.25


# --- the continuous action space (ActionSet.action_at) -----------------------------------
AREA = 5.0
_CONTINUOUS = ActionSet(bounds=(-AREA, AREA, -AREA, AREA), margin=TURN_BACK_SWING)
_lo, _hi = _CONTINUOUS.turn_bounds
# Poses within 1.5 action lengths of a wall (inside or just outside the margin), any heading.
_near_wall = st.tuples(st.floats(AREA - TURN_BACK_SWING - 1.5, AREA), st.floats(-AREA, AREA),
                       st.floats(-np.pi, np.pi), st.integers(0, 3))


def _pose_near_wall(args) -> Pose:
    along_wall, across, heading, side = args
    # Rotate the east wall's pose by side * 90 degrees: the four walls and their corners.
    c, s = np.cos(side * np.pi / 2), np.sin(side * np.pi / 2)
    x, y = c * along_wall - s * across, s * along_wall + c * across
    return Pose(float(x), float(y), float(heading + side * np.pi / 2))


def _assert_guarantees(s: ActionSet, pose: Pose, turn: float) -> None:
    """Every guarantee of the five for the shape turning by `turn` from `pose`."""
    a = s.action_at(pose, turn)
    # Starts at the pose, leaving along its heading (continuity with the previous action).
    np.testing.assert_allclose(a.position(np.array([0.0]))[0], pose.xy, atol=1e-12)
    t0 = a.derivative(np.array([0.0]))[0]
    assert np.angle(np.exp(1j * (np.arctan2(t0[1], t0[0]) - pose.heading))) == \
        pytest.approx(0.0, abs=1e-9)
    # Ends turned by exactly `turn`, at the stated arc length (independent quadrature).
    assert np.angle(np.exp(1j * (a.end.heading - pose.heading - turn))) == \
        pytest.approx(0.0, abs=1e-9)
    assert numeric_arc_length(a) == pytest.approx(a.length, abs=1e-6)
    # Samples at equal arc length: 1025-point table, linear interpolation, ~1e-6 m.
    arc = np.array([quad(lambda u: float(np.linalg.norm(a.derivative(np.array([u]))[0])),
                         0.0, ui)[0] for ui in a.sample_u])
    np.testing.assert_allclose(arc, np.arange(1, 9) / 8 * a.length, atol=1e-5)
    # The bounds rule against the points themselves (from a start inside the margin, an
    # action is offered exactly when every sample stays inside), and the vectorised check
    # agrees.
    if np.abs(pose.xy).max() <= AREA - TURN_BACK_SWING:
        assert s.offers(a) == bool(np.abs(a.points).max() <= AREA - TURN_BACK_SWING)
    assert bool(s.offered_turns(pose, np.array([turn]))[0]) == s.offers(a)


@settings(max_examples=150, deadline=None)
@given(_near_wall, st.floats(_lo, _hi))
def test_a_continuous_action_keeps_every_guarantee_of_the_five(args, turn):
    _assert_guarantees(_CONTINUOUS, _pose_near_wall(args), turn)


def test_the_continuous_space_passes_through_the_five_and_refuses_wider_turns():
    s = ActionSet()
    pose = Pose(0.4, -1.0, 2.0)
    for a in s.all_actions(pose):
        b = s.action_at(pose, a.turn)
        assert (b.index, b.name) == (a.index, a.name)
        np.testing.assert_array_equal(b.points, a.points)
    # Between two of the five, the shape lies between them: its end heading too.
    mid = s.action_at(pose, np.radians(45))
    assert mid.index == CONTINUOUS and mid.name == "turn+45.0"
    assert s.all_actions(pose)[3].end.heading < mid.end.heading < s.all_actions(pose)[4].end.heading
    with pytest.raises(ValueError, match="outside the action space"):
        s.action_at(pose, np.radians(61))


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_a_random_walk_of_continuous_turns_never_leaves_the_area(seed):
    # The mission's rule (TURN_BACK_SWING inside the area) holds for any turn in the
    # bounds: a walk of 300 uniformly drawn turns, each kept only if offered (else one of
    # the five that is, else the turn-back), keeps every sample inside the area.
    rng = np.random.default_rng(seed)
    pose = Pose(*rng.uniform(-AREA + 1, AREA - 1, 2), float(rng.uniform(-np.pi, np.pi)))
    for _ in range(300):
        a = _CONTINUOUS.action_at(pose, float(rng.uniform(_lo, _hi)))
        if not _CONTINUOUS.offers(a):
            offered = _CONTINUOUS.actions(pose)
            a = offered[int(rng.integers(len(offered)))]
        assert np.abs(a.points).max() <= AREA
        pose = a.end


@settings(max_examples=60, deadline=None)
@given(_near_wall)
def test_the_vectorised_check_of_a_turn_grid_agrees_with_each_action(args):
    pose = _pose_near_wall(args)
    turns = np.linspace(_lo, _hi, 61)
    mask = _CONTINUOUS.offered_turns(pose, turns)
    assert list(mask) == [_CONTINUOUS.offers(_CONTINUOUS.action_at(pose, t)) for t in turns]


# --- turns past +-60 degrees (turns_up_to, the mission's max_turn_deg) --------------------
def test_the_widened_sets_keep_the_papers_five_bit_for_bit_and_refuse_absurd_turns():
    # 60 degrees is the default's very floats (so every seeded result stays as it was).
    assert turns_up_to(60.0) == ActionSet().turns
    assert np.degrees(turns_up_to(90.0)) == pytest.approx([-90, -60, -30, 0, 30, 60, 90])
    assert np.degrees(turns_up_to(75.0)) == pytest.approx([-75, -60, -30, 0, 30, 60, 75])
    assert ActionSet(turns=turns_up_to(120.0)).turn_bounds == pytest.approx(
        (-2 * np.pi / 3, 2 * np.pi / 3))
    for bad in (0.0, -30.0, 151.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="widest turn"):
            turns_up_to(bad)
    with pytest.raises(ValueError, match="within"):
        ActionSet(turns=(0.0, np.radians(170.0)))


# The Hermite fit's largest curvature error relative to the arc's turn / length, measured
# (three-point rule) as 2.04 % at 90 degrees, 5.93 % at 120 and 12.98 % at 150: the bound
# each wider shape is held to, with ~10 % of it for the rule's and the fit's rounding.
_WIDE_BEND = {90.0: 0.0225, 120.0: 0.065, 150.0: 0.143}


@pytest.mark.parametrize("degrees", sorted(_WIDE_BEND))
def test_wider_shapes_bend_near_their_arcs(degrees):
    s = ActionSet(length=1.0, turns=turns_up_to(degrees))
    for a, turn in zip(s.all_actions(Pose(0.3, -0.2, 0.7)), s.turns, strict=True):
        k = _curvature_by_three_points(a)
        arc = turn / s.length
        # Within 60 degrees the 2 % of the paper's five; past it, the measured bound above.
        tol = 0.02 if abs(turn) <= np.pi / 3 + 1e-12 else _WIDE_BEND[degrees]
        np.testing.assert_allclose(k, arc, atol=tol * abs(arc) + 1e-6)
        if turn != 0.0:  # (the straight one's curvature is rounding noise around 0)
            assert np.all(np.sign(k) == np.sign(turn))  # never bends the other way


_WIDE = {d: ActionSet(bounds=(-AREA, AREA, -AREA, AREA), margin=TURN_BACK_SWING,
                      turns=turns_up_to(d)) for d in (90.0, 120.0)}


@settings(max_examples=150, deadline=None)
@given(_near_wall, st.sampled_from(sorted(_WIDE)), st.floats(-1.0, 1.0))
def test_a_wider_continuous_action_keeps_every_guarantee(args, degrees, fraction):
    s = _WIDE[degrees]
    _assert_guarantees(s, _pose_near_wall(args), fraction * s.turn_bounds[1])


