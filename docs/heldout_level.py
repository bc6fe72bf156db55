"""What a short twin flight can know of the level of ground it has not seen (the README's
held-out-style flights against a flat plane at the true mean height).

    MUJOCO_GL=egl .venv/bin/python docs/heldout_level.py STEPS TRIALS [TERRAIN_FILE SIZE]

Flies `bopomdp fly`'s defaults (the twin, BO-POMDP, kappa 10, the learned belief) as
`bopomdp experiment --link twin` does (flight.experiments.trial.fly_trial: the same
streams per trial, `bopomdp fly`'s defence), over
examples/heldout.npy (20 x 20 m) by default, and prints per trial:
  learned/flat   the final map's RMSE over the flat plane's (the target: < 1 at 20 steps,
                 <= 0.85 at 60);
  told/flat      the same belief told the true mean as its prior mean (everything else as
                 flown): what the readings alone are worth once the level is known;
  level          the learned prior mean, m, and the true mean of the ground under the
                 readings, m (the level a flight can see), against the map's mean;
  seen           the share of the evaluation grid within 1 m of a reading, and the RMSE
                 there and elsewhere, m.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

from flight.experiments.trial import fly_trial  # noqa: E402
from flight.mission.config import MissionConfig, parse_terrain_size  # noqa: E402

SEEN_M = 1.0  # a grid point within this of a reading counts as seen (the kernel's scale)


def rmse(err: np.ndarray) -> float:
    return float(np.sqrt(np.mean(err**2))) if len(err) else float("nan")


def fly(mission: MissionConfig, trial: int) -> dict[str, float]:
    result, terrain = fly_trial(mission, "bopomdp", trial, "twin")
    belief, flat = result.belief, result.metrics["flat_rmse"]
    X = terrain.grid(mission.grid)
    truth = terrain.height(X)
    err = belief.posterior(X, grad=False).mean - truth
    seen = cKDTree(result.samples_xy).query(X)[0] < SEEN_M
    level = belief.prior_mean
    belief.set_prior_mean(float(truth.mean()), np.zeros(2))
    told = rmse(belief.posterior(X, grad=False).mean - truth)
    return {"learned/flat": result.metrics["rmse"] / flat, "told/flat": told / flat,
            "level": level, "under readings": float(np.mean(terrain.height(result.samples_xy))),
            "map mean": float(truth.mean()), "seen": float(seen.mean()),
            "rmse seen": rmse(err[seen]), "rmse unseen": rmse(err[~seen])}


def main(argv: list[str]) -> None:
    steps, trials = int(argv[0]), int(argv[1])
    terrain = argv[2] if len(argv) > 2 else str(Path(__file__).resolve().parents[1]
                                                / "examples" / "heldout.npy")
    size = parse_terrain_size(argv[3]) if len(argv) > 3 else (20.0, 20.0)
    mission = MissionConfig(terrain=terrain, terrain_size=size, steps=steps)
    rows = [fly(mission, t) for t in range(trials)]
    keys = list(rows[0])
    print("| trial | " + " | ".join(keys) + " |")
    print("| --- " * (len(keys) + 1) + "|")
    for t, row in enumerate(rows):
        print(f"| {t} | " + " | ".join(f"{row[k]:.2f}" for k in keys) + " |")
    means = {k: np.mean([r[k] for r in rows]) for k in keys}
    print("| mean | " + " | ".join(f"{means[k]:.2f}" for k in keys) + " |")
    levels = np.array([[r["level"], r["under readings"]] for r in rows])
    print(f"\nlearned level vs the mean under the readings: correlation "
          f"{np.corrcoef(levels.T)[0, 1]:.2f}; the level's error against the map's mean: "
          f"sd {np.std(levels[:, 0] - means['map mean'], ddof=1):.2f} m")


if __name__ == "__main__":
    main(sys.argv[1:])
