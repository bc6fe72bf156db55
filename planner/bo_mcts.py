"""MCTS over the continuous action space, each node's next action proposed by Bayesian
optimisation over the turn (the paper's future work; Morere, Marchant and Ramos, IROS 2018).

A node first tries the discrete set's offered actions (the turns 0, +-30, +-60 degrees, in
random order, as planner/mcts.py does); after that it may grow one more child whenever
progressive widening allows (at most max(seeds, k N^alpha) children after N visits;
Couetoux et al. 2011). The new child's turn maximises a UCB acquisition

    a(theta) = mu(theta) + beta sd(theta)

of a small 1-D GP over the turn fitted to the children's mean returns R_i / N_i
(standardised; RBF kernel; observation noise noise / N_i, since a mean of N_i noisy returns
has 1/N_i of their variance). The acquisition is maximised on a grid over the turn bounds,
over the grid points whose splines the bounds rule offers (ActionSet.offered_turns), then
refined by a parabolic step in the best one's cell; the refined turn's spline is checked
(ActionSet.offers), the grid point's standing in when it is refused.

With widen_batch = q > 1 a widening node proposes q turns at once by GP-BUCB (Desautels,
Krause and Burdick 2014: each next turn maximises the UCB whose sd also counts the batch's
earlier turns as seen, the mean unchanged), projects their trajectories and evaluates their
first visits from the node's belief in one product (Lookahead.steps), and adds them one
per widening that progressive widening allows, in the order picked (the first is the
single proposal). Default 1: one proposal per widening, as before, bit for bit.

Keys name nodes by their turns (not the discrete index), so a rollout's discrete action
and a tree child of the same turn share their trajectory block.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from planner.actions import Action, ActionSet
from planner.lookahead import Lookahead
from planner.mcts import MCTS, Node


@dataclass(frozen=True)
class ActionBO:
    """The proposal's settings (defaults measured in docs/benchmarks.md, "Continuous actions").

    lengthscale: RBF length scale over the turn, rad. beta: UCB weight (standardised returns).
    noise: observation noise variance of one return, in standardised units (a child of N
        visits gets noise / N). widen_k, widen_alpha: progressive widening, at most
        max(seeds, floor(widen_k N^widen_alpha)) children after N visits.
    grid: acquisition grid points over the turn bounds (the bounds rule is checked on
        them at once: ActionSet.offered_turns). tries: grid points whose exact spline is
        refused (float rounding at a wall) before the node stops widening.
    widen_depth: only nodes at a depth below this widen (1: the root alone), None: all.
        Every node by default: the root alone with k = 1 (which widens it from N = 36)
        was no better at equal planning time in 15-trial runs at depth 3 and worse at
        depth 4 (README, "Continuous actions").
    widen_batch: children a widening node proposes at once, q (1: one per widening, as
        before). With q > 1 the node picks q turns by GP-BUCB (BOMCTS.propose_batch),
        projects and evaluates their first visits in one product (Lookahead.steps) and
        adds them one per widening that progressive widening allows, the next batch
        proposed when they are all added.
    """

    lengthscale: float = 0.3
    beta: float = 1.0
    noise: float = 0.1
    widen_k: float = 0.5
    widen_alpha: float = 0.5
    grid: int = 61
    tries: int = 3
    widen_depth: int | None = None
    widen_batch: int = 1

    def __post_init__(self) -> None:
        for name in ("lengthscale", "noise", "widen_k"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0, got {v}")
        if not (math.isfinite(self.beta) and self.beta >= 0):
            raise ValueError(f"beta must be >= 0, got {self.beta}")
        if not 0 < self.widen_alpha < 1:
            raise ValueError(f"widen_alpha must be in (0, 1), got {self.widen_alpha}")
        if self.grid < 3 or self.tries < 1:
            raise ValueError("the acquisition needs a grid of >= 3 points and >= 1 try")
        if self.widen_depth is not None and self.widen_depth < 1:
            raise ValueError(f"widen_depth must be >= 1 or None, got {self.widen_depth}")
        if int(self.widen_batch) != self.widen_batch or self.widen_batch < 1:
            raise ValueError(f"widen_batch must be an integer >= 1, got {self.widen_batch}")


class TurnGP:
    """A 1-D GP over the turn fitted to the children's mean returns.

    turns (c,) rad, means (c,) mean returns, visits (c,) their counts; c >= 1.
    """

    def __init__(self, turns: np.ndarray, means: np.ndarray, visits: np.ndarray,
                 settings: ActionBO) -> None:
        self.turns = np.asarray(turns, dtype=float)
        y = np.asarray(means, dtype=float)
        scale = float(np.std(y)) or 1.0
        self._y = (y - float(np.mean(y))) / scale
        self._ell = settings.lengthscale
        K = self._k(self.turns, self.turns)
        K[np.diag_indices_from(K)] += settings.noise / np.asarray(visits, dtype=float)
        # R&W Alg. 2.1: L = chol(K + Sigma_n), alpha = L^T \ (L \ y).
        self._L = np.linalg.cholesky(K)
        self._alpha = np.linalg.solve(self._L.T, np.linalg.solve(self._L, self._y))

    def _k(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        d = (a[:, None] - b[None, :]) / self._ell
        return np.exp(-0.5 * d * d)

    def mean_sd(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean and std of the standardised return at turns theta (k,)."""
        Ks = self._k(np.atleast_1d(theta), self.turns)  # (k, c)
        v = np.linalg.solve(self._L, Ks.T)
        return Ks @ self._alpha, np.sqrt(np.maximum(1.0 - np.sum(v * v, axis=0), 0.0))

    def ucb(self, theta: np.ndarray, beta: float) -> np.ndarray:
        mu, sd = self.mean_sd(theta)
        return mu + beta * sd


def maximise_ucb(gp: TurnGP | BelievedUCB, beta: float, theta: np.ndarray,
                 allowed: np.ndarray) -> tuple[float, int]:
    """argmax of the UCB over the turns: the best `allowed` point of the grid `theta` (k,),
    refined by the vertex of the parabola through it and its two neighbours when both are
    allowed (one closed-form step of Brent's parabolic interpolation: the acquisition is
    smooth over the length scale, ~8 cells of the default grid, so near its maximum it is a
    parabola to O(h^3); tests/test_bo_mcts.py checks it against a 20001-point grid).
    Returns the turn (nan when nothing is allowed) and the grid index it refines."""
    values = np.where(allowed, gp.ucb(theta, beta), -np.inf)
    i = int(np.argmax(values))
    if not np.isfinite(values[i]):
        return math.nan, i
    if 0 < i < len(theta) - 1 and allowed[i - 1] and allowed[i + 1]:
        f0, f1, f2 = values[i - 1], values[i], values[i + 1]
        curvature = f0 - 2.0 * f1 + f2
        if curvature < 0:  # a maximum, within half a cell of theta_i as f1 >= f0, f2
            vertex = float(theta[i] + (theta[1] - theta[0]) * 0.5 * (f0 - f2) / curvature)
            if gp.ucb(np.array([vertex]), beta)[0] > f1:
                return vertex, i
    return float(theta[i]), i


class BelievedUCB:
    """The UCB of GP-BUCB (Desautels, Krause and Burdick 2014) for the j-th turn of a batch:
    the mean of `gp` (the children's returns) and the sd of the same GP had it also seen
    the batch's earlier turns, each as one return (the first visit each will get). A
    hallucinated return equal to the posterior mean leaves the mean unchanged, so only the
    sd shrinks around the turns already picked and the next pick moves elsewhere unless
    the mean there outweighs it."""

    def __init__(self, gp: TurnGP, picked: list[float], settings: ActionBO,
                 visits: np.ndarray) -> None:
        self._gp = gp
        turns = np.concatenate([gp.turns, picked])
        counts = np.concatenate([visits, np.ones(len(picked))])
        self._sd = TurnGP(turns, np.zeros(len(turns)), counts, settings)  # sd ignores y

    def ucb(self, theta: np.ndarray, beta: float) -> np.ndarray:
        return self._gp.mean_sd(theta)[0] + beta * self._sd.mean_sd(theta)[1]


class BOMCTS(MCTS):
    """Algorithm MCTS whose nodes widen over the continuous turn by BO (module docstring)."""

    def __init__(self, *args, settings: ActionBO | None = None, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.settings = settings or ActionBO()

    @staticmethod
    def _key(key: tuple, action: Action) -> tuple:
        return key + (action.turn,)

    def search(self, look: Lookahead, pose, actions: ActionSet, rng: np.random.Generator):
        self._closed: set[int] = set()
        # widen_batch > 1: each node's proposed children not yet added, with their first
        # visits (reward, fantasy belief), and the first visit of the child being added.
        self._pending: dict[int, list[tuple[Action, tuple]]] = {}
        self._visit: tuple | None = None
        return super().search(look, pose, actions, rng)

    def _untried_action(self, v: Node, look: Lookahead, actions: ActionSet,
                        rng: np.random.Generator) -> Action | None:
        seed = super()._untried_action(v, look, actions, rng)
        if seed is not None:
            return seed
        c = self.settings
        if c.widen_depth is not None and v.depth >= c.widen_depth:
            return None
        if id(v) in self._closed or len(v.children) >= max(
                len(self._actions_at(v.key, v.pose, actions)),
                math.floor(c.widen_k * v.N ** c.widen_alpha)):
            return None
        if c.widen_batch > 1:
            return self._next_of_batch(v, look, actions, rng)
        action = self.propose(v, actions)
        if action is None:
            self._closed.add(id(v))
        return action

    def _next_of_batch(self, v: Node, look: Lookahead, actions: ActionSet,
                       rng: np.random.Generator) -> Action | None:
        """The next of `v`'s proposed batch; a new batch of widen_batch when it is spent,
        projected and first-visited in one product each (as the seeds' projection is)."""
        queue = self._pending.get(id(v))
        if not queue:
            batch = self.propose_batch(v, actions, self.settings.widen_batch)
            if not batch:
                self._closed.add(id(v))
                return None
            blocks = look.blocks([self._key(v.key, a) for a in batch], [a.points for a in batch])
            visits = look.steps(v.belief, blocks, rng, extend=v.depth + 1 < self.depth)
            queue = self._pending[id(v)] = list(zip(batch, visits, strict=True))
        action, self._visit = queue.pop(0)
        return action

    def _first_visit(self, v: Node, a: Action, key: tuple, look: Lookahead,
                     rng: np.random.Generator):
        """The batch's first visit of `a` when it has one (widen_batch > 1), else a step."""
        visit, self._visit = self._visit, None
        return visit if visit is not None else super()._first_visit(v, a, key, look, rng)

    def propose(self, v: Node, actions: ActionSet) -> Action | None:
        """The offered action maximising the UCB over `v`'s children, or None: a node whose
        only offer is the turn-back, whose offered grid turns are all tried, or whose best
        `tries` were refused."""
        batch = self.propose_batch(v, actions, 1)
        return batch[0] if batch else None

    def propose_batch(self, v: Node, actions: ActionSet, q: int) -> list[Action]:
        """Up to q offered actions for `v`, by GP-BUCB: the first maximises the UCB over
        `v`'s children (what `propose` returns), each next one the UCB of BelievedUCB,
        half a grid cell clear of the children and of the batch's earlier turns. Fewer
        than q when the node runs out of offered turns as `propose` does."""
        children = v.children
        if any(ch.action.index == -1 for ch in children):
            return []  # cornered: the turn-back is the node's only action
        c = self.settings
        visits = np.array([ch.N for ch in children])
        gp = TurnGP(np.array([ch.action.turn for ch in children]),
                    np.array([ch.R / ch.N for ch in children]), visits, c)
        lo, hi = actions.turn_bounds
        theta = np.linspace(lo, hi, c.grid)
        # Half a grid cell around each child's turn: never propose a turn already tried.
        half = 0.5 * (hi - lo) / (c.grid - 1)
        tried = gp.turns
        allowed = actions.offered_turns(v.pose, theta) & (
            np.min(np.abs(theta[:, None] - tried[None, :]), axis=1) > half)
        batch: list[Action] = []
        acquisition = gp
        while len(batch) < q:
            action = self._best_offered(acquisition, theta, allowed, tried, half, actions,
                                        v.pose)
            if action is None:
                break
            batch.append(action)
            if len(batch) < q:
                tried = np.append(tried, action.turn)
                allowed &= np.abs(theta - action.turn) > half
                acquisition = BelievedUCB(gp, [a.turn for a in batch], c, visits)
        return batch

    def _best_offered(self, acquisition, theta: np.ndarray, allowed: np.ndarray,
                      tried: np.ndarray, half: float, actions: ActionSet,
                      pose) -> Action | None:
        """The acquisition's best offered turn more than `half` from every `tried` one;
        grid points whose splines are refused are struck from `allowed` (None after
        `tries` refusals or when nothing is allowed)."""
        c = self.settings
        for _ in range(c.tries):
            turn, i = maximise_ucb(acquisition, c.beta, theta, allowed)
            if math.isnan(turn):
                return None
            # The grid's own turn is offered (the mask is the bounds rule); the refined
            # one is checked, and the grid's stands in when it is refused or too close.
            for t in dict.fromkeys((turn, float(theta[i]))):
                if np.min(np.abs(tried - t)) > half:
                    action = actions.action_at(pose, t)
                    if actions.offers(action):
                        return action
            allowed[i] = False
        return None
