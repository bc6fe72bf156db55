"""Write examples/heldout.npy: a 20 x 20 m height map like the one a new user flew when the
belief could not learn (heights 0 to about 1.4 m, mean about 0.55 m): level ground at
0.1 m, a gentle bump, a sharp diagonal step and a box. No random draw: the map is the
same on every machine.

    python examples/heldout_terrain.py        # then:
    bopomdp fly --terrain examples/heldout.npy --terrain-size 20x20 --steps 60
"""

from pathlib import Path

import numpy as np

SIZE_M = 20.0
NODES = 201  # 0.1 m apart


def heldout_heights() -> np.ndarray:
    """(NODES, NODES) heights in metres, rows along y (south to north), columns along x."""
    axis = np.linspace(-SIZE_M / 2, SIZE_M / 2, NODES)
    x, y = np.meshgrid(axis, axis)
    bump = 0.8 * np.exp(-((x + 2.0) ** 2 + (y - 6.0) ** 2) / (2 * 3.5**2))
    step = 0.55 * 0.5 * (1.0 + np.tanh((x + y - 2.0) / 0.15))  # 0.55 m over ~0.3 m
    box = np.where((np.abs(x - 5.0) <= 1.5) & (np.abs(y + 1.0) <= 1.5), 0.6, 0.0)
    return 0.1 + bump + step + box


if __name__ == "__main__":
    h = heldout_heights()
    out = Path(__file__).with_name("heldout.npy")
    np.save(out, h.astype(np.float32))
    print(f"wrote {out}: heights {h.min():.2f} to {h.max():.2f} m, mean {h.mean():.2f} m")
