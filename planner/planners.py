"""The planners the paper compares, behind one interface `plan(belief, pose) -> Action`.

random    uniform over the offered actions (the paper's baseline)
explorer  the myopic explorer: the action with the most belief uncertainty (Figure compTraj)
myopic    Eq. myopic_continuous_planning: exhaustive over the actions, Eq. traj_val_belief
sbo       Marchant et al. 2014: tree search with the UCB reward mu + kappa sigma
bopomdp   Algorithm MCTS with Eq. traj_val_belief
exhaustive every action sequence to `depth` (the exact answer MCTS approximates)
bopomdp-continuous, sbo-continuous, myopic-continuous  the same over the continuous turn
          (planner/bo_mcts.py; ActionSet.action_at)
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass

import numpy as np

from planner import numerics
from planner.actions import Action, ActionSet, Pose
from planner.bo_mcts import BOMCTS, ActionBO
from planner.gp import GaussianProcess
from planner.local import local_belief
from planner.lookahead import FANTASIES, Lookahead
from planner.mcts import CHOICES, MCTS, exhaustive_values
from planner.reward import REWARD_UNITS, SIGMA_READINGS


@dataclass(frozen=True)
class PlannerConfig:
    """Settings shared by the planners (each uses the ones it needs).

    kappa: exploration-exploitation weight of the rewards (the paper: 5 simulated, 10 Gazebo).
    depth, iterations: the tree search's look-ahead (actions) and budget (MCTS iterations).
    sigma: "std" or "var", the reading of the paper's sigma (planner/reward.py).
    fantasy: "mean" or "sample", the observations assumed inside the tree.
    discount: gamma per action. kappa_mc: UCT exploration weight (planner/mcts.py).
    choose: how MCTS picks its answer: "reward", "mean" or "visits".
    units: the rewards' units, "paper" or "kernel" (planner/reward.py).
    local_tol: plan on the exact local posterior (planner/local.py: only the observations
        within the tree's reach plus the kernel's screening radius at this tolerance), or
        None to plan on the whole belief.
    widen_k: the continuous trees' progressive-widening coefficient (ActionBO.widen_k).
    widen_batch: the children a continuous tree's widening proposes at once
        (ActionBO.widen_batch).
    """

    kappa: float = 5.0
    depth: int = 3
    iterations: int = 300
    sigma: str = "std"
    fantasy: str = "mean"
    discount: float = 1.0
    kappa_mc: float = 1 / np.sqrt(2)
    choose: str = "reward"
    units: str = "paper"
    local_tol: float | None = None
    widen_k: float = ActionBO.widen_k
    widen_batch: int = ActionBO.widen_batch

    def __post_init__(self) -> None:
        if not (np.isfinite(self.kappa) and self.kappa >= 0):
            raise ValueError(f"kappa must be finite and >= 0, got {self.kappa}")
        if self.sigma not in SIGMA_READINGS:
            raise ValueError(f"sigma must be 'std' or 'var', got {self.sigma!r}")
        if self.fantasy not in FANTASIES:
            raise ValueError(f"fantasy must be 'mean' or 'sample', got {self.fantasy!r}")
        if self.choose not in CHOICES:
            raise ValueError(f"choose must be one of {', '.join(CHOICES)}, got {self.choose!r}")
        if self.units not in REWARD_UNITS:
            raise ValueError(f"units must be one of {', '.join(REWARD_UNITS)}, got "
                             f"{self.units!r}")
        if self.local_tol is not None and not 0 < self.local_tol < 1:
            raise ValueError(f"local_tol must be in (0, 1) or None, got {self.local_tol}")
        MCTS(self.depth, self.iterations, self.kappa_mc, self.discount, self.choose)  # validates
        ActionBO(widen_k=self.widen_k, widen_batch=self.widen_batch)  # validates

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class Decision:
    """One planning step: the chosen action, every candidate first action with its value
    (the planner's own score: reward, accumulated tree reward, or 0 for random), and the
    planning wall time in seconds."""

    action: Action
    candidates: tuple[Action, ...]
    values: tuple[float, ...]
    planning_time_s: float


class _Base:
    name = "base"

    def __init__(self, config: PlannerConfig, rng: np.random.Generator,
                 actions: ActionSet | None = None) -> None:
        numerics.load()  # now, not in the first decision's planning time
        self.config = config
        self.rng = rng
        self.actions = actions or ActionSet()

    def plan(self, belief: GaussianProcess, pose: Pose,
             actions: ActionSet | None = None) -> Action:
        return self.decide(belief, pose, actions).action

    def decide(self, belief: GaussianProcess, pose: Pose,
               actions: ActionSet | None = None) -> Decision:
        t0 = time.perf_counter()
        candidates, values, index = self._choose(belief, pose, actions or self.actions)
        return Decision(candidates[index], tuple(candidates), tuple(values),
                        time.perf_counter() - t0)

    def _choose(self, belief, pose, actions) -> tuple[list[Action], list[float], int]:
        raise NotImplementedError

    def _root(self, belief, pose: Pose, actions: ActionSet, depth: int):
        """The belief the step plans on: with local_tol, the exact local posterior of the
        observations that can matter within `depth` actions of the pose."""
        tol = self.config.local_tol
        if tol is None or not isinstance(belief, GaussianProcess):
            return belief
        return local_belief(belief, pose.xy, depth * actions.length, tol)


class RandomPlanner(_Base):
    name = "random"

    def _choose(self, belief, pose, actions):
        offered = actions.actions(pose)
        return offered, [0.0] * len(offered), int(self.rng.integers(len(offered)))


class MyopicPlanner(_Base):
    """Eq. myopic_continuous_planning: r* = argmax over the actions of r(Theta, p, b(f))."""

    name = "myopic"
    kind = "bopomdp"

    def _choose(self, belief, pose, actions):
        _, offered, values = self._score_offered(belief, pose, actions, lambda a: a.index)
        return offered, values, int(np.argmax(values))

    def _score_offered(self, belief, pose, actions, key):
        """(the one-step Lookahead, the offered actions, Eq. traj_val_belief of each); `key`
        names an action's block in the Lookahead's cache."""
        look = Lookahead(self._root(belief, pose, actions, 1), self.config.kappa, self.kind,
                         self.config.sigma, "mean", self.config.units)
        offered = actions.actions(pose)
        blocks = look.blocks([(key(a),) for a in offered], [a.points for a in offered])
        return look, offered, [look.step(look.root, b, extend=False)[0] for b in blocks]


class ExplorerPlanner(MyopicPlanner):
    """The myopic explorer: favours the action that sees the most uncertainty."""

    name = "explorer"
    kind = "explorer"


class TreePlanner(_Base):
    """Algorithm MCTS with Eq. traj_val_belief (BO-POMDP)."""

    name = "bopomdp"
    kind = "bopomdp"
    tree_search = MCTS  # the tree search over the action set (BOMCTS widens it by BO)

    def _choose(self, belief, pose, actions):
        c = self.config
        look = Lookahead(self._root(belief, pose, actions, c.depth), c.kappa, self.kind,
                         c.sigma, c.fantasy, c.units)
        result = self._tree(c).search(look, pose, actions, self.rng)
        children = list(result.children)
        index = next(i for i, ch in enumerate(children) if ch.action is result.action)
        return [ch.action for ch in children], [ch.R for ch in children], index

    def _tree(self, c: PlannerConfig) -> MCTS:
        return self.tree_search(c.depth, c.iterations, c.kappa_mc, c.discount, c.choose)


class SBOPlanner(TreePlanner):
    """Sequential BO (Marchant et al. 2014): the same tree, UCB reward mu + kappa sigma."""

    name = "sbo"
    kind = "ucb"


class ContinuousTreePlanner(TreePlanner):
    """BO-POMDP over the continuous turn: MCTS whose nodes widen by BO (planner/bo_mcts.py)."""

    name = "bopomdp-continuous"
    tree_search = BOMCTS
    # The proposal's settings; None: ActionBO's defaults with the config's widen_k and
    # widen_batch.
    action_bo: ActionBO | None = None

    def _tree(self, c: PlannerConfig) -> MCTS:
        settings = self.action_bo if self.action_bo is not None else ActionBO(
            widen_k=c.widen_k, widen_batch=c.widen_batch)
        return self.tree_search(c.depth, c.iterations, c.kappa_mc, c.discount, c.choose,
                                settings=settings)


class ContinuousSBOPlanner(ContinuousTreePlanner):
    """SBO's tree (UCB reward mu + kappa sigma) over the continuous turn."""

    name = "sbo-continuous"
    kind = "ucb"


class ContinuousMyopicPlanner(MyopicPlanner):
    """Eq. myopic_continuous_planning over the continuous turn: Eq. traj_val_belief of the
    offered discrete actions, then a bounded Brent search over the turn between the best
    one's neighbours (the reward is multimodal in the turn; the five seeds bracket its
    best mode). A turn whose spline the bounds refuse scores -inf."""

    name = "myopic-continuous"

    def _choose(self, belief, pose, actions):
        look, offered, values = self._score_offered(belief, pose, actions, lambda a: a.turn)
        best = int(np.argmax(values))
        if offered[best].index == -1:  # cornered: the turn-back is the only action
            return offered, values, best
        lo, hi = actions.turn_bounds
        turns = sorted(actions.turns)
        i = turns.index(offered[best].turn)
        # Between the best one's neighbours; past the widest seed, out to the span's end.
        cell = (turns[i - 1] if i > 0 else lo, turns[i + 1] if i + 1 < len(turns) else hi)
        found: dict[float, Action] = {}

        def negative_reward(turn: float) -> float:
            a = actions.action_at(pose, float(np.clip(turn, lo, hi)))
            if not actions.offers(a):
                return math.inf
            found[a.turn] = a
            return -look.step(look.root, look.block((a.turn,), a.points), extend=False)[0]

        import scipy.optimize  # lazy: a 0.2 s import that `bopomdp --help` skips

        # A refused turn scores inf; Brent's parabola through it is NaN, on which it takes a
        # golden-section step instead: what we want, so numpy's warning is not the user's.
        with np.errstate(invalid="ignore"):
            res = scipy.optimize.minimize_scalar(negative_reward, bounds=cell,
                                                 method="bounded", options={"xatol": 1e-4})
        if math.isfinite(res.fun) and -res.fun > values[best]:
            a = found[float(np.clip(res.x, lo, hi))]
            offered, values, best = offered + [a], values + [-float(res.fun)], len(offered)
        return offered, values, best


class ExhaustivePlanner(_Base):
    """Every sequence of `depth` actions under the fantasy belief; the first action of the
    best one. 5^depth sequences: the oracle for MCTS on small trees."""

    name = "exhaustive"

    def _choose(self, belief, pose, actions):
        c = self.config
        look = Lookahead(self._root(belief, pose, actions, c.depth), c.kappa, "bopomdp",
                         c.sigma, c.fantasy, c.units)
        pairs = exhaustive_values(look, pose, actions, c.depth, c.discount, self.rng)
        values = [v for _, v in pairs]
        return [a for a, _ in pairs], values, int(np.argmax(values))


PLANNERS: dict[str, type[_Base]] = {
    "random": RandomPlanner,
    "explorer": ExplorerPlanner,
    "myopic": MyopicPlanner,
    "sbo": SBOPlanner,
    "bopomdp": TreePlanner,
    "exhaustive": ExhaustivePlanner,
    # Added after the paper's: mission streams are seeded by a planner's position here.
    "bopomdp-continuous": ContinuousTreePlanner,
    "myopic-continuous": ContinuousMyopicPlanner,
    "sbo-continuous": ContinuousSBOPlanner,
}


def make_planner(name: str, config: PlannerConfig | None = None,
                 rng: np.random.Generator | None = None,
                 actions: ActionSet | None = None) -> _Base:
    """A planner by name; ValueError naming the choices if the name is unknown."""
    try:
        cls = PLANNERS[name]
    except KeyError:
        raise ValueError(f"unknown planner {name!r}: use one of {', '.join(PLANNERS)}") from None
    if rng is None:
        raise ValueError("a planner needs a seeded numpy Generator")
    return cls(config if config is not None else PlannerConfig(), rng, actions)
