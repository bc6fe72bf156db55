"""Rewards, fantasy look-ahead, MCTS and the planners."""

import numpy as np
import pytest

from planner.actions import ActionSet, Pose
from planner.gp import GaussianProcess, Posterior
from planner.kernels import RBF, Matern52
from planner.lookahead import Lookahead
from planner.mcts import MCTS, exhaustive_values
from planner.planners import PLANNERS, PlannerConfig, make_planner
from planner.reward import point_rewards, trajectory_reward

BOUNDS = (-5.0, 5.0, -5.0, 5.0)


def belief(n=60, seed=0, kernel=None):
    rng = np.random.default_rng(seed)
    gp = GaussianProcess(kernel or RBF(1.0, 1.2), noise_var=1e-3)
    X = rng.uniform(-5, 5, (n, 2))
    gp.add(X, np.tanh(X[:, 0] - X[:, 1]))
    return gp


# --- rewards on a stub posterior with closed-form mean and std --------------------------
def test_rewards_by_hand():
    # A plane mu = 2x - y with std 0.5 everywhere: ||grad mu|| = sqrt(5) at every point.
    pts = np.array([[0.0, 0.0], [1.0, 2.0], [3.0, -1.0]])
    post = Posterior(2 * pts[:, 0] - pts[:, 1], np.full(3, 0.25), np.tile([2.0, -1.0], (3, 1)))
    assert trajectory_reward(post, 5.0, "bopomdp", "std") == pytest.approx(3 * (5**0.5 + 2.5))
    assert trajectory_reward(post, 5.0, "bopomdp", "var") == pytest.approx(3 * (5**0.5 + 1.25))
    assert trajectory_reward(post, 5.0, "ucb", "std") == pytest.approx((0 + 0 + 7) + 3 * 2.5)
    assert trajectory_reward(post, 5.0, "explorer", "std") == pytest.approx(1.5)
    assert trajectory_reward(post, 5.0, "explorer", "var") == pytest.approx(0.75)
    assert trajectory_reward(post, 5.0, cost=-2.0) == pytest.approx(3 * (5**0.5 + 2.5) - 2)
    with pytest.raises(ValueError, match="unknown reward"):
        point_rewards(post.mean, post.var, post.grad_mean, 1.0, "greedy")


# --- the look-ahead's fantasies against the GP's own ------------------------------------
@pytest.mark.parametrize("fantasy", ["mean", "sample"])
def test_lookahead_path_equals_gp_fantasies(fantasy):
    gp = belief(kernel=Matern52(1.0, 1.0))
    look = Lookahead(gp, kappa=3.0, fantasy=fantasy)
    s = ActionSet(bounds=BOUNDS)
    a1 = s.actions(Pose(0, 0, 0.3))[1]
    a2 = s.actions(a1.end)[3]
    a3 = s.actions(a2.end)[0]
    rng = np.random.default_rng(1)
    path = look.root
    for key, a in [((1,), a1), ((1, 3), a2)]:
        _, path = look.step(path, look.block(key, a.points), rng)
    b3 = look.block((1, 3, 0), a3.points)
    ours = look.posterior(path, b3)
    F, yF = look.fantasy_observations(path)
    with gp.fantasy(F, yF):
        ref = gp.posterior(a3.points)
    # Schur complements of the same matrices vs a block update of the n-point factor:
    # both exact; 1e-9 covers rounding in the differently ordered sums.
    np.testing.assert_allclose(ours.var, ref.var, atol=1e-9)
    np.testing.assert_allclose(ours.mean, ref.mean, atol=1e-9)
    np.testing.assert_allclose(ours.grad_mean, ref.grad_mean, atol=1e-8)
    if fantasy == "mean":
        np.testing.assert_allclose(yF, gp.posterior(F).mean, atol=1e-9)


def test_sampled_fantasy_draws_have_the_predictive_spread():
    gp = belief(n=20)
    look = Lookahead(gp, kappa=1.0, fantasy="sample")
    a = ActionSet().all_actions(Pose(0, 0, 0))[2]
    block = look.block((2,), a.points)
    rng = np.random.default_rng(2)
    ys = np.array([look.fantasy_observations(look.step(look.root, block, rng)[1])[1]
                   for _ in range(3000)])
    post = gp.posterior(a.points)
    sd = np.sqrt(post.var + gp.noise_var)
    # 3000 draws: standard error of the mean sd / 55; allow 5 of them.
    np.testing.assert_allclose(ys.mean(axis=0), post.mean, atol=5 * sd.max() / 55)
    np.testing.assert_allclose(ys.std(axis=0), sd, rtol=0.1)


# --- MCTS against exhaustive search -------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4, 5])
def test_mcts_agrees_with_exhaustive_search_on_small_trees(seed):
    gp = belief(n=40, seed=seed)
    pose = Pose(*np.random.default_rng(seed).uniform(-2, 2, 2), 0.5)
    s = ActionSet(bounds=BOUNDS)
    look = Lookahead(gp, kappa=2.0)
    exact = {a.index: v for a, v in exhaustive_values(look, pose, s, depth=2)}
    ranked = sorted(exact.values(), reverse=True)
    # 3000 iterations on a 30-node tree of deterministic (posterior-mean) returns: UCT has
    # concentrated on the best sequences, so its most visited child is optimal up to ties.
    result = MCTS(depth=2, iterations=3000, choose="visits").search(
        Lookahead(gp, kappa=2.0), pose, s, np.random.default_rng(seed))
    assert result.nodes == 1 + sum(1 + len(s.actions(a.end)) for a in s.actions(pose))
    chosen = result.action.index
    # Near-ties (under 2% apart) may go either way; the choice is never worse than that ...
    assert exact[chosen] >= ranked[0] - 0.02 * abs(ranked[0])
    # ... and where the best sequence is clearly best, MCTS finds exactly it.
    if ranked[0] - ranked[1] > 0.02 * abs(ranked[0]):
        assert exact[chosen] == ranked[0]
    # A child's mean return is an average over its subtree: never above its best sequence.
    for child in result.children:
        assert child.mean <= exact[child.action.index] + 1e-9


def test_exhaustive_fixtures_include_clear_winners():
    # The agreement test above is only strict where a winner is clear: make sure most of
    # its seeds have one, so it cannot pass on near-ties alone.
    clear = 0
    for seed in range(6):
        gp = belief(n=40, seed=seed)
        pose = Pose(*np.random.default_rng(seed).uniform(-2, 2, 2), 0.5)
        values = sorted((v for _, v in exhaustive_values(
            Lookahead(gp, kappa=2.0), pose, ActionSet(bounds=BOUNDS), depth=2)), reverse=True)
        clear += values[0] - values[1] > 0.02 * abs(values[0])
    assert clear >= 3


def test_mcts_depth_one_is_the_myopic_planner():
    gp = belief(seed=5)
    s = ActionSet(bounds=BOUNDS)
    pose = Pose(1.0, -1.0, 2.0)
    cfg = PlannerConfig(kappa=2.0, depth=1, iterations=50, choose="mean")
    tree = make_planner("bopomdp", cfg, np.random.default_rng(0), s).plan(gp, pose)
    myopic = make_planner("myopic", cfg, np.random.default_rng(0), s).plan(gp, pose)
    assert tree.index == myopic.index


def test_myopic_is_the_argmax_of_the_reward_on_the_gp_posterior():
    gp = belief(seed=6)
    s = ActionSet(bounds=BOUNDS)
    pose = Pose(-1.0, 2.0, -0.7)
    for sigma in ("std", "var"):
        cfg = PlannerConfig(kappa=5.0, sigma=sigma)
        d = make_planner("myopic", cfg, np.random.default_rng(0), s).decide(gp, pose)
        oracle = [trajectory_reward(gp.posterior(a.points), 5.0, "bopomdp", sigma)
                  for a in s.actions(pose)]
        np.testing.assert_allclose(d.values, oracle, rtol=1e-10)
        assert d.action.index == s.actions(pose)[int(np.argmax(oracle))].index
    ex = make_planner("explorer", PlannerConfig(), np.random.default_rng(0), s).decide(gp, pose)
    oracle = [np.sum(gp.posterior(a.points).std) for a in s.actions(pose)]
    assert ex.action.index == s.actions(pose)[int(np.argmax(oracle))].index


def test_random_planner_is_seeded_and_uses_every_action():
    gp = belief()
    s = ActionSet()
    picks = [make_planner("random", PlannerConfig(), np.random.default_rng(7), s).plan(
        gp, Pose(0, 0, 0)).index for _ in range(3)]
    assert len(set(picks)) == 1  # same seed, same choice
    p = make_planner("random", PlannerConfig(), np.random.default_rng(8), s)
    counts = np.bincount([p.plan(gp, Pose(0, 0, 0)).index for _ in range(500)], minlength=5)
    assert np.all(counts > 60)  # uniform: 100 each, 60 is over 4 sd below


@pytest.mark.parametrize("name", ["bopomdp", "sbo"])
@pytest.mark.parametrize("fantasy", ["mean", "sample"])
def test_tree_planners_are_repeatable(name, fantasy):
    gp = belief()
    s = ActionSet(bounds=BOUNDS)
    cfg = PlannerConfig(iterations=60, fantasy=fantasy)
    a = make_planner(name, cfg, np.random.default_rng(3), s).decide(gp, Pose(0, 0, 0))
    b = make_planner(name, cfg, np.random.default_rng(3), s).decide(gp, Pose(0, 0, 0))
    assert a.action.index == b.action.index and a.values == b.values


def test_tree_search_looks_past_a_poor_first_step():
    # Uncertainty only far ahead: a data-dense strip right in front and an unknown area
    # beyond a turn. Myopic sees equal nothing everywhere; depth 3 finds the way out.
    gp = GaussianProcess(RBF(1.0, 0.5), noise_var=1e-4)
    xs, ys = np.meshgrid(np.linspace(-5, 5, 41), np.linspace(-5, 5, 41))
    X = np.column_stack([xs.ravel(), ys.ravel()])
    known = ~((X[:, 0] > 0.5) & (X[:, 1] > 1.2))  # unknown: the north-east quadrant
    gp.add(X[known], np.zeros(known.sum()))
    s = ActionSet(bounds=BOUNDS)
    pose = Pose(0.0, 0.0, 0.0)
    cfg = PlannerConfig(kappa=5.0, depth=3, iterations=400, choose="mean")
    d = make_planner("exhaustive", cfg, np.random.default_rng(0), s).decide(gp, pose)
    t = make_planner("bopomdp", cfg, np.random.default_rng(0), s).decide(gp, pose)
    assert d.action.end.heading > 0  # the best sequence turns left, into the unknown
    assert t.action.index == d.action.index


def test_unknown_names_are_refused():
    with pytest.raises(ValueError, match="unknown planner 'greedy'"):
        make_planner("greedy", rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="sigma"):
        PlannerConfig(sigma="variance")
    with pytest.raises(ValueError, match="depth"):
        PlannerConfig(depth=0)
    with pytest.raises(ValueError, match="iterations"):
        PlannerConfig(iterations=0)
    assert set(PLANNERS) >= {"random", "explorer", "myopic", "sbo", "bopomdp"}


def _belief(height_scale: float, length_scale: float, kernel_cls=RBF) -> GaussianProcess:
    """A belief over a fixed random field, its heights times height_scale and its lengths
    times length_scale, with the kernel and noise scaled to match."""
    rng = np.random.default_rng(11)
    X = rng.uniform(-2.0, 2.0, size=(30, 2))
    y = np.sin(X[:, 0]) * np.cos(0.7 * X[:, 1])
    kernel = kernel_cls(variance=0.3 * height_scale**2,
                        lengthscale=(0.8 * length_scale, 1.3 * length_scale))
    gp = GaussianProcess(kernel, noise_var=0.01 * height_scale**2,
                         prior_mean=0.2 * height_scale)
    gp.add(X * length_scale, y * height_scale)
    return gp


@pytest.mark.parametrize("sigma", ["std", "var"])
@pytest.mark.parametrize("kind", ["bopomdp", "ucb", "explorer"])
def test_kernel_units_make_rewards_invariant_to_the_terrains_scale(kind, sigma):
    from planner.reward import reward_units

    P = np.random.default_rng(12).uniform(-2.5, 2.5, size=(40, 2))
    base = _belief(1.0, 1.0)
    post = base.posterior(P)
    want = point_rewards(post.mean, post.var, post.grad_mean, 5.0, kind, sigma,
                         reward_units(base.kernel, "kernel", sigma))
    for h, L in ((3.0, 1.0), (1.0, 4.0), (0.2, 0.5)):
        gp = _belief(h, L)
        post = gp.posterior(P * L)
        got = point_rewards(post.mean, post.var, post.grad_mean, 5.0, kind, sigma,
                            reward_units(gp.kernel, "kernel", sigma))
        if kind == "ucb":  # mu / sigma_f: heights scale with the kernel, less the mean's
            got, want_ = got - got.mean(), want - want.mean()  # ...constant, a shift only
        else:
            want_ = want
        # Float summation order only: the scaled fields are the same field.
        np.testing.assert_allclose(got, want_, rtol=1e-8, atol=1e-10)
        if kind == "bopomdp" and (h, L) != (1.0, 1.0):  # ...while the paper's units move
            paper = point_rewards(post.mean, post.var, post.grad_mean, 5.0, kind, sigma)
            assert not np.allclose(paper, want, rtol=1e-3)


def test_kernel_units_under_the_papers_unit_kernel_are_the_papers_reward():
    from planner.reward import reward_units

    gp = GaussianProcess(RBF(variance=1.0, lengthscale=1.0), noise_var=0.0025)
    gp.add(np.array([[0.0, 0.0], [1.0, 0.5], [-0.7, 1.2]]), np.array([0.3, -0.2, 0.5]))
    P = np.random.default_rng(13).uniform(-2, 2, size=(25, 2))
    post = gp.posterior(P)
    for kind in ("bopomdp", "ucb", "explorer"):
        for sigma in ("std", "var"):
            np.testing.assert_array_equal(
                point_rewards(post.mean, post.var, post.grad_mean, 5.0, kind, sigma,
                              reward_units(gp.kernel, "kernel", sigma)),
                point_rewards(post.mean, post.var, post.grad_mean, 5.0, kind, sigma))
    actions = ActionSet(length=1.0)
    for units in ("paper", "kernel"):
        planner = make_planner("bopomdp", PlannerConfig(iterations=60, units=units),
                               np.random.default_rng(3))
        picked = planner.plan(gp, Pose(0.0, 0.0, 0.0), actions)
        if units == "paper":
            first = picked
        else:
            assert picked.index == first.index
