"""Batched widening (ActionBO.widen_batch): GP-BUCB batches of turns whose first visits
are evaluated in one product (Lookahead.steps)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_actions import AREA, _assert_guarantees, _pose_near_wall
from test_bo_mcts import (
    ACTIONS,
    SEEDED,
    WIDE,
    _flies_twice_alike,
    _reachable_near_wall,
    _walk,
    belief,
    steps_to_the_corner,
)

from planner.actions import CONTINUOUS, Pose
from planner.bo_mcts import BOMCTS, ActionBO, BelievedUCB, TurnGP
from planner.lookahead import Lookahead
from planner.mcts import Node
from planner.planners import PlannerConfig, make_planner

# The batched and the one-at-a-time first visits compute the same sums and products in a
# different order (one stacked k(F, P) - V_F^T V_P against one per pair of blocks), so
# they agree to rounding: rewards are sums of O(10) terms of O(1-100), and the fantasy
# factors pass through an m x m Cholesky of a well-conditioned (noise-regularised) matrix;
# 1e-9 relative is some 10^6 ulps of headroom and far below any difference a tree could
# act on (sibling rewards differ by > 1e-3 relative).
RTOL = 1e-9


@pytest.mark.parametrize("actions", [ACTIONS, WIDE, SEEDED],
                         ids=["60 degrees", "120 degrees", "90 degrees seeded with the five"])
@settings(max_examples=15, deadline=None)
@given(_reachable_near_wall, st.integers(0, 2**16), st.sampled_from([2, 3, 5]))
def test_every_batched_proposal_keeps_the_constraints(actions, args, seed, q):
    # Near the walls, with widening forced early (k = 3), every child a batched tree adds
    # flies an action the bounds rule offers, from its parent's end pose along its heading,
    # turning within the bounds, and no two children of a node share a turn.
    lo, hi = actions.turn_bounds
    pose = _pose_near_wall(args)
    search = BOMCTS(2, 60, settings=ActionBO(widen_k=3.0, widen_batch=q))
    result = search.search(Lookahead(belief(seed=seed % 7), 5.0), pose, actions,
                           np.random.default_rng(seed))
    root = Node((), pose, 0, None, children=list(result.children))
    checked = 0
    half = 0.5 * (hi - lo) / (ActionBO().grid - 1)
    for node in _walk(root):
        turns = np.array([c.action.turn for c in node.children])
        if len(turns) > 1:
            gaps = np.abs(turns[:, None] - turns[None, :])[np.triu_indices(len(turns), 1)]
            assert gaps.min() > half
        for child in node.children:
            a = child.action
            assert a.start == node.pose and child.pose == a.end
            assert actions.offers(a) or [c.action.name for c in node.children] == ["turn-back"]
            assert lo <= a.turn <= hi or a.name == "turn-back"
            assert np.abs(a.points).max() <= AREA
            if a.index == CONTINUOUS and checked < 2:  # quadrature is slow: the first two
                _assert_guarantees(actions, node.pose, a.turn)  # a BO proposal
                checked += 1


def test_a_batch_starts_with_the_single_proposal_and_spreads_by_gp_bucb():
    gp = belief()
    pose = Pose(0.0, 0.0, 0.3)
    tree = BOMCTS(3, 40, settings=ActionBO(widen_k=2.0))
    root = Node((), pose, 0, None)
    result = tree.search(Lookahead(gp, 5.0), pose, SEEDED, np.random.default_rng(0))
    root.children = list(result.children)
    root.N = 40
    single = tree.propose(root, SEEDED)
    batch = tree.propose_batch(root, SEEDED, 4)
    assert len(batch) == 4 and batch[0].turn == single.turn
    tried = [c.action.turn for c in root.children]
    assert all(np.min(np.abs(np.array(tried) - a.turn)) > 0 for a in batch)
    assert len({a.turn for a in batch}) == 4
    # GP-BUCB's acquisition keeps the mean and shrinks the sd only: with nothing picked it
    # is the plain UCB, and after a pick its sd at that turn is below the plain one.
    c = ActionBO()
    visits = np.array([ch.N for ch in root.children])
    turn_gp = TurnGP(np.array(tried), np.array([ch.R / ch.N for ch in root.children]), visits, c)
    theta = np.linspace(*SEEDED.turn_bounds, 61)
    np.testing.assert_array_equal(BelievedUCB(turn_gp, [], c, visits).ucb(theta, 0.0),
                                  turn_gp.ucb(theta, 0.0))
    np.testing.assert_allclose(BelievedUCB(turn_gp, [], c, visits).ucb(theta, 1.0),
                               turn_gp.ucb(theta, 1.0), rtol=1e-12)  # the same fit
    after = BelievedUCB(turn_gp, [batch[0].turn], c, visits)
    t = np.array([batch[0].turn])
    assert after.ucb(t, 1.0)[0] - after.ucb(t, 0.0)[0] < turn_gp.mean_sd(t)[1][0]


@pytest.mark.parametrize("fantasy", ["mean", "sample"])
def test_batched_first_visits_equal_one_step_each(fantasy):
    # The oracle: Lookahead.step, the unbatched path, for each block from the same path.
    gp = belief(n=80)
    pose = Pose(0.0, 0.0, 0.3)
    for kind in ("bopomdp", "ucb"):
        look = Lookahead(gp, 5.0, kind=kind, fantasy=fantasy)
        rng = np.random.default_rng(0)
        path, p = look.root, pose
        for depth in range(3):  # from the root, then from paths of one and two blocks
            turns = np.linspace(-1.2, 1.2, 4)
            acts = [SEEDED.action_at(p, t) for t in turns]
            blocks = look.blocks([("b", depth, t) for t in turns], [a.points for a in acts])
            state = rng.bit_generator.state
            batched = look.steps(path, blocks, rng)
            rng.bit_generator.state = state
            single = [look.step(path, b, rng) for b in blocks]
            for (r1, b1), (r2, b2) in zip(batched, single, strict=True):
                assert r1 == pytest.approx(r2, rel=RTOL)
                np.testing.assert_allclose(b1.W, b2.W, rtol=RTOL, atol=RTOL)
                np.testing.assert_array_equal(b1.z, b2.z)  # the same draws, in order
                assert b1.blocks == b2.blocks
            ends = look.steps(path, blocks, rng, extend=False)
            assert [b for _, b in ends] == [None] * 4
            np.testing.assert_allclose([r for r, _ in ends], [r for r, _ in single], rtol=RTOL)
            path, p = single[1][1], acts[1].end
    assert look.steps(look.root, []) == []


def test_the_trees_batched_children_carry_the_unbatched_first_visit():
    # Every child of a batched search holds the reward and fantasy belief that the
    # one-at-a-time step gives it from its parent's belief.
    gp = belief()
    look = Lookahead(gp, 5.0)
    pose = Pose(0.0, 0.0, 0.3)
    result = BOMCTS(3, 120, settings=ActionBO(widen_k=2.0, widen_batch=3)).search(
        look, pose, SEEDED, np.random.default_rng(0))
    root = Node((), pose, 0, look.root, children=list(result.children))
    proposals = 0
    for node in _walk(root):
        for child in node.children:
            r, b = look.step(node.belief, look.block(child.key, child.action.points),
                             extend=child.depth < 3)
            assert child.reward == pytest.approx(r, rel=RTOL)
            if b is not None:
                np.testing.assert_allclose(child.belief.W, b.W, rtol=RTOL, atol=RTOL)
            proposals += child.action.index == CONTINUOUS
    assert proposals >= 10  # the check covered many BO children (16 in this tree)


@pytest.mark.parametrize("q", [1, 2, 3, 5])
def test_batched_widening_keeps_the_progressive_widening_cap(q):
    # One child per widening, whatever q: after I iterations the root holds
    # max(5, floor(k sqrt(I - 1))) children, as unbatched (tests/test_bo_mcts.py).
    gp = belief()
    pose = Pose(0.0, 0.0, 0.3)
    for iterations in (10, 37, 150):
        result = BOMCTS(3, iterations, settings=ActionBO(widen_k=2.0, widen_batch=q)).search(
            Lookahead(gp, 5.0), pose, SEEDED, np.random.default_rng(0))
        assert len(result.children) == max(5, int(np.floor(2.0 * np.sqrt(iterations - 1))))


@pytest.mark.parametrize("fantasy", ["mean", "sample"])
@pytest.mark.parametrize("name", ["bopomdp-continuous", "sbo-continuous"])
def test_batched_planners_repeat_bit_for_bit_and_differ_from_unbatched(name, fantasy):
    gp = belief()
    runs = {}
    for q in (1, 3, 3):
        cfg = PlannerConfig(iterations=150, fantasy=fantasy, widen_k=2.0, widen_batch=q)
        planner = make_planner(name, cfg, np.random.default_rng(3), SEEDED)
        runs.setdefault(q, []).append(steps_to_the_corner(planner, gp))
    assert runs[3][0] == runs[3][1]
    assert runs[1][0] != runs[3][0]  # the batch is a different tree


def test_the_mission_widen_batch_reaches_the_tree_and_its_flights_repeat(tmp_path, capsys):
    from flight.cli import main
    from flight.config import ConfigError
    from flight.mission.build import planner_config
    from flight.mission.config import MissionConfig

    # The default is ActionBO's own (one child a proposal: every seeded result stays).
    assert MissionConfig().widen_batch == ActionBO().widen_batch == 1
    c = planner_config(MissionConfig(widen_batch=4, widen_k=2.0, depth=3, iterations=60))
    planner = make_planner("bopomdp-continuous", c, np.random.default_rng(0), SEEDED)
    assert planner._tree(c).settings.widen_batch == 4
    for bad in (0, 2.5, 62):
        with pytest.raises(ConfigError, match="widen_batch"):
            MissionConfig(widen_batch=bad)
    with pytest.raises(ValueError, match="widen_batch"):
        ActionBO(widen_batch=0)
    assert _flies_twice_alike(tmp_path, "--widen-k", "2", "--widen-batch", "3")[
        "widen_batch"] == 3
    capsys.readouterr()
    assert main(["fly", "--link", "kinematic", "--widen-batch", "0", "--steps", "1",
                 "--quiet", "--out", str(tmp_path / "bad")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("bopomdp: error:") and "widen_batch" in err and err.count("\n") == 1
