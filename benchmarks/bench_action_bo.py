"""The defaults of the continuous planner's BO proposal (planner/bo_mcts.py ActionBO),
each by a small measurement on the mission-like beliefs of bench_planner.py.

Run: .venv/bin/python benchmarks/bench_action_bo.py
1. Acquisition (length scale, beta): at depth 1 a child's return is its own reward, so the
   root's best child after 300 iterations can be compared with the best offered turn on a
   481-point grid (0.25 degree). Prints the mean regret as a share of the grid optimum's
   gain over the best of the five discrete actions (0: the five, 1: the optimum), over
   poses along paths at n = 50, 200 and 400.
2. Progressive widening (k, alpha): planning time at depth 3, 300 iterations, n = 400,
   as a multiple of the discrete tree's (median over poses, both timed in the same run),
   and the tree's nodes.
3. Equal planning time: bopomdp-continuous at 100, 130 and 160 iterations against
   bopomdp at 300, each pose planned by each in turn, at n = 50, 200 and 400 (the
   experiment's iteration count for the equal-time comparison comes from here); then the
   same at depth 4 (160, 180, 200 against bopomdp depth 4 at 300), and for widening at
   the root alone with k = 1 (depth 3: 50, 60; depth 4: 110, 130).
4. The cost side: the share of the continuous tree's search time spent in the BO
   proposal (the turn GP's fit, the acquisition grid and its bounds check, the proposed
   spline), at the equal-time iteration counts and at 300; and the discrete tree's time
   at 130 iterations as a multiple of its time at 300 (each pose by each in turn).
5. Turns past +-60 degrees (max_turn_deg 90 and 120: seven and nine discrete actions,
   the continuous turn over the same span), depth 4: bopomdp at 80, 100, 120 and 300
   iterations and bopomdp-continuous at 60, 75, 90 and 180 on the wider set, as multiples of
   bopomdp's time at 300 on the five, each pose planned by each in turn (the equal-time
   counts of the wider sets' experiments come from here).
6. The continuous turn over +-90 degrees seeded with the five only (discrete_turn_deg 60,
   max_turn_deg 90), depth 4: bopomdp-continuous at 130, 150, 165 and 180 iterations, and
   at 75 seeded with the seven (section 5's count) for reference, as multiples of
   bopomdp's time at 300 on the five, each pose planned by each in turn (the equal-time
   count of its experiments comes from here).
7. The widening coefficient k on section 6's tree (+-90 seeded with the five), depth 4:
   bopomdp-continuous with k = 1 at 90, 100 and 110 iterations and with k = 2 at 70, 80
   and 90, and k = 0.5 at 150 (section 6's count) for reference, as multiples
   of bopomdp's time at 300 on the five, each pose planned by each in turn, with the
   root's children after the search (the equal-time counts of the k screen come from
   here).
8. Batched widening (widen_batch q: GP-BUCB batches of q turns, their first visits in one
   product) on section 7's tree with k = 2, depth 4: q = 3 and q = 5 at 70, 80, 90 and 100
   iterations, and q = 1 at 70 (section 7's count) and 80 for reference, as multiples of
   bopomdp's time at 300 on the five, each pose planned by each in turn [mean root
   children] (the equal-time count of the batched experiments comes from here). Then
   the lever's ceiling: the share of the search time (k = 2, 70 iterations, n = 200) spent
   proposing widened children and in their first visits (projection and fantasy step),
   for q = 1 and q = 3; the rest is the seeds, the rollouts and the descent.

Run one section alone: bench_action_bo.py 5.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from bench_planner import mission_belief  # noqa: E402

from planner.actions import ActionSet, turns_up_to  # noqa: E402
from planner.bo_mcts import BOMCTS, ActionBO  # noqa: E402
from planner.lookahead import Lookahead  # noqa: E402
from planner.mcts import MCTS  # noqa: E402

POSES = 8


def _poses(actions, poses):
    """Poses with at least two offered actions (a cornered pose has nothing to choose)."""
    return [p for p in poses if len(actions.actions(p)) > 1][-POSES:]


def grid_optimum(look: Lookahead, actions, pose) -> float:
    lo, hi = actions.turn_bounds
    best = -np.inf
    for turn in np.linspace(lo, hi, 481):
        a = actions.action_at(pose, float(turn))
        if actions.offers(a):
            best = max(best, look.step(look.root, look.block(("grid", turn), a.points),
                                       extend=False)[0])
    return best


def acquisition() -> None:
    print("1. acquisition: share of the grid optimum's gain over the five left unrealised")
    cases = []
    for n in (50, 200, 400):
        gp, actions, poses = mission_belief(n, np.random.default_rng(n))
        for pose in _poses(actions, poses):
            look = Lookahead(gp, 5.0)
            five = max(look.step(look.root, look.block((a.turn,), a.points), extend=False)[0]
                       for a in actions.actions(pose))
            cases.append((gp, actions, pose, five, grid_optimum(look, actions, pose)))
    cases = [c for c in cases if c[4] - c[3] > 1e-6]  # the five already optimal: no signal
    print(f"   {len(cases)} poses where the grid beats the five")
    for ell in (0.15, 0.3, 0.6):
        for beta in (0.5, 1.0, 2.0):
            regrets = []
            for gp, actions, pose, five, best in cases:
                search = BOMCTS(1, 300, settings=ActionBO(lengthscale=ell, beta=beta))
                result = search.search(Lookahead(gp, 5.0), pose, actions,
                                       np.random.default_rng(0))
                found = max(c.reward for c in result.children)
                regrets.append((best - found) / (best - five))
            print(f"   lengthscale {ell:4.2f} rad, beta {beta:3.1f}: mean regret "
                  f"{np.mean(regrets):.3f}, worst {np.max(regrets):.3f}")


def widening() -> None:
    print("2. widening at depth 3, 300 iterations, n = 400: time vs the discrete tree")
    gp, actions, poses = mission_belief(400, np.random.default_rng(400))
    poses = _poses(actions, poses)

    def timed(search):
        times, nodes = [], []
        for pose in poses:
            t0 = time.perf_counter()
            r = search.search(Lookahead(gp, 5.0), pose, actions, np.random.default_rng(1))
            times.append(time.perf_counter() - t0)
            nodes.append(r.nodes)
        return float(np.median(times)), float(np.mean(nodes))

    for k, alpha in ((1.0, 0.5), (0.5, 0.5), (1.0, 0.4), (0.5, 0.6)):
        base, base_nodes = timed(MCTS(3, 300))
        t, nodes = timed(BOMCTS(3, 300, settings=ActionBO(widen_k=k, widen_alpha=alpha)))
        print(f"   k {k:3.1f}, alpha {alpha:3.1f}: {t / base:4.2f}x the discrete tree's time, "
              f"{nodes:5.1f} nodes (discrete {base_nodes:5.1f})")


def equal_time() -> None:
    from planner.planners import PlannerConfig, make_planner

    rows = ((3, {}, (100, 130, 160)), (4, {}, (160, 180, 200)),
            (3, {"widen_k": 1.0, "widen_depth": 1}, (50, 60)),
            (4, {"widen_k": 1.0, "widen_depth": 1}, (110, 130)))
    for depth, widening, counts in rows:
        label = "default widening" if not widening else "widening at the root alone, k = 1"
        print(f"3. depth {depth}, {label}: bopomdp-continuous at "
              f"{' / '.join(map(str, counts))} iterations, median time as a multiple of "
              f"bopomdp's at 300")
        for n in (50, 200, 400):
            gp, actions, poses = mission_belief(n, np.random.default_rng(n))
            poses = _poses(actions, poses)
            planners = [make_planner("bopomdp", PlannerConfig(depth=depth, iterations=300),
                                     np.random.default_rng(1), actions)]
            for it in counts:
                p = make_planner("bopomdp-continuous", PlannerConfig(depth=depth, iterations=it),
                                 np.random.default_rng(1), actions)
                p.action_bo = ActionBO(**widening)
                planners.append(p)
            for p in planners:
                p.decide(gp, poses[0])  # warm-up
            t = np.median([[p.decide(gp, q).planning_time_s for p in planners] for q in poses],
                          axis=0)
            print(f"   n = {n}: bopomdp {t[0] * 1e3:.0f} ms; continuous "
                  + " / ".join(f"{x:.2f}x" for x in t[1:] / t[0]))


def proposal_share() -> None:
    print("4. the BO proposal's share of bopomdp-continuous's search time")
    spent: list[float] = []

    class Timed(BOMCTS):
        def propose(self, v, actions):
            t0 = time.perf_counter()
            try:
                return super().propose(v, actions)
            finally:
                spent.append(time.perf_counter() - t0)

    for depth, it in ((3, 130), (3, 300), (4, 180)):
        for n in (50, 200, 400):
            gp, actions, poses = mission_belief(n, np.random.default_rng(n))
            poses = _poses(actions, poses)
            actions.offered_turns(poses[0], np.linspace(*actions.turn_bounds,
                                                        ActionBO().grid))  # warm-up
            spent.clear()
            total = 0.0
            for pose in poses:
                t0 = time.perf_counter()
                Timed(depth, it).search(Lookahead(gp, 5.0), pose, actions,
                                        np.random.default_rng(1))
                total += time.perf_counter() - t0
            print(f"   depth {depth}, {it} iterations, n = {n}: {len(spent) / len(poses):4.1f} "
                  f"proposals a search, {100 * sum(spent) / total:4.1f} % of its time")
    for n in (50, 200, 400):
        gp, actions, poses = mission_belief(n, np.random.default_rng(n))
        times = [[], []]
        for pose in _poses(actions, poses):
            for i, it in enumerate((300, 130)):
                t0 = time.perf_counter()
                MCTS(3, it).search(Lookahead(gp, 5.0), pose, actions, np.random.default_rng(1))
                times[i].append(time.perf_counter() - t0)
        print(f"   discrete tree at depth 3, n = {n}: 130 iterations take "
              f"{np.median(times[1]) / np.median(times[0]):.2f}x the time of 300")


def _spanning_90(five: ActionSet) -> ActionSet:
    """The five offered, the continuous turn spanning +-90 degrees (sections 6 and 7)."""
    widest = float(np.radians(90.0))
    return ActionSet(turns=five.turns, bounds=five.bounds, margin=five.margin,
                     turn_span=(-widest, widest))


def _decide_all(gp, poses, planners) -> list[list]:
    """Each pose planned by each planner in turn (after one warm-up decision each), so the
    machine's load falls on all alike: decisions[pose][planner]."""
    for p in planners:
        p.decide(gp, poses[0])
    return [[p.decide(gp, q) for p in planners] for q in poses]


def _median_times(decisions: list[list]) -> np.ndarray:
    """Each planner's median planning time (s) over the poses of _decide_all."""
    return np.median([[d.planning_time_s for d in row] for row in decisions], axis=0)


def _depth4_times(gp, poses, runs) -> np.ndarray:
    """The median planning time (s) of each (planner name, iterations, action set) of
    `runs` at depth 4, each planner seeded alike (sections 5 and 6)."""
    from planner.planners import PlannerConfig, make_planner

    planners = [make_planner(name, PlannerConfig(depth=4, iterations=it),
                             np.random.default_rng(1), actions) for name, it, actions in runs]
    return _median_times(_decide_all(gp, poses, planners))


def wider_turns() -> None:

    discrete, continuous = (80, 100, 120, 300), (60, 75, 90, 180)
    for degrees in (90, 120):
        print(f"5. depth 4, max_turn_deg {degrees}: bopomdp at {' / '.join(map(str, discrete))}"
              f" and bopomdp-continuous at {' / '.join(map(str, continuous))} iterations on "
              f"the wider set, median time as a multiple of bopomdp's at 300 on the five")
        for n in (50, 200, 400):
            gp, five, poses = mission_belief(n, np.random.default_rng(n))
            wide = ActionSet(turns=turns_up_to(degrees), bounds=five.bounds, margin=five.margin)
            poses = _poses(five, poses)
            runs = ([("bopomdp", 300, five)] + [("bopomdp", it, wide) for it in discrete]
                    + [("bopomdp-continuous", it, wide) for it in continuous])
            t = _depth4_times(gp, poses, runs)
            r = t[1:] / t[0]
            print(f"   n = {n}: bopomdp on the five {t[0] * 1e3:.0f} ms; on the wider set "
                  + " / ".join(f"{x:.2f}x" for x in r[:len(discrete)]) + "; continuous "
                  + " / ".join(f"{x:.2f}x" for x in r[len(discrete):]))


def seeded_with_five() -> None:

    counts = (130, 150, 165, 180)
    print(f"6. depth 4, the continuous turn over +-90 degrees seeded with the five: "
          f"bopomdp-continuous at {' / '.join(map(str, counts))} iterations (and at 75 "
          f"seeded with the seven), median time as a multiple of bopomdp's at 300 on the five")
    for n in (50, 200, 400):
        gp, five, poses = mission_belief(n, np.random.default_rng(n))
        seeded = _spanning_90(five)
        seven = ActionSet(turns=turns_up_to(90.0), bounds=five.bounds, margin=five.margin)
        poses = _poses(five, poses)
        runs = ([("bopomdp", 300, five)] + [("bopomdp-continuous", it, seeded) for it in counts]
                + [("bopomdp-continuous", 75, seven)])
        t = _depth4_times(gp, poses, runs)
        r = t[1:] / t[0]
        print(f"   n = {n}: bopomdp on the five {t[0] * 1e3:.0f} ms; seeded with the five "
              + " / ".join(f"{x:.2f}x" for x in r[:-1]) + f"; seeded with the seven "
              f"{r[-1]:.2f}x")


def _equal_time_rows(runs: list, config_of, label) -> None:
    """Sections 7 and 8: for each belief size, bopomdp at 300 iterations on the five, then
    bopomdp-continuous at depth 4 over +-90 seeded with the five with config_of(run) for
    each run; prints each one's median time as a multiple of the five's [mean root
    children], labelled label(run)."""
    from planner.planners import PlannerConfig, make_planner

    for n in (50, 200, 400):
        gp, five, poses = mission_belief(n, np.random.default_rng(n))
        seeded = _spanning_90(five)
        poses = _poses(five, poses)
        planners = [make_planner("bopomdp", PlannerConfig(depth=4, iterations=300),
                                 np.random.default_rng(1), five)]
        planners += [make_planner("bopomdp-continuous", config_of(run),
                                  np.random.default_rng(1), seeded) for run in runs]
        decisions = _decide_all(gp, poses, planners)
        t = _median_times(decisions)
        children = np.mean([[len(d.candidates) for d in row] for row in decisions], axis=0)
        r = t[1:] / t[0]
        print(f"   n = {n}: bopomdp on the five {t[0] * 1e3:.0f} ms; "
              + "; ".join(f"{label(run)}: {x:.2f}x [{c:.1f}]"
                          for run, x, c in zip(runs, r, children[1:], strict=True)))


def widening_coefficient() -> None:
    from planner.planners import PlannerConfig

    counts = {1.0: (90, 100, 110), 2.0: (70, 80, 90)}
    print("7. depth 4, +-90 seeded with the five, widening k: bopomdp-continuous with "
          + "; ".join(f"k = {k:g} at {' / '.join(map(str, c))}" for k, c in counts.items())
          + " iterations (and k = 0.5 at 150), median time as a multiple of bopomdp's at "
          "300 on the five [mean root children]")
    runs = [(0.5, 150)] + [(k, it) for k, c in counts.items() for it in c]
    _equal_time_rows(runs, lambda run: PlannerConfig(depth=4, iterations=run[1],
                                                     widen_k=run[0]),
                     lambda run: f"k {run[0]:g} at {run[1]}")


def batched_widening() -> None:
    from planner.planners import PlannerConfig

    counts = (70, 80, 90, 100)
    runs = [(1, 70), (1, 80)] + [(q, it) for q in (3, 5) for it in counts]
    print("8. depth 4, +-90 seeded with the five, k = 2, batched widening: bopomdp-continuous "
          f"with q = 3 and q = 5 at {' / '.join(map(str, counts))} iterations (and q = 1 at "
          "70 and 80), median time as a multiple of bopomdp's at 300 on the five [mean root "
          "children]")
    _equal_time_rows(runs, lambda run: PlannerConfig(depth=4, iterations=run[1], widen_k=2.0,
                                                     widen_batch=run[0]),
                     lambda run: f"q {run[0]} at {run[1]}")
    _widening_share()


def _widening_share() -> None:
    """Section 8's second part: the share of the search spent on the widened children."""
    from planner.actions import CONTINUOUS

    spent = [0.0]

    class Timed(BOMCTS):
        def _untried_action(self, v, look, actions, rng):
            seeds = len(v.untried or ())
            t0 = time.perf_counter()
            try:
                return super()._untried_action(v, look, actions, rng)
            finally:
                if not seeds:  # a widening: the proposal (and, batched, its first visits)
                    spent[0] += time.perf_counter() - t0

        def _first_visit(self, v, a, key, look, rng):
            t0 = time.perf_counter()
            try:
                return super()._first_visit(v, a, key, look, rng)
            finally:
                if a.index == CONTINUOUS:
                    spent[0] += time.perf_counter() - t0

    gp, five, poses = mission_belief(200, np.random.default_rng(200))
    seeded = _spanning_90(five)
    poses = _poses(five, poses)
    for q in (1, 3):
        spent[0], total = 0.0, 0.0
        for pose in poses:
            t0 = time.perf_counter()
            Timed(4, 70, settings=ActionBO(widen_k=2.0, widen_batch=q)).search(
                Lookahead(gp, 5.0), pose, seeded, np.random.default_rng(1))
            total += time.perf_counter() - t0
        print(f"   q = {q}, 70 iterations, n = 200: widened children's proposals and first "
              f"visits {100 * spent[0] / total:4.1f} % of the search time")


SECTIONS = {"1": acquisition, "2": widening, "3": equal_time, "4": proposal_share,
            "5": wider_turns, "6": seeded_with_five, "7": widening_coefficient,
            "8": batched_widening}

if __name__ == "__main__":
    for key in sys.argv[1:] or SECTIONS:
        SECTIONS[key]()
