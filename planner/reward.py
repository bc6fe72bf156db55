"""Trajectory rewards: Eq. traj_val_belief (BO-POMDP and myopic), UCB (SBO) and the
myopic explorer's uncertainty alone, plus the cost term of Eq. approx_reward_fn (which
the planners leave at zero, as the paper's experiments do).

The paper's text says sigma "denotes the variance" of the belief while its symbol reads as
a standard deviation. The two readings behave very differently (with the variance,
exploration dominates while the belief is uncertain and vanishes quickly once it is not),
so every reward takes `sigma="std"` or `sigma="var"`.

The sum ||grad mu|| + kappa sigma adds a slope (no unit) to a height (metres), so the
balance kappa strikes depends on the terrain's scale. The paper fixes the kernel at
variance 1 and length scale 1, where that does not show. A belief that learns its kernel
does show it: on pits twice as deep the learned signal std falls to ~0.55 of the paper's
and the exploration term shrinks against slopes twice as steep, so BO-POMDP stays in the
first pit it finds. `units="kernel"` measures both terms in the belief's own units, the
slope times the length scale over the signal std and sigma over the signal std (the
variance over the signal variance): identical to the paper's sum under its fixed kernel,
and unchanged when the terrain's heights or lengths are scaled together with the kernel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

REWARD_KINDS = ("bopomdp", "ucb", "explorer")
SIGMA_READINGS = ("std", "var")  # the one list of the paper's two readings of sigma
REWARD_UNITS = ("paper", "kernel")


@dataclass(frozen=True)
class RewardUnits:
    """What each term is divided by: slope components (2,), heights, and sigma."""

    slope: np.ndarray
    height: float = 1.0
    sigma: float = 1.0


PAPER_UNITS = RewardUnits(np.ones(2))


def reward_units(kernel, units: str, sigma: str = "std") -> RewardUnits:
    """The units of `units` ("paper": metres and slopes as they are; "kernel": the
    kernel's signal std for heights and its length scales for distances)."""
    if units not in REWARD_UNITS:
        raise ValueError(f"reward units must be one of {', '.join(REWARD_UNITS)}, got "
                         f"{units!r}")
    if units == "paper":
        return PAPER_UNITS
    std = float(np.sqrt(kernel.variance))
    lengths = np.broadcast_to(np.atleast_1d(np.asarray(kernel.lengthscale, float)), (2,))
    return RewardUnits(std / lengths, std, std if sigma == "std" else std**2)


def check_reward_options(kind: str, sigma: str) -> None:
    if kind not in REWARD_KINDS:
        raise ValueError(f"unknown reward {kind!r}: use one of {', '.join(REWARD_KINDS)}")
    if sigma not in SIGMA_READINGS:
        raise ValueError(f"sigma must be 'std' or 'var', got {sigma!r}")


def point_rewards(mean: np.ndarray, var: np.ndarray, grad_mean: np.ndarray, kappa: float,
                  kind: str = "bopomdp", sigma: str = "std",
                  units: RewardUnits = PAPER_UNITS) -> np.ndarray:
    """The summand of each reward at M sample points, shape (M,).

    bopomdp:  ||grad mu(p_i)||_2 + kappa sigma(p_i)      (Eq. traj_val_belief)
    ucb:      mu(p_i) + kappa sigma(p_i)                 (SBO, Marchant et al. 2014)
    explorer: sigma(p_i)                                 (myopic explorer)
    with sigma the posterior std or variance of f as `sigma` says, each term in `units`.
    mean (M,), var (M,), grad_mean (M, 2)."""
    s = np.sqrt(np.maximum(var, 0.0)) if sigma == "std" else np.maximum(var, 0.0)
    s = s / units.sigma
    if kind == "bopomdp":
        gx, gy = grad_mean[:, 0] / units.slope[0], grad_mean[:, 1] / units.slope[1]
        return np.sqrt(gx**2 + gy**2) + kappa * s
    if kind == "ucb":
        return mean / units.height + kappa * s
    if kind == "explorer":
        return s
    raise ValueError(f"unknown reward {kind!r}: use one of {', '.join(REWARD_KINDS)}")


def trajectory_reward(posterior, kappa: float, kind: str = "bopomdp", sigma: str = "std",
                      cost: float = 0.0, units: RewardUnits = PAPER_UNITS) -> float:
    """Eq. approx_reward_fn: the sum of `point_rewards` over a trajectory's sample points
    (a `planner.gp.Posterior` at those points) plus the trajectory's cost (0: no planner
    here charges for flying)."""
    return float(np.sum(point_rewards(posterior.mean, posterior.var, posterior.grad_mean,
                                      kappa, kind, sigma, units)) + cost)
