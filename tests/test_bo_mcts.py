"""The continuous planners: BO proposals inside the tree (planner/bo_mcts.py) and the
continuous myopic planner."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_actions import AREA, _pose_near_wall, numeric_arc_length

from planner.actions import CONTINUOUS, TURN_BACK_SWING, ActionSet, Pose, turns_up_to
from planner.bo_mcts import BOMCTS, ActionBO, TurnGP, maximise_ucb
from planner.gp import GaussianProcess
from planner.kernels import RBF
from planner.lookahead import Lookahead
from planner.mcts import Node
from planner.planners import PLANNERS, PlannerConfig, make_planner
from planner.reward import trajectory_reward

ACTIONS = ActionSet(bounds=(-AREA, AREA, -AREA, AREA), margin=TURN_BACK_SWING)
LO, HI = ACTIONS.turn_bounds
# The set widened to +-120 degrees (nine discrete turns; the mission's max_turn_deg).
WIDE = ActionSet(bounds=(-AREA, AREA, -AREA, AREA), margin=TURN_BACK_SWING,
                 turns=turns_up_to(120.0))
# The continuous turn over +-90 degrees seeded with the five (the mission's
# discrete_turn_deg 60 under max_turn_deg 90).
SEEDED = ActionSet(bounds=(-AREA, AREA, -AREA, AREA), margin=TURN_BACK_SWING,
                   turn_span=(-np.pi / 2, np.pi / 2))


def belief(n=60, seed=0):
    rng = np.random.default_rng(seed)
    gp = GaussianProcess(RBF(1.0, 1.2), noise_var=1e-3)
    X = rng.uniform(-AREA, AREA, (n, 2))
    gp.add(X, np.tanh(X[:, 0] - X[:, 1]))
    return gp


def _walk(node):
    yield node
    for child in node.children:
        yield from _walk(child)


# Poses a mission reaches near a wall: inside the action bounds (the margin), within 1.5
# action lengths of them (a start drawn there, or the end of an offered action).
_EDGE = AREA - TURN_BACK_SWING
_reachable_near_wall = st.tuples(st.floats(_EDGE - 1.5, _EDGE), st.floats(-_EDGE, _EDGE),
                                 st.floats(-np.pi, np.pi), st.integers(0, 3))


@pytest.mark.parametrize("actions", [ACTIONS, WIDE, SEEDED],
                         ids=["60 degrees", "120 degrees", "90 degrees seeded with the five"])
@settings(max_examples=20, deadline=None)
@given(_reachable_near_wall, st.integers(0, 2**16))
def test_every_action_the_tree_tries_keeps_the_constraints(actions, args, seed):
    # Near the walls, with widening forced early (k = 3: a node widens from N = 3), every
    # node of the tree flies an action the bounds rule offers, from its parent's end pose
    # along its heading, at the stated length, turning within the bounds (or turning back),
    # for the paper's span and for the widest set measured (120 degrees).
    lo, hi = actions.turn_bounds
    pose = _pose_near_wall(args)
    search = BOMCTS(2, 60, settings=ActionBO(widen_k=3.0))
    gp = belief(seed=seed % 7)
    root_actions = []
    result = search.search(Lookahead(gp, 5.0), pose, actions, np.random.default_rng(seed))
    root = Node((), pose, 0, None, children=list(result.children))
    for node in _walk(root):
        for child in node.children:
            a = child.action
            root_actions.append(a)
            assert a.start == node.pose and child.pose == a.end
            assert actions.offers(a) or [c.action.name for c in node.children] == ["turn-back"]
            assert lo <= a.turn <= hi or a.name == "turn-back"
            # The mission's margin rule: whatever the tree tries stays in the area.
            assert np.abs(a.points).max() <= AREA
    for a in root_actions[:6]:  # quadrature is slow: the first few
        assert numeric_arc_length(a) == pytest.approx(a.length, abs=1e-6)


def test_widening_adds_turns_between_the_five_and_never_repeats_one():
    gp = belief()
    pose = Pose(0.0, 0.0, 0.3)
    search = BOMCTS(3, 300)
    result = search.search(Lookahead(gp, 5.0), pose, ACTIONS, np.random.default_rng(0))
    turns = [c.action.turn for c in result.children]
    # k = 0.5, alpha = 0.5: floor(0.5 sqrt(299)) = 8 children at the root after 300 visits.
    assert len(turns) == 8
    assert set(ACTIONS.turns) <= set(turns)  # seeded with the discrete set
    assert len(set(np.round(turns, 9))) == len(turns)
    assert all(LO <= t <= HI for t in turns)


def test_a_tree_seeded_with_the_five_proposes_turns_past_them_within_the_span():
    # The span (+-90) is wider than the seeds (the five): each node's first children are
    # the five, in the tree's random order, and the widening proposes past +-60 (the
    # acquisition's sd is largest farthest from the seeds) but never past +-90.
    gp = belief()
    pose = Pose(0.0, 0.0, 0.3)
    assert SEEDED.turns == ACTIONS.turns and SEEDED.turn_bounds == (-np.pi / 2, np.pi / 2)
    result = BOMCTS(3, 300, settings=ActionBO(widen_k=3.0)).search(
        Lookahead(gp, 5.0), pose, SEEDED, np.random.default_rng(0))
    nodes = [n for c in result.children for n in _walk(c)]
    seeded = [n for n in [Node((), pose, 0, None, children=list(result.children)), *nodes]
              if len(n.children) >= len(SEEDED.actions(n.pose))]
    assert len(seeded) > 1
    for node in seeded:
        first = [c.action.turn for c in node.children[:len(SEEDED.actions(node.pose))]]
        assert sorted(first) == sorted(a.turn for a in SEEDED.actions(node.pose))
    turns = np.array([c.action.turn for n in seeded for c in n.children
                      if c.action.name != "turn-back"])
    assert np.any(np.abs(turns) > np.pi / 3 + 1e-9)
    assert np.all(np.abs(turns) <= np.pi / 2)
    with pytest.raises(ValueError, match="turn span"):
        ActionSet(turn_span=(-np.pi / 2, np.pi / 6))  # leaves out the +60 seed


def test_widening_at_the_root_alone_leaves_deeper_nodes_to_the_offered_actions():
    # widen_depth = 1 with widening forced early (k = 3: from N = 3): the root widens past
    # the five, every deeper node keeps to the discrete actions its pose offers.
    gp = belief()
    pose = Pose(0.0, 0.0, 0.3)
    result = BOMCTS(3, 300, settings=ActionBO(widen_k=3.0, widen_depth=1)).search(
        Lookahead(gp, 5.0), pose, ACTIONS, np.random.default_rng(0))
    assert len(result.children) > len(ACTIONS.actions(pose))
    deeper = [n for c in result.children for n in _walk(c)]
    assert any(n.children for n in deeper)
    for node in deeper:
        offered = {a.turn for a in ACTIONS.actions(node.pose)}
        assert {c.action.turn for c in node.children} <= offered
    # Without the limit the same search widens below the root too.
    result = BOMCTS(3, 300, settings=ActionBO(widen_k=3.0)).search(
        Lookahead(gp, 5.0), pose, ACTIONS, np.random.default_rng(0))
    deeper = [n for c in result.children for n in _walk(c)]
    assert any(c.action.index == CONTINUOUS for n in deeper for c in n.children)
    with pytest.raises(ValueError, match="widen_depth"):
        ActionBO(widen_depth=0)


def test_the_planner_passes_its_proposal_settings_to_the_tree():
    gp = belief()
    planner = make_planner("bopomdp-continuous", PlannerConfig(depth=2, iterations=60),
                           np.random.default_rng(0), ACTIONS)
    planner.action_bo = ActionBO(widen_k=3.0, widen_depth=1)
    decision = planner.decide(gp, Pose(0.0, 0.0, 0.3))
    assert len(decision.candidates) > len(ACTIONS.actions(Pose(0.0, 0.0, 0.3)))


def _toy_node(turns, means, visits):
    """A node at the origin whose children flew `turns` with mean returns `means`."""
    v = Node((), Pose(0.0, 0.0, 0.0), 0, None)
    for t, m, n in zip(turns, means, visits, strict=True):
        a = ACTIONS.action_at(v.pose, t)
        v.children.append(Node((t,), a.end, 1, None, a, 0.0, m * n, n))
    v.N = int(sum(visits))
    return v


@pytest.mark.parametrize("beta", [0.5, 1.0, 3.0])
def test_the_acquisitions_argmax_matches_a_brute_force_grid(beta):
    # The five seeds and one turn proposed earlier; the best returns around -20 degrees.
    turns = np.radians([-60.0, -30.0, 0.0, 30.0, 60.0, -45.0])
    means = np.array([1.0, 2.5, 2.2, 0.5, 1.5, 1.2])
    visits = np.array([3, 9, 6, 2, 4, 2])
    settings_ = ActionBO(beta=beta)
    v = _toy_node(turns, means, visits)
    proposed = BOMCTS(3, 10, settings=settings_).propose(v, ACTIONS)
    # The oracle: an independent GP (R&W Eq. 2.25-2.26 by explicit inverse) on 20001 turns,
    # excluding the half cell around each child the proposal never returns to.
    y = (means - means.mean()) / means.std()
    def k(a, b):
        return np.exp(-0.5 * ((a[:, None] - b[None, :]) / settings_.lengthscale) ** 2)
    Kinv = np.linalg.inv(k(turns, turns) + np.diag(settings_.noise / visits))
    grid = np.linspace(LO, HI, 20001)
    Ks = k(grid, turns)
    sd = np.sqrt(np.maximum(1 - np.einsum("ij,jk,ik->i", Ks, Kinv, Ks), 0))
    ucb = Ks @ Kinv @ y + beta * sd
    half = 0.5 * (HI - LO) / (settings_.grid - 1)
    ucb[np.min(np.abs(grid[:, None] - turns[None, :]), axis=1) <= half] = -np.inf
    best = grid[np.argmax(ucb)]
    # An interior maximum, away from the tried turns (with beta = 0 the mean's maximum sits
    # on the best child, which a proposal never repeats: no test of the search there).
    assert np.min(np.abs(best - turns)) > 2 * half
    got = TurnGP(turns, means, visits, settings_).ucb(np.array([proposed.turn]), beta)[0]
    # The parabolic step leaves O(h^3) of the value (h = 2 degrees): 1e-3 of the range of
    # the standardised acquisition; and the turn within a tenth of a grid cell.
    assert got >= ucb.max() - 1e-3
    assert proposed.turn == pytest.approx(best, abs=0.1 * 2 * half)


def test_maximise_ucb_keeps_to_the_allowed_turns_and_reports_none_left():
    gp = TurnGP(np.array([0.0]), np.array([1.0]), np.array([1]), ActionBO())
    theta = np.linspace(LO, HI, 61)
    turn, i = maximise_ucb(gp, 1.0, theta, theta > 0.2)
    assert turn > 0.2 and theta[i] > 0.2
    turn, _ = maximise_ucb(gp, 1.0, theta, np.zeros(61, bool))
    assert np.isnan(turn)


def test_a_cornered_node_still_widens_inside_its_narrow_offer():
    # Heading for the east wall near the north-east corner only the sharp left turn of the
    # five fits, and turns of 48-60 degrees: the node widens within them (up to its cap of
    # floor(0.5 sqrt(299)) = 8), never proposing a refused one.
    gp = belief()
    pose = Pose(3.9, 3.0, 0.6)
    assert [a.name for a in ACTIONS.actions(pose)] == ["turn+60"]
    grid = np.linspace(LO, HI, ActionBO().grid)
    fits = ACTIONS.offered_turns(pose, grid)
    assert fits.sum() == 6
    result = BOMCTS(2, 300).search(Lookahead(gp, 5.0), pose, ACTIONS, np.random.default_rng(0))
    assert len(result.children) == 6
    assert all(ACTIONS.offers(c.action) for c in result.children)


def steps_to_the_corner(planner, gp) -> list:
    """Four decisions from (3, 3.5), towards the corner (the turn-back rule too): each one's
    values, candidate turns and chosen action's points, to compare runs bit for bit."""
    pose, out = Pose(3.0, 3.5, 0.5), []
    for _ in range(4):
        d = planner.decide(gp, pose)
        out.append((d.values, [a.turn for a in d.candidates], d.action.points.tobytes()))
        pose = d.action.end
    return out


@pytest.mark.parametrize("actions", [ACTIONS, SEEDED], ids=["60 degrees", "90 seeded"])
@pytest.mark.parametrize("name", ["bopomdp-continuous", "sbo-continuous", "myopic-continuous"])
@pytest.mark.parametrize("fantasy", ["mean", "sample"])
def test_continuous_planners_repeat_bit_for_bit(name, fantasy, actions):
    gp = belief()
    cfg = PlannerConfig(iterations=150, fantasy=fantasy)
    runs = [steps_to_the_corner(make_planner(name, cfg, np.random.default_rng(3), actions),
                                gp) for _ in range(2)]
    assert runs[0] == runs[1]


@pytest.mark.parametrize("actions", [ACTIONS, SEEDED], ids=["60 degrees", "90 seeded"])
def test_continuous_myopic_is_no_worse_than_the_five_and_finds_the_grid_optimum(actions):
    gp = belief(seed=4)
    lo, hi = actions.turn_bounds
    turns = []
    for pose in (Pose(-1.0, 2.0, -0.7), Pose(1.5, -0.5, 2.2), Pose(0.0, 0.0, 0.0)):
        d = make_planner("myopic-continuous", PlannerConfig(), np.random.default_rng(0),
                         actions).decide(gp, pose)
        five = make_planner("myopic", PlannerConfig(), np.random.default_rng(0),
                            actions).decide(gp, pose)
        # Its value is Eq. traj_val_belief on the GP itself (the oracle the myopic test uses).
        chosen = trajectory_reward(gp.posterior(d.action.points), 5.0)
        assert chosen == pytest.approx(max(d.values), rel=1e-10)
        assert chosen >= max(five.values) - 1e-12
        # Against a 0.1 degree grid between the best seed's neighbours (the reward's best
        # mode lies there unless two modes sit in different cells: not on these poses).
        grid = [actions.action_at(pose, t) for t in np.linspace(lo, hi, 1201)]
        best = max(trajectory_reward(gp.posterior(a.points), 5.0) for a in grid
                   if actions.offers(a))
        # Brent to xatol 1e-4 rad vs a 1.7e-3 rad grid: within 1e-4 of the reward.
        assert chosen >= best - 1e-4 * abs(best)
        turns.append(d.action.turn)
    # Seeded with the five over +-90, the search goes past the widest seed (on two poses).
    assert (max(np.abs(turns)) > np.pi / 3) == (hi > np.pi / 3)


def test_continuous_myopic_near_a_wall_warns_nothing():
    # Near the wall some turns of the searched cell are refused (they score inf), and Brent's
    # parabola through them was NaN: numpy warned, and under -W error the flight crashed (3
    # of these 78 poses did). Now the search is silent and picks an offered turn.
    import warnings

    gp = belief()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for x in np.linspace(_EDGE - 1.0, _EDGE, 6):
            for heading in np.linspace(-np.pi, np.pi, 13):
                d = make_planner("myopic-continuous", PlannerConfig(),
                                 np.random.default_rng(0), ACTIONS).decide(
                                     gp, Pose(float(x), 0.0, float(heading)))
                assert ACTIONS.offers(d.action) or d.action.index == -1


def test_continuous_planners_come_after_the_papers():
    names = list(PLANNERS)
    assert names[:6] == ["random", "explorer", "myopic", "sbo", "bopomdp", "exhaustive"]
    assert names[6:] == ["bopomdp-continuous", "myopic-continuous", "sbo-continuous"]


def test_the_commands_take_the_continuous_names(tmp_path, capsys):
    import json

    from flight.cli import main

    out = tmp_path / "exp"
    names = "bopomdp,bopomdp-continuous,myopic-continuous,sbo-continuous"
    assert main(["experiment", "--planners", names, "--trials", "2", "--steps", "3",
                 "--iterations", "40", "--workers", "1", "--quiet", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["planners"]) == set(names.split(","))
    assert summary["paired"]["bopomdp_vs_bopomdp-continuous"]["n"] == 2
    assert main(["fly", "--link", "kinematic", "--planner", "bopomdp-continuos", "--steps",
                 "1", "--out", str(tmp_path / "fly"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("bopomdp: error:") and "bopomdp-continuous" in err


def test_the_mission_widens_the_turns_to_max_turn_deg(tmp_path):
    import json

    from flight.cli import main
    from flight.mission.build import make_action_set
    from flight.mission.config import MissionConfig
    from twin.models.terrain_gen import two_pits

    terrain = two_pits(np.random.default_rng(0))
    # The default is the paper's five, the very floats (every seeded result stays).
    assert make_action_set(MissionConfig(), terrain).turns == ActionSet().turns
    wide = make_action_set(MissionConfig(max_turn_deg=90), terrain)
    assert wide.size == 7 and wide.turn_bounds == pytest.approx((-np.pi / 2, np.pi / 2))
    # The flag reaches the flight: its record holds it, and every step turns within it
    # (or turns back).
    out = tmp_path / "fly"
    assert main(["fly", "--link", "kinematic", "--planner", "bopomdp-continuous",
                 "--max-turn-deg", "90", "--steps", "6", "--depth", "2", "--quiet",
                 "--rerun", "off", "--out", str(out)]) == 0
    assert json.loads((out / "run.json").read_text())["config"]["max_turn_deg"] == 90.0
    heading = np.loadtxt(out / "steps.csv", delimiter=",", skiprows=1, usecols=7)
    turns = np.degrees(np.abs(np.angle(np.exp(1j * np.diff(heading)))))
    assert np.all((turns <= 90 + 1e-6) | np.isclose(turns, 171, atol=1e-6))


def test_the_mission_seeds_the_continuous_turn_with_discrete_turn_deg(tmp_path, capsys):

    from flight.cli import main
    from flight.config import ConfigError
    from flight.mission.build import make_action_set
    from flight.mission.config import MissionConfig
    from twin.models.terrain_gen import two_pits

    terrain = two_pits(np.random.default_rng(0))
    five = make_action_set(MissionConfig(), terrain)
    seeded = make_action_set(MissionConfig(max_turn_deg=90, discrete_turn_deg=60), terrain)
    # The paper's five, the very floats, as seeds; the continuous turn spans +-90.
    assert seeded.turns == five.turns and five.turn_span is None
    assert seeded.turn_bounds == (-float(np.radians(90.0)), float(np.radians(90.0)))
    # Equal to max_turn_deg it changes nothing (the same action set as without it).
    assert make_action_set(MissionConfig(max_turn_deg=90, discrete_turn_deg=90),
                           terrain) == make_action_set(MissionConfig(max_turn_deg=90), terrain)
    with pytest.raises(ConfigError, match="discrete_turn_deg 90 must be at most max_turn_deg 60"):
        MissionConfig(discrete_turn_deg=90)
    # Seeded flights repeat bit for bit, and every step turns within +-90 (or turns back).
    config = _flies_twice_alike(tmp_path)
    assert (config["max_turn_deg"], config["discrete_turn_deg"]) == (90.0, 60.0)
    heading = np.loadtxt(tmp_path / "a" / "steps.csv", delimiter=",", skiprows=1, usecols=7)
    turns = np.degrees(np.abs(np.angle(np.exp(1j * np.diff(heading)))))
    assert np.all((turns <= 90 + 1e-6) | np.isclose(turns, 171, atol=1e-6))
    # A bad value is one line and exit 2.
    capsys.readouterr()
    assert main(["fly", "--link", "kinematic", "--discrete-turn-deg", "0", "--steps", "1",
                 "--quiet", "--out", str(tmp_path / "bad")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("bopomdp: error:") and "discrete_turn_deg" in err
    assert err.count("\n") == 1


def _flies_twice_alike(tmp_path, *flags: str) -> dict:
    """Fly bopomdp-continuous over +-90 seeded with the five (6 kinematic steps, depth 2,
    `flags` added) into tmp_path/a and tmp_path/b; assert their steps.csv agree but for wall
    times; the recorded mission config."""
    import json

    from flight.cli import main

    flights = []
    for name in ("a", "b"):
        out = tmp_path / name
        assert main(["fly", "--link", "kinematic", "--planner", "bopomdp-continuous",
                     "--max-turn-deg", "90", "--discrete-turn-deg", "60", *flags,
                     "--steps", "6", "--depth", "2", "--quiet", "--rerun", "off",
                     "--out", str(out)]) == 0
        flights.append((out / "steps.csv").read_text().splitlines())
    columns = flights[0][0].split(",")
    keep = [i for i, c in enumerate(columns) if "time" not in c]  # wall times differ
    assert [[r.split(",")[i] for i in keep] for r in flights[0]] == \
        [[r.split(",")[i] for i in keep] for r in flights[1]]
    return json.loads((tmp_path / "a" / "run.json").read_text())["config"]


@pytest.mark.parametrize("k", [0.5, 1.0, 2.0])
def test_a_larger_widen_k_widens_earlier(k):
    # The root of a search of I iterations was visited I - 1 times before its last
    # expansion, so it holds max(5, floor(k sqrt(I - 1))) children (the span, +-90 seeded
    # with the five, has room for 24 of them): six first after 145 iterations with k = 0.5,
    # 37 with k = 1, 10 with k = 2; after 150, 6, 12 and 24.
    gp = belief()
    pose = Pose(0.0, 0.0, 0.3)
    for iterations in (10, 37, 145, 150):
        result = BOMCTS(3, iterations, settings=ActionBO(widen_k=k)).search(
            Lookahead(gp, 5.0), pose, SEEDED, np.random.default_rng(0))
        expected = max(len(SEEDED.actions(pose)), int(np.floor(k * np.sqrt(iterations - 1))))
        assert len(result.children) == expected, (k, iterations)


def test_the_mission_widen_k_reaches_the_tree_and_its_flights_repeat(tmp_path, capsys):

    from flight.cli import main
    from flight.config import ConfigError
    from flight.mission.build import planner_config
    from flight.mission.config import MissionConfig

    # The default is ActionBO's own k (every seeded result stays); the key reaches the tree.
    assert MissionConfig().widen_k == ActionBO().widen_k == 0.5
    gp, pose = belief(), Pose(0.0, 0.0, 0.3)
    counts = {}
    for k in (0.5, 2.0):
        c = planner_config(MissionConfig(widen_k=k, depth=3, iterations=150))
        planner = make_planner("bopomdp-continuous", c, np.random.default_rng(0), SEEDED)
        counts[k] = len(planner.decide(gp, pose).candidates)
    assert counts == {0.5: 6, 2.0: 24}  # floor(k sqrt(149)), as above
    with pytest.raises(ConfigError, match="widen_k must be a positive number"):
        MissionConfig(widen_k=0)
    # A flight with --widen-k 2 repeats bit for bit, and its record holds the key.
    assert _flies_twice_alike(tmp_path, "--widen-k", "2")["widen_k"] == 2.0
    capsys.readouterr()
    assert main(["fly", "--link", "kinematic", "--widen-k", "-1", "--steps", "1",
                 "--quiet", "--out", str(tmp_path / "bad")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("bopomdp: error:") and "widen_k" in err and err.count("\n") == 1
