"""The exact local posterior (planner/local.py) against the full exact GP."""

import numpy as np
import pytest

from planner.actions import ActionSet, Pose
from planner.gp import GaussianProcess
from planner.kernels import RBF, Matern32, Matern52
from planner.local import LOCAL_TOL, local_belief, screening_radius
from planner.lookahead import Lookahead
from planner.planners import PlannerConfig, make_planner

NOISE_VAR = 0.0025  # the default mission's: 5 cm readings
HALF = 15.0  # a 30 m square: far larger than a tree's reach plus the screening radius


def mission_path(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """n readings 1/8 m apart along a random walk of 1 m arcs, reflected into the square,
    of a smooth field plus 5 cm noise."""
    heading = np.repeat(np.cumsum(rng.normal(0.0, 0.5, n // 8 + 1)), 8)[:n]
    xy = np.cumsum(0.125 * np.column_stack([np.cos(heading), np.sin(heading)]), axis=0)
    xy = HALF - np.abs(np.mod(xy + HALF, 4 * HALF) - 2 * HALF)
    z = 0.5 + 0.4 * np.sin(xy[:, 0]) * np.cos(0.7 * xy[:, 1]) + 0.05 * rng.standard_normal(n)
    return xy, z


def full_belief(kernel, seed: int, n: int = 1500) -> GaussianProcess:
    X, y = mission_path(np.random.default_rng(seed), n)
    gp = GaussianProcess(kernel, noise_var=NOISE_VAR, prior_mean=0.5)
    gp.add(X, y)
    return gp


def tree_points(rng, centre, reach=3.0, m=200):
    """Query points spread over the square a depth-3 tree of 1 m actions can reach."""
    return centre + rng.uniform(-1, 1, (m, 2)) * reach / np.sqrt(2)


def test_the_rbf_radius_is_where_its_correlation_falls_to_the_tolerance():
    k = RBF(2.0, 1.5)
    # exp(-r^2 / 2 l^2) = tol  <=>  r = l sqrt(2 ln(1 / tol)); brentq's xtol is 1e-10.
    assert screening_radius(k, 1e-3) == pytest.approx(1.5 * np.sqrt(2 * np.log(1e3)), abs=1e-8)
    assert screening_radius(k, 1e-5) > screening_radius(k, 1e-3)
    with pytest.raises(ValueError, match="tolerance"):
        screening_radius(k, 0.0)


@pytest.mark.parametrize("kernel", [RBF(1.0, 1.0), Matern52(1.0, 1.0), Matern32(1.0, 0.7)],
                         ids=["rbf", "matern52", "matern32"])
def test_the_local_posterior_matches_the_full_gp_within_the_stated_tolerance(kernel):
    for seed in range(2):
        gp = full_belief(kernel, seed, 1500 - 500 * seed)
        rng = np.random.default_rng(10 + seed)
        for centre in (gp.X[-1], gp.X[gp.n // 2]):
            local = local_belief(gp, centre, 3.0)
            assert local.n < gp.n / 2  # the test is about dropping data, not keeping it all
            Q = tree_points(rng, centre)
            full, near = gp.posterior(Q), local.posterior(Q)
            # The tolerance planner/local.py states: 5 % of the predictive std on the mean,
            # 1 % on the variance (measured there: 1.4e-2 and 4e-4 at worst, for the RBF).
            std = np.sqrt(full.var + NOISE_VAR)
            assert np.all(np.abs(near.mean - full.mean) <= 0.05 * std)
            assert np.all(np.abs(near.var - full.var) <= 0.01 * full.var + 1e-12)


def test_fantasies_stay_exact_on_the_local_posterior():
    # A node's belief is the local posterior conditioned on its path's fantasies: the
    # Lookahead on the local GP against the full GP conditioned on the same fantasies.
    gp = full_belief(RBF(1.0, 1.0), 3)
    centre = gp.X[-1]
    rng = np.random.default_rng(4)
    F = tree_points(rng, centre, m=16)
    P = tree_points(rng, centre, m=40)
    look = Lookahead(local_belief(gp, centre, 3.0), kappa=1.0)
    path = look.root
    for i in range(2):
        _, path = look.step(path, look.block(("f", i), F[8 * i:8 * i + 8]))
    node = look.posterior(path, look.block("p", P))
    with gp.fantasy(F):  # posterior-mean fantasies, as the tree's default
        full = gp.posterior(P)
    # The same stated tolerance as the posterior itself: the fantasies add exact algebra.
    np.testing.assert_array_less(np.abs(node.mean - full.mean),
                                 0.05 * np.sqrt(full.var + NOISE_VAR))
    np.testing.assert_array_less(np.abs(node.var - full.var), 0.01 * full.var + 1e-12)


def test_a_belief_that_is_all_local_is_planned_on_as_it_is():
    gp = full_belief(RBF(1.0, 1.0), 5, n=96)
    middle = gp.X[48]
    # 12 m of path: every reading within 6 m of its middle, inside 3 m + the 4.8 m radius.
    assert local_belief(gp, middle, 3.0, LOCAL_TOL) is gp
    # ... so a planner with the local posterior decides exactly as one without it.
    actions = ActionSet(bounds=(-HALF, HALF, -HALF, HALF))
    pose = Pose(*middle, 0.3)
    a = make_planner("bopomdp", PlannerConfig(iterations=60), np.random.default_rng(0),
                     actions).decide(gp, pose)
    b = make_planner("bopomdp", PlannerConfig(iterations=60, local_tol=LOCAL_TOL),
                     np.random.default_rng(0), actions).decide(gp, pose)
    assert a.values == b.values and a.action.index == b.action.index


def test_a_planner_on_the_local_posterior_scores_the_actions_as_the_full_belief_does():
    gp = full_belief(RBF(1.0, 1.0), 6)
    actions = ActionSet(bounds=(-HALF, HALF, -HALF, HALF))
    pose = Pose(*gp.X[-1], 0.3)
    full = make_planner("myopic", PlannerConfig(), np.random.default_rng(0),
                        actions).decide(gp, pose)
    near = make_planner("myopic", PlannerConfig(local_tol=LOCAL_TOL), np.random.default_rng(0),
                        actions).decide(gp, pose)
    # Each value sums |grad mean| + kappa std over 8 points: the std's 1 % variance error is
    # 0.5 % of std, and the mean's slope error stays of the mean's relative order; 2 %.
    np.testing.assert_allclose(near.values, full.values, rtol=0.02)
    with pytest.raises(ValueError, match="local_tol"):
        PlannerConfig(local_tol=1.5)
