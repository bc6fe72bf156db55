"""The paper's four claims, each a paired test over trials that share their start poses
(section "Simulated experiments"; README, "The paper's claims"):

  a  BO-POMDP collects more reward than myopic (Figure accRewExp);
  b  myopic and BO-POMDP collect more reward, and map better (RMSE and WRMSE), than SBO
     ("both of our methods myopic and BO-POMDP greatly outperformed SBO");
  c  Table I's ordering on RMSE and WRMSE: random > SBO > myopic >= BO-POMDP;
  d  Figure compTraj: more of the myopic planner's readings lie in the terrain's
     high-gradient band than of the myopic explorer's (flight.experiments.trial.in_band).

Each comparison is a two-sided Wilcoxon signed-rank test on the per-trial differences. A
strict ordering holds when the mean difference has the claimed sign and p < ALPHA; the
">=" of claim c holds unless BO-POMDP is worse than myopic with p < ALPHA. A claim whose
planners an experiment did not run is left out.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

ALPHA = 0.01


def paired_test(ours: Sequence[float], theirs: Sequence[float],
                higher_is_better: bool) -> dict[str, Any]:
    """Is `ours` better than `theirs`, trial by trial? diff = ours - theirs: {"mean_diff",
    "ci95", "p" (Wilcoxon, two-sided), "n", "holds"}."""
    from scipy import stats

    d = np.asarray(ours, float) - np.asarray(theirs, float)
    n = len(d)
    mean = float(np.mean(d)) if n else float("nan")
    if n >= 2:
        half = float(stats.t.ppf(0.975, n - 1) * np.std(d, ddof=1) / np.sqrt(n))
        p = float(stats.wilcoxon(d).pvalue) if np.any(d != 0) else 1.0
    else:
        half, p = float("nan"), 1.0
    right_way = mean > 0 if higher_is_better else mean < 0
    return {"mean_diff": mean, "ci95": [mean - half, mean + half], "p": p, "n": n,
            "holds": bool(right_way and p < ALPHA)}


def not_worse(ours: Sequence[float], theirs: Sequence[float],
              higher_is_better: bool) -> dict[str, Any]:
    """ours >= theirs: holds unless ours is worse with p < ALPHA."""
    t = paired_test(ours, theirs, higher_is_better)
    wrong_way = t["mean_diff"] < 0 if higher_is_better else t["mean_diff"] > 0
    t["holds"] = not (wrong_way and t["p"] < ALPHA)
    return t


def _claim(tests: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """A claim: whether all its tests hold, the largest p, and the tests (name first)."""
    return {"holds": all(t["holds"] for t in tests.values()),
            "p_max": max(t["p"] for t in tests.values()),
            "tests": [{"test": name, **t} for name, t in tests.items()]}


def evaluate_claims(results: Sequence) -> dict[str, Any]:
    """Claims a-d from an experiment's TrialResults (the trials every planner involved
    finished)."""
    by: dict[str, dict[int, Any]] = {}
    for r in results:
        by.setdefault(r.planner, {})[r.trial] = r

    def values(planners: tuple[str, ...], get) -> list[list[float]] | None:
        if not all(p in by for p in planners):
            return None
        trials = sorted(set.intersection(*(set(by[p]) for p in planners)))
        return [[get(by[p][t]) for t in trials] for p in planners]

    def reward(r) -> float:
        return r.final_reward

    def metric(name):
        return lambda r: r.metrics[name]

    out: dict[str, Any] = {}
    v = values(("bopomdp", "myopic"), reward)
    if v is not None:
        out["a"] = _claim({"bopomdp > myopic, reward": paired_test(v[0], v[1], True)})
    if values(("myopic", "bopomdp", "sbo"), reward) is not None:
        tests = {}
        for ours in ("myopic", "bopomdp"):
            r = values((ours, "sbo"), reward)
            tests[f"{ours} > sbo, reward"] = paired_test(r[0], r[1], True)
            for m in ("rmse", "wrmse"):
                e = values((ours, "sbo"), metric(m))
                tests[f"{ours} < sbo, {m}"] = paired_test(e[0], e[1], False)
        out["b"] = _claim(tests)
    if values(("random", "sbo", "myopic", "bopomdp"), reward) is not None:
        tests = {}
        for m in ("rmse", "wrmse"):
            e = values(("random", "sbo", "myopic", "bopomdp"), metric(m))
            tests[f"sbo < random, {m}"] = paired_test(e[1], e[0], False)
            tests[f"myopic < sbo, {m}"] = paired_test(e[2], e[1], False)
            tests[f"bopomdp <= myopic, {m}"] = not_worse(e[3], e[2], False)
        out["c"] = _claim(tests)
    v = values(("myopic", "explorer"), lambda r: r.band_fraction)
    if v is not None and None not in v[0] + v[1]:
        out["d"] = _claim({"myopic > explorer, band fraction": paired_test(v[0], v[1], True)})
    return out


def rmse_ratio(results: Sequence, numerator: str = "random",
               denominator: str = "bopomdp") -> float | None:
    """Mean RMSE of one planner over another's (Table I: random's is 3.6x BO-POMDP's)."""
    a = [r.metrics["rmse"] for r in results if r.planner == numerator]
    b = [r.metrics["rmse"] for r in results if r.planner == denominator]
    return float(np.mean(a) / np.mean(b)) if a and b else None
