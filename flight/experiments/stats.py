"""The statistics of an experiment: per planner means with Student-t 95 % intervals, the
paired comparisons of BO-POMDP with each other planner over the same start poses, and the
summary.json document they make (its keys are in docs/formats.md)."""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from typing import Any

import numpy as np

from flight.experiments.claims import evaluate_claims, rmse_ratio
from flight.experiments.config import ExperimentConfig
from flight.experiments.trial import TrialResult, build_terrain, pit_centres, pit_radius
from flight.mission.defence import REASONS
from flight.output.durable import jsonable

METRICS = ("rmse", "wrmse", "mnll")


def mean_ci95(values: Sequence[float]) -> dict[str, Any]:
    """{"mean": m, "ci95": [lo, hi]}: Student-t 95 % interval of the mean (None if n < 2)."""
    from scipy import stats

    x = np.asarray(values, dtype=float)
    m = float(np.mean(x))
    if len(x) < 2:
        return {"mean": m, "ci95": [None, None]}
    half = float(stats.t.ppf(0.975, len(x) - 1) * np.std(x, ddof=1) / np.sqrt(len(x)))
    return {"mean": m, "ci95": [m - half, m + half]}


def paired_comparison(a: Sequence[TrialResult], b: Sequence[TrialResult]) -> dict[str, Any]:
    """a minus b over the same trials (same start poses): final accumulated reward, RMSE,
    WRMSE and MNLL differences with 95 % intervals, a two-sided sign test and Wilcoxon
    signed-rank test."""
    from scipy import stats

    by_trial = {r.trial: r for r in b}
    pairs = [(r, by_trial[r.trial]) for r in a if r.trial in by_trial]
    out: dict[str, Any] = {"n": len(pairs)}
    getters = {"accumulated_reward": lambda r: r.final_reward,
               **{m: (lambda r, m=m: r.metrics[m]) for m in METRICS}}
    for key, get in getters.items():
        d = np.array([get(x) - get(y) for x, y in pairs])
        entry = mean_ci95(d) if len(d) else {"mean": None, "ci95": [None, None]}
        positive, negative = int(np.sum(d > 0)), int(np.sum(d < 0))
        entry["positive"], entry["negative"] = positive, negative
        entry["sign_test_p"] = (float(stats.binomtest(positive, positive + negative).pvalue)
                                if positive + negative else None)
        # No test where every difference is zero (scipy warns and says 1, or raised before)
        entry["wilcoxon_p"] = (float(stats.wilcoxon(d).pvalue)
                               if len(d) >= 2 and np.any(d != 0) else None)
        out[f"{key}_diff"] = entry
    return out


def _mean_ci95_or_none(values: Sequence[float]) -> dict[str, Any]:
    return mean_ci95(values) if len(values) else {"mean": None, "ci95": [None, None]}


def summarise(config: ExperimentConfig, results: Sequence[TrialResult],
              wall_time_s: float, workers: int | None = None, executor: str = "local",
              failures: Sequence[dict[str, Any]] = ()) -> dict[str, Any]:
    """The summary.json document (see the module docstring).

    results: the successful runs. failures: {"planner", "trial", "attempts", "error"} of
    the runs that failed after their retries. workers: concurrent runs (default
    config.n_workers). executor: "local" or "ray".
    """
    planners: dict[str, Any] = {}
    for name in config.planners:
        rs = [r for r in results if r.planner == name]
        entry = {m: _mean_ci95_or_none([r.metrics[m] for r in rs]) for m in METRICS}
        entry["accumulated_reward"] = _mean_ci95_or_none([r.final_reward for r in rs])
        pits = [r.both_pits for r in rs if r.both_pits is not None]
        entry["both_pits_share"] = float(np.mean(pits)) if pits else None
        bands = [r.band_fraction for r in rs if r.band_fraction is not None]
        entry["band_fraction"] = _mean_ci95_or_none(bands)
        entry["trials"] = len(rs)
        entry["failed"] = sum(1 for f in failures if f["planner"] == name)
        entry["statuses"] = dict(sorted(Counter(r.status for r in rs).items()))
        screened = [r.rejected for r in rs if r.rejected is not None]
        entry["rejected"] = (None if not screened else
                             {k: sum(x.get(k, 0) for x in screened) for k in REASONS})
        planners[name] = entry
    doc: dict[str, Any] = {"planners": planners, "claims": evaluate_claims(results),
                           "rmse_ratio_random_bopomdp": rmse_ratio(results)}
    if "bopomdp" in config.planners:
        ours = [r for r in results if r.planner == "bopomdp"]
        doc["paired"] = {f"bopomdp_vs_{other}": paired_comparison(
            ours, [r for r in results if r.planner == other])
            for other in config.planners if other != "bopomdp"}
    terrain = build_terrain(config.mission)
    if terrain.name == "two_pits":
        doc["pits"] = {"centres": pit_centres(terrain).tolist(),
                       "radius_m": pit_radius(config, terrain)}
    doc["failures"] = [dict(f) for f in failures]
    doc["wall_time_s"] = wall_time_s
    doc["workers"] = workers if workers is not None else config.n_workers
    doc["executor"] = executor
    doc["config"] = config.record()
    return jsonable(doc)
