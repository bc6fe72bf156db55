"""Algorithm MCTS of the paper: Monte-Carlo tree search over spline actions, with the
belief of each node updated by fantasies (planner/lookahead.py), never refitted.

Line numbers below are those of Algorithm MCTS in the paper.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from planner.actions import Action, ActionSet, Pose
from planner.lookahead import Lookahead, PathBelief

CHOICES = ("reward", "mean", "visits")


@dataclass(eq=False)
class Node:
    """A fictive state {b_i(f), p_i} (section "Solving continuous non-myopic planning").

    key: the action indices from the root, which name the node's trajectory blocks.
    reward: the reward of the action that led here. R, N: accumulated return and visits.
    """

    key: tuple[int, ...]
    pose: Pose
    depth: int
    belief: PathBelief | None
    action: Action | None = None
    reward: float = 0.0
    R: float = 0.0
    N: int = 0
    children: list[Node] = field(default_factory=list)
    untried: list[Action] | None = None

    @property
    def mean(self) -> float:
        return self.R / self.N if self.N else 0.0


@dataclass(frozen=True)
class SearchResult:
    """The chosen first action, the first-level children the choice was made among (their
    action, accumulated reward R, visits N) and the tree size."""

    action: Action
    children: tuple[Node, ...]
    nodes: int


class MCTS:
    """Algorithm MCTS with UCT (BestChild) and random rollouts.

    depth: depth_max, the look-ahead in actions. iterations: the compute budget.
    kappa_mc: the UCT exploration weight. The paper gives no value; its rewards are sums of
        gradients and uncertainties with no fixed scale, so BestChild divides R_i / N_i by
        the largest |R_j / N_j| among the siblings and kappa_mc is scale-free (1/sqrt 2 is
        Kocsis and Szepesvari's constant for returns in [0, 1]).
    discount: gamma of Eq. policy applied per action along a path.
    choose: the answer, "reward" (the paper: largest accumulated reward), "mean" (largest
        R_i / N_i) or "visits" (most visited).
    """

    def __init__(self, depth: int = 3, iterations: int = 300, kappa_mc: float = 1 / math.sqrt(2),
                 discount: float = 1.0, choose: str = "reward") -> None:
        if int(depth) != depth or depth < 1:
            raise ValueError(f"tree depth must be a positive integer, got {depth}")
        if int(iterations) != iterations or iterations < 1:
            raise ValueError(f"MCTS iterations must be a positive integer, got {iterations}")
        if not (kappa_mc >= 0 and np.isfinite(kappa_mc)):
            raise ValueError(f"kappa_mc must be >= 0, got {kappa_mc}")
        if not 0 < discount <= 1:
            raise ValueError(f"discount must be in (0, 1], got {discount}")
        if choose not in CHOICES:
            raise ValueError(f"choose must be one of {', '.join(CHOICES)}, got {choose!r}")
        self.depth, self.iterations = int(depth), int(iterations)
        self.kappa_mc, self.discount, self.choose = float(kappa_mc), float(discount), choose

    def search(self, look: Lookahead, pose: Pose, actions: ActionSet,
               rng: np.random.Generator) -> SearchResult:
        root = Node((), pose, 0, look.root)  # line 2
        self._count = 1
        self._offered: dict[tuple[int, ...], list[Action]] = {}
        for _ in range(self.iterations):  # line 3
            path = self._tree_policy(root, look, actions, rng)  # line 4
            leaf = path[-1]
            rollout = self._rollout(leaf, look, actions, rng)  # lines 5-6
            self._backup(path, rollout)  # lines 7-8
        best = self._final(root)  # line 10
        return SearchResult(best.action, tuple(root.children), self._count)

    # --- lines 13-25 -------------------------------------------------------------------
    def _tree_policy(self, root: Node, look: Lookahead, actions: ActionSet,
                     rng: np.random.Generator) -> list[Node]:
        v = root
        path = [root]
        while v.depth < self.depth:  # line 15
            if v.untried is None:
                v.untried = list(self._actions_at(v.key, v.pose, actions))
                # All children of a node will be tried: project them in one product.
                look.blocks([self._key(v.key, a) for a in v.untried],
                            [a.points for a in v.untried])
            a = self._untried_action(v, look, actions, rng)  # lines 16-17
            if a is not None:
                key = self._key(v.key, a)
                r, belief = self._first_visit(v, a, key, look, rng)  # lines 18-19
                child = Node(key, a.end, v.depth + 1, belief, a, r)
                v.children.append(child)
                self._count += 1
                path.append(child)
                return path  # line 20
            v = self._best_child(v)  # line 22
            path.append(v)
        return path

    def _untried_action(self, v: Node, look: Lookahead, actions: ActionSet,
                        rng: np.random.Generator) -> Action | None:
        """Lines 16-17: a random untried action of `v`, or None when all were tried."""
        if v.untried:
            return v.untried.pop(int(rng.integers(len(v.untried))))
        return None

    def _first_visit(self, v: Node, a: Action, key: tuple, look: Lookahead,
                     rng: np.random.Generator) -> tuple[float, PathBelief | None]:
        """Lines 18-19: the reward of `a` from `v` and the child's fantasy belief (None at
        the last level, which nothing conditions on)."""
        return look.step(v.belief, look.block(key, a.points), rng,
                         extend=v.depth + 1 < self.depth)

    @staticmethod
    def _key(key: tuple, action: Action) -> tuple:
        """The name of the node (and trajectory block) `action` leads to from `key`."""
        return key + (action.index,)

    def _actions_at(self, key: tuple[int, ...], pose: Pose,
                    actions: ActionSet) -> list[Action]:
        """The actions offered at the node named `key` (computed once per search)."""
        offered = self._offered.get(key)
        if offered is None:
            offered = self._offered[key] = actions.actions(pose)
        return offered

    def _best_child(self, parent: Node) -> Node:
        """Lines 27-35: g(i) = R_i / N_i + kappa_MC sqrt(2 ln N_p / N_i), the first term
        scaled by the siblings' largest |R_j / N_j| (see the class docstring). Plain floats:
        at most five children, where numpy's per-call cost would dominate."""
        children = parent.children
        means = [c.R / c.N for c in children]
        scale = max(abs(m) for m in means) or 1.0
        two_log_n = 2.0 * math.log(parent.N)
        best, best_g = children[0], -math.inf
        for c, m in zip(children, means, strict=True):
            g = m / scale + self.kappa_mc * math.sqrt(two_log_n / c.N)
            if g > best_g:
                best, best_g = c, g
        return best

    # --- lines 5-8 ---------------------------------------------------------------------
    def _rollout(self, leaf: Node, look: Lookahead, actions: ActionSet,
                 rng: np.random.Generator) -> float:
        """depth_max - Depth(v_l) random actions from the leaf, their rewards under the
        fantasy belief, discounted from the leaf's child onwards."""
        total, weight = 0.0, 1.0
        belief, pose, key = leaf.belief, leaf.pose, leaf.key
        for d in range(leaf.depth, self.depth):
            offered = self._actions_at(key, pose, actions)
            a = offered[int(rng.integers(len(offered)))]
            key = self._key(key, a)
            last = d + 1 == self.depth
            r, belief = look.step(belief, look.block(key, a.points), rng, extend=not last)
            total += weight * r
            weight *= self.discount
            pose = a.end
        return total

    def _backup(self, path: list[Node], rollout: float) -> None:
        """Each node on the path accumulates the discounted return from its own action on."""
        g = rollout
        for node in reversed(path[1:]):
            g = node.reward + self.discount * g
            node.R += g
            node.N += 1
        path[0].N += 1

    def _final(self, root: Node) -> Node:
        if self.choose == "reward":
            return max(root.children, key=lambda c: c.R)
        if self.choose == "mean":
            return max(root.children, key=lambda c: c.mean)
        return max(root.children, key=lambda c: c.N)


def exhaustive_values(look: Lookahead, pose: Pose, actions: ActionSet, depth: int,
                      discount: float = 1.0, rng: np.random.Generator | None = None,
                      ) -> list[tuple[Action, float]]:
    """Every first action with the best discounted return of any action sequence of length
    `depth` that starts with it: the exact answer MCTS approximates (for tests and small
    trees; 5^depth sequences)."""

    def best(belief: PathBelief, p: Pose, key: tuple[int, ...], d: int) -> float:
        if d == depth:
            return 0.0
        values = []
        for a in actions.actions(p):
            k = key + (a.index,)
            r, b = look.step(belief, look.block(k, a.points), rng, extend=d + 1 < depth)
            values.append(r + discount * best(b, a.end, k, d + 1))
        return max(values)

    out = []
    for a in actions.actions(pose):
        r, b = look.step(look.root, look.block((a.index,), a.points), rng, extend=depth > 1)
        out.append((a, r + discount * best(b, a.end, (a.index,), 1)))
    return out
