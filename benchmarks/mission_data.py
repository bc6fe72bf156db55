"""Mission-like readings for the belief benchmarks: a random walk of the paper's five 1 m
spline actions over a terrain, `per_action` readings per action with 5 cm noise, as a
flight's belief holds them (bench_belief.py, bench_scale.py)."""

from __future__ import annotations

import numpy as np

from planner.actions import ActionSet, Pose
from twin.models.terrain_gen import Terrain

NOISE_STD = 0.05  # m: the default mission's rangefinder noise


def mission_readings(terrain: Terrain, n: int, rng: np.random.Generator,
                     per_action: int = 8) -> tuple[np.ndarray, np.ndarray, list[Pose]]:
    """n readings (xy (n, 2) m, z (n,) m) along random actions from the centre, and the
    pose after each action."""
    actions = ActionSet(bounds=terrain.bounds, margin=0.8, samples=per_action)
    pose = Pose(*terrain.centre, float(rng.uniform(-np.pi, np.pi)))
    xy, poses = [], []
    for _ in range(-(-n // per_action)):
        offered = actions.actions(pose)
        a = offered[int(rng.integers(len(offered)))]
        xy.append(a.points)
        pose = a.end
        poses.append(pose)
    X = np.vstack(xy)[:n]
    return X, terrain.height(X) + NOISE_STD * rng.standard_normal(n), poses
