"""The run folder's pictures and meshes: `belief.png` (Figure finalBeliefSimulation:
ground truth, belief mean, std and error with the flown path) and `reconstruction.ply`
(the belief mean as a mesh coloured by its std). Ground truth is read here for the
pictures only."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from flight.output.durable import write_atomic
from planner.gp import GaussianProcess
from twin.models.terrain_gen import Terrain, grid_mesh


def grid_predictions(belief: GaussianProcess, terrain: Terrain, n: int) -> dict[str, np.ndarray]:
    """Ground truth and belief on terrain.grid(n): xy (n*n, 2) and truth, mean, std, error
    (mean - truth) each of shape (n, n), metres; row 0 at the smallest y."""
    xg = terrain.grid(n)
    post = belief.posterior(xg, grad=False)
    truth = terrain.height(xg)
    return {"xy": xg, "truth": truth.reshape(n, n), "mean": post.mean.reshape(n, n),
            "std": post.std.reshape(n, n), "error": (post.mean - truth).reshape(n, n)}


def write_reconstruction_ply(path: Path, grid: dict[str, np.ndarray]) -> None:
    """The belief mean as a triangle mesh, vertices coloured by the belief std (viridis,
    dark = certain); written atomically (a full disk leaves no half a file)."""
    import matplotlib
    import trimesh

    xs = np.unique(grid["xy"][:, 0])
    ys = np.unique(grid["xy"][:, 1])
    vertices, faces = grid_mesh(xs, ys, grid["mean"])
    std = grid["std"].ravel()
    span = float(np.ptp(std))
    level = (std - std.min()) / span if span > 0 else np.zeros_like(std)
    colours = (matplotlib.colormaps["viridis"](level) * 255).astype(np.uint8)
    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, vertex_colors=colours,
                           process=False)
    write_atomic(path, mesh.export(file_type="ply"))


def plot_belief(path: Path, grid: dict[str, np.ndarray], terrain: Terrain,
                flown: np.ndarray) -> None:
    """belief.png: ground truth, belief mean, belief std and error, with the flown path
    `flown` (k, >= 2) of x, y in metres; written atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    extent = terrain.bounds
    lo = min(grid["truth"].min(), grid["mean"].min())
    hi = max(grid["truth"].max(), grid["mean"].max())
    err = float(np.abs(grid["error"]).max()) or 1.0
    panels = [("ground truth (m)", grid["truth"], "viridis", lo, hi),
              ("belief mean (m)", grid["mean"], "viridis", lo, hi),
              ("belief std (m)", grid["std"], "magma", None, None),
              ("error mean - truth (m)", grid["error"], "coolwarm", -err, err)]
    fig, axes = plt.subplots(1, 4, figsize=(18, 4.4))
    for ax, (title, data, cmap, vmin, vmax) in zip(axes, panels, strict=True):
        im = ax.imshow(data, origin="lower", extent=extent, cmap=cmap, vmin=vmin, vmax=vmax)
        ax.plot(flown[:, 0], flown[:, 1], "-", color="black", lw=1.2)
        ax.plot(flown[0, 0], flown[0, 1], "o", color="white", mec="black", ms=6)
        ax.set_title(title)
        ax.set_xlabel("x east (m)")
        ax.set_ylabel("y north (m)")
        fig.colorbar(im, ax=ax, shrink=0.8)
    fig.tight_layout()
    png = io.BytesIO()
    fig.savefig(png, format="png", dpi=110)
    plt.close(fig)
    write_atomic(path, png.getvalue())
