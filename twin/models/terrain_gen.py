"""Height maps on a metric grid, and their queries by MuJoCo's own interpolation.

A `Terrain` is a grid of heights (metres) over an axis-aligned rectangle of the ENU plane.
Row 0 lies at the smallest y and column 0 at the smallest x, exactly as MuJoCo lays out
`hfield_data` (row-major, nrow along y, ncol along x). Between grid nodes MuJoCo splits each
cell into two triangles along the diagonal from (x_i, y_j) to (x_i+1, y_j+1); `height` and
`gradient` use the same triangles, so the planner's ground truth, the kinematic world and
the MuJoCo rangefinder agree to rounding (checked against `mj_ray` in the tests).

Generators take a seeded `numpy.random.Generator`, so the same seed gives the same terrain.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np


class TerrainError(ValueError):
    """A terrain that cannot be built: an unknown name, a bad file, NaN heights."""


@dataclass(frozen=True)
class Terrain:
    """Heights over a rectangle.

    heights: metres, shape (ny, nx), row 0 at y_min, column 0 at x_min, ny, nx >= 2.
    x_range, y_range: (min, max) in metres, ENU.
    """

    heights: np.ndarray
    x_range: tuple[float, float]
    y_range: tuple[float, float]
    name: str = "terrain"

    def __post_init__(self) -> None:
        h = np.asarray(self.heights, dtype=float)
        if h.ndim != 2 or min(h.shape) < 2:
            raise TerrainError(f"terrain {self.name!r}: heights must be a 2-D grid of at "
                               f"least 2x2, got shape {h.shape}")
        if not np.all(np.isfinite(h)):
            bad = np.argwhere(~np.isfinite(h))[0]
            raise TerrainError(f"terrain {self.name!r}: height at row {bad[0]}, column "
                               f"{bad[1]} is {h[bad[0], bad[1]]}")
        if np.max(np.abs(h)) > MAX_TERRAIN_HEIGHT_M:
            bad = np.unravel_index(np.argmax(np.abs(h)), h.shape)
            raise TerrainError(f"terrain {self.name!r}: height at row {bad[0]}, column "
                               f"{bad[1]} is {h[bad]:g} m, past the limit of "
                               f"{MAX_TERRAIN_HEIGHT_M:g} m (flight.limits)")
        for label, (lo, hi) in (("x", self.x_range), ("y", self.y_range)):
            if not (np.isfinite(lo) and np.isfinite(hi) and hi > lo):
                raise TerrainError(f"terrain {self.name!r}: bad {label} range ({lo}, {hi})")
        h = h.copy()
        h.flags.writeable = False
        object.__setattr__(self, "heights", h)
        object.__setattr__(self, "x_range", (float(self.x_range[0]), float(self.x_range[1])))
        object.__setattr__(self, "y_range", (float(self.y_range[0]), float(self.y_range[1])))

    # --- geometry -------------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int]:
        """(ny, nx) grid nodes."""
        return self.heights.shape  # type: ignore[return-value]

    @property
    def size(self) -> tuple[float, float]:
        """Extent (x, y) in metres."""
        return (self.x_range[1] - self.x_range[0], self.y_range[1] - self.y_range[0])

    @property
    def cell(self) -> tuple[float, float]:
        """Grid spacing (dx, dy) in metres."""
        ny, nx = self.shape
        return (self.size[0] / (nx - 1), self.size[1] / (ny - 1))

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) in metres."""
        return (*self.x_range, *self.y_range)

    @property
    def centre(self) -> tuple[float, float]:
        return (sum(self.x_range) / 2.0, sum(self.y_range) / 2.0)

    def node_xy(self) -> tuple[np.ndarray, np.ndarray]:
        """Grid node coordinates: xs shape (nx,), ys shape (ny,), metres."""
        ny, nx = self.shape
        return (np.linspace(*self.x_range, nx), np.linspace(*self.y_range, ny))

    def contains(self, xy: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Whether points lie inside the rectangle shrunk by `margin` metres; xy (n, 2) -> (n,)."""
        xy = np.atleast_2d(xy)
        x0, x1, y0, y1 = self.bounds
        return ((xy[:, 0] >= x0 + margin) & (xy[:, 0] <= x1 - margin)
                & (xy[:, 1] >= y0 + margin) & (xy[:, 1] <= y1 - margin))

    def grid(self, n: int = 50) -> np.ndarray:
        """An evaluation grid of n x n points over the terrain, shape (n*n, 2), metres."""
        xs = np.linspace(*self.x_range, n)
        ys = np.linspace(*self.y_range, n)
        gx, gy = np.meshgrid(xs, ys)
        return np.column_stack([gx.ravel(), gy.ravel()])

    # --- queries by MuJoCo's triangles ----------------------------------------------------
    def _locate(self, xy: np.ndarray):
        xy = np.atleast_2d(np.asarray(xy, dtype=float))
        ny, nx = self.shape
        dx, dy = self.cell
        c = np.clip((xy[:, 0] - self.x_range[0]) / dx, 0.0, nx - 1)
        r = np.clip((xy[:, 1] - self.y_range[0]) / dy, 0.0, ny - 1)
        i = np.minimum(np.floor(c).astype(int), nx - 2)
        j = np.minimum(np.floor(r).astype(int), ny - 2)
        u, v = c - i, r - j
        h = self.heights
        return u, v, h[j, i], h[j, i + 1], h[j + 1, i], h[j + 1, i + 1]

    def height(self, xy: np.ndarray) -> np.ndarray:
        """Ground height in metres at points xy (n, 2) -> (n,); clamped to the edge outside."""
        u, v, z00, z10, z01, z11 = self._locate(xy)
        lower = u >= v  # triangle (00, 10, 11) below the diagonal, (00, 01, 11) above
        return np.where(lower,
                        z00 + u * (z10 - z00) + v * (z11 - z10),
                        z00 + v * (z01 - z00) + u * (z11 - z01))

    def gradient(self, xy: np.ndarray) -> np.ndarray:
        """Height gradient (dz/dx, dz/dy), dimensionless, of the triangle under xy: (n, 2)."""
        u, v, z00, z10, z01, z11 = self._locate(xy)
        dx, dy = self.cell
        lower = u >= v
        gx = np.where(lower, z10 - z00, z11 - z01) / dx
        gy = np.where(lower, z11 - z10, z01 - z00) / dy
        return np.column_stack([gx, gy])

    def to_mesh(self):
        """A trimesh.Trimesh of the surface with MuJoCo's triangulation (for ray-cast oracles
        and reconstruction export)."""
        import trimesh

        xs, ys = self.node_xy()
        vertices, faces = grid_mesh(xs, ys, self.heights)
        return trimesh.Trimesh(vertices=vertices, faces=faces, process=False)


def grid_mesh(xs: np.ndarray, ys: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (ny*nx, 3) and triangles (2 (ny-1)(nx-1), 3) of a surface z (ny, nx) over the
    grid xs (nx,), ys (ny,), each cell split along its (i, j)-(i+1, j+1) diagonal as MuJoCo
    splits heightfield cells; counter-clockwise seen from above."""
    ny, nx = z.shape
    gx, gy = np.meshgrid(xs, ys)
    vertices = np.column_stack([gx.ravel(), gy.ravel(), np.asarray(z, dtype=float).ravel()])
    jj, ii = np.meshgrid(np.arange(ny - 1), np.arange(nx - 1), indexing="ij")
    v00 = (jj * nx + ii).ravel()
    v10, v01, v11 = v00 + 1, v00 + nx, v00 + nx + 1
    faces = np.concatenate([np.column_stack([v00, v10, v11]), np.column_stack([v00, v11, v01])])
    return vertices, faces


# --- built-in generators ------------------------------------------------------------------
# The most grid nodes a terrain may have: 25 million float64 heights are 200 MB, and the
# twin's MuJoCo height field and the metrics' grids hold copies; 500 x 500 m at 0.1 m.
MAX_TERRAIN_NODES = 25_000_000
# Heights within 1,000 km of zero (flight.limits.MAX_LENGTH_M): squared slopes and the
# belief's variances of a terrain past it overflow (a -1e308 m height map gave warnings).
MAX_TERRAIN_HEIGHT_M = 1e6


def check_grid_size(nx: int, ny: int, what: str) -> None:
    """TerrainError unless an nx x ny grid fits MAX_TERRAIN_NODES (a clear line, not a
    MemoryError a whole planet's height map would raise)."""
    if nx * ny > MAX_TERRAIN_NODES:
        raise TerrainError(f"{what} needs a {nx} x {ny} grid, more than "
                           f"{MAX_TERRAIN_NODES:,} nodes: use a smaller area")


def _grid(size: tuple[float, float], resolution: float):
    nx = int(round(size[0] / resolution)) + 1
    ny = int(round(size[1] / resolution)) + 1
    check_grid_size(nx, ny, f"a {size[0]:g} x {size[1]:g} m terrain at {resolution:g} m")
    xs = np.linspace(-size[0] / 2, size[0] / 2, nx)
    ys = np.linspace(-size[1] / 2, size[1] / 2, ny)
    gx, gy = np.meshgrid(xs, ys)
    return gx, gy, (-size[0] / 2, size[0] / 2), (-size[1] / 2, size[1] / 2)


def two_pits(rng: np.random.Generator, size: tuple[float, float] = (10.0, 10.0),
             resolution: float = 0.1) -> Terrain:
    """Figure twoPitsTerrain: a wide, gentle pit top-left and a narrower, steeper pit
    bottom-right, 0.35 of the diagonal apart from the centre each, i.e. about 7 m apart on
    the default 10 m square, far more than one 1 m action. Deterministic; rng unused."""
    del rng
    gx, gy, xr, yr = _grid(size, resolution)
    sx, sy = size
    gentle = 1.0 * np.exp(-((gx + 0.25 * sx) ** 2 + (gy - 0.25 * sy) ** 2) / (2 * (0.12 * sx) ** 2))
    steep = 1.5 * np.exp(-((gx - 0.25 * sx) ** 2 + (gy + 0.25 * sy) ** 2) / (2 * (0.07 * sx) ** 2))
    return Terrain(-(gentle + steep), xr, yr, "two_pits")


def diagonal(rng: np.random.Generator, size: tuple[float, float] = (10.0, 10.0),
             resolution: float = 0.1) -> Terrain:
    """Figure compTraj: a plateau step along the diagonal y = x, steep across it
    (max slope 2 over a 0.5 m wide band) and flat elsewhere. Deterministic; rng unused."""
    del rng
    gx, gy, xr, yr = _grid(size, resolution)
    return Terrain(0.5 * np.tanh((gx - gy) / (np.sqrt(2) * 0.25)) + 0.5, xr, yr, "diagonal")


def hills(rng: np.random.Generator, size: tuple[float, float] = (10.0, 10.0),
          resolution: float = 0.1, n_hills: int = 8) -> Terrain:
    """Smooth random hills: a sum of Gaussian bumps, heights 0.3-1.2 m, widths 0.8-2 m,
    centres uniform over the area (the paper's Gazebo hilly terrain)."""
    gx, gy, xr, yr = _grid(size, resolution)
    h = np.zeros_like(gx)
    for _ in range(n_hills):
        cx = rng.uniform(-size[0] / 2, size[0] / 2)
        cy = rng.uniform(-size[1] / 2, size[1] / 2)
        amp = rng.uniform(0.3, 1.2)
        width = rng.uniform(0.8, 2.0)
        h += amp * np.exp(-((gx - cx) ** 2 + (gy - cy) ** 2) / (2 * width**2))
    return Terrain(h, xr, yr, "hills")


def props(rng: np.random.Generator, size: tuple[float, float] = (3.0, 3.0),
          resolution: float = 0.02, n_props: int = 4) -> Terrain:
    """The paper's real-world area: a flat 3x3 m floor with sharp-edged boxes (0.3-0.6 m
    sides, 0.15-0.45 m tall), placed without overlap and 0.2 m from the edges."""
    if min(size) < 1.0:  # a box of 0.6 m and its edges: numpy's "high - low < 0" otherwise
        raise TerrainError(f"props needs an area of at least 1 x 1 m (boxes up to 0.6 m, "
                           f"0.2 m from the edges), got {size[0]:g} x {size[1]:g} m")
    gx, gy, xr, yr = _grid(size, resolution)
    h = np.zeros_like(gx)
    placed: list[tuple[float, float, float, float]] = []
    tries = 0
    while len(placed) < n_props and tries < 1000:
        tries += 1
        w, d = rng.uniform(0.3, 0.6, size=2)
        cx = rng.uniform(-size[0] / 2 + 0.2 + w / 2, size[0] / 2 - 0.2 - w / 2)
        cy = rng.uniform(-size[1] / 2 + 0.2 + d / 2, size[1] / 2 - 0.2 - d / 2)
        if any(abs(cx - px) < (w + pw) / 2 + 0.1 and abs(cy - py) < (d + pd) / 2 + 0.1
               for px, py, pw, pd in placed):
            continue
        placed.append((cx, cy, w, d))
        inside = (np.abs(gx - cx) <= w / 2) & (np.abs(gy - cy) <= d / 2)
        h[inside] = rng.uniform(0.15, 0.45)
    return Terrain(h, xr, yr, "props")


def mixed(rng: np.random.Generator, size: tuple[float, float] = (10.0, 10.0),
          resolution: float = 0.1) -> Terrain:
    """A random terrain of mixed features, for trials nobody tuned for: ground at a random
    level (0 to 1 m), two to four smooth bumps or pits (0.2-1 m high or deep, 0.5-2 m wide
    on a 10 m square, scaled with the area), and each with probability 1/2 a sharp step
    (0.2-0.6 m over a 0.1-0.3 m band, along a random line) and a sharp-edged box (0.1-0.5 m
    tall, a tenth to a fifth of the area wide). Every draw comes from rng."""
    gx, gy, xr, yr = _grid(size, resolution)
    scale = min(size) / 10.0
    h = np.full_like(gx, rng.uniform(0.0, 1.0))
    for _ in range(int(rng.integers(2, 5))):
        cx, cy = rng.uniform(xr[0], xr[1]), rng.uniform(yr[0], yr[1])
        amp = rng.uniform(0.2, 1.0) * rng.choice([-1.0, 1.0])
        width = rng.uniform(0.5, 2.0) * scale
        h += amp * np.exp(-((gx - cx) ** 2 + (gy - cy) ** 2) / (2 * width**2))
    if rng.uniform() < 0.5:
        angle = rng.uniform(-np.pi, np.pi)
        offset = rng.uniform(-0.3, 0.3) * min(size)
        d = (gx * np.cos(angle) + gy * np.sin(angle)) - offset
        h += rng.uniform(0.2, 0.6) * 0.5 * (1.0 + np.tanh(d / (rng.uniform(0.1, 0.3) * scale)))
    if rng.uniform() < 0.5:
        w, dd = rng.uniform(0.1, 0.2, size=2) * np.array(size)
        cx = rng.uniform(xr[0] + w / 2, xr[1] - w / 2)
        cy = rng.uniform(yr[0] + dd / 2, yr[1] - dd / 2)
        h += np.where((np.abs(gx - cx) <= w / 2) & (np.abs(gy - cy) <= dd / 2),
                      rng.uniform(0.1, 0.5), 0.0)
    return Terrain(h, xr, yr, "mixed")


GENERATORS: dict[str, Callable[..., Terrain]] = {
    "hills": hills,
    "two_pits": two_pits,
    "diagonal": diagonal,
    "props": props,
    "mixed": mixed,
}
MESH_SUFFIXES = (".stl", ".obj", ".ply")


# --- terrains from files --------------------------------------------------------------------
def parse_size(text: str) -> tuple[float, float]:
    """'20x20' or '20' -> (20.0, 20.0) metres; a clear TerrainError otherwise."""
    parts = str(text).lower().split("x")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise TerrainError(f"terrain size {text!r} is not WIDTHxDEPTH in metres") from None
    if len(values) == 1:
        values = values * 2
    if len(values) != 2 or not all(np.isfinite(v) and v > 0 for v in values):
        raise TerrainError(f"terrain size {text!r} is not two positive lengths")
    return (values[0], values[1])


NPY_MAGIC = b"\x93NUMPY"


def _load_npy(path: Path) -> np.ndarray:
    """A .npy array, never unpickled; TerrainError saying what the file is otherwise
    (numpy's own messages advise allow_pickle, which a height map never needs)."""
    with path.open("rb") as fh:
        if fh.read(len(NPY_MAGIC)) != NPY_MAGIC:
            raise TerrainError(f"cannot read height map {path}: not a .npy file (no NumPy "
                               f"header)")
        try:  # the header's shape, checked before the array is read into memory
            fh.seek(0)
            version = np.lib.format.read_magic(fh)
            read = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                    else np.lib.format.read_array_header_2_0)  # 3.0: 2.0's in UTF-8
            shape = read(fh)[0]
        except (ValueError, SyntaxError, TypeError, UnicodeDecodeError):
            shape = ()  # a damaged header: np.load below names it
    _check_map_size(path, shape)
    try:
        return np.load(path, allow_pickle=False)
    except ValueError as exc:
        if "pickle" in str(exc):
            raise TerrainError(f"cannot read height map {path}: it holds Python objects, "
                               f"not an array of numbers") from None
        raise TerrainError(f"cannot read height map {path}: a damaged .npy file") from None


def _check_map_size(path: Path, shape: tuple[int, ...]) -> None:
    """TerrainError when a height map of `shape` has more than MAX_TERRAIN_NODES values."""
    if len(shape) >= 2 and int(np.prod(shape, dtype=object)) > MAX_TERRAIN_NODES:
        dims = " x ".join(str(n) for n in shape)
        raise TerrainError(f"height map {path} is {dims}, more than {MAX_TERRAIN_NODES:,} "
                           f"nodes (flight.limits): use a smaller map")


def from_height_map(path: Path, size: tuple[float, float]) -> Terrain:
    """A .npy height map (metres) or a greyscale .png (0..1 scaled to 0..1 m), row 0 at the
    smallest y, over `size` metres centred on the origin."""
    try:
        if path.suffix.lower() == ".npy":
            h = _load_npy(path)
        else:
            import matplotlib.image as mpimg
            from PIL import Image

            with Image.open(path) as header:  # its size, before the pixels are decoded
                _check_map_size(path, header.size[::-1])
            img = mpimg.imread(path)
            h = img[..., :3].mean(axis=-1) if img.ndim == 3 else img
            # PNG rows run top to bottom; our row 0 is the smallest y.
            h = np.asarray(h, dtype=float)[::-1]
    except TerrainError:
        raise
    except Exception as exc:  # numpy and PIL raise many kinds (PIL: SyntaxError) on junk
        raise TerrainError(f"cannot read height map {path}: {exc}") from None
    if not np.issubdtype(np.asarray(h).dtype, np.number):
        raise TerrainError(f"height map {path} does not hold numbers")
    if np.iscomplexobj(h):
        raise TerrainError(f"height map {path} holds complex numbers, not heights")
    return Terrain(np.asarray(h, dtype=float), (-size[0] / 2, size[0] / 2),
                   (-size[1] / 2, size[1] / 2), path.stem)


def _malformed_mesh(path: Path, exc: Exception) -> TerrainError:
    """trimesh's (or numpy's) refusal of a mesh file in our words, its own in brackets: a
    missing PLY property is a bare KeyError ('y'), a short row a numpy reshape error."""
    kind = path.suffix.lstrip(".").upper()
    detail = (f"no {exc.args[0]!r} in it" if isinstance(exc, KeyError) and exc.args
              else " ".join(str(exc).split()).rstrip(".!") or type(exc).__name__)
    return TerrainError(f"cannot read mesh {path}: not a well-formed {kind} file ({detail})")


def from_mesh(path: Path, resolution: float = 0.05) -> Terrain:
    """Rasterise a mesh by casting rays straight down on a grid over its x-y footprint;
    the footprint is re-centred on the origin. Grid nodes that miss take the lowest hit."""
    import trimesh

    try:
        # Read as written (processing would drop a NaN vertex and its faces unseen), checked,
        # then cleaned: duplicate vertices merged, zero-area triangles removed.
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as exc:  # trimesh raises many kinds on a malformed file
        raise _malformed_mesh(path, exc) from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise TerrainError(f"mesh {path} has no triangles")
    if np.shape(mesh.vertices)[1:] != (3,):  # an OBJ's "v 0 0": trimesh keeps 2-D points
        raise TerrainError(f"mesh {path} has vertices without three coordinates (x y z)")
    if not np.all(np.isfinite(mesh.vertices)):
        raise TerrainError(f"mesh {path} has vertices that are not finite numbers")
    if np.max(np.abs(mesh.vertices)) > MAX_TERRAIN_HEIGHT_M:
        raise TerrainError(f"mesh {path} has a vertex past {MAX_TERRAIN_HEIGHT_M:g} m "
                           f"from the origin (flight.limits)")
    mesh.process(validate=True)
    if len(mesh.faces) == 0:
        raise TerrainError(f"mesh {path} has no triangles of non-zero area")
    (x0, y0, z0), (x1, y1, z1) = mesh.bounds
    if not (x1 > x0 and y1 > y0):
        raise TerrainError(f"mesh {path} has no extent in x and y")
    nx = max(2, int(round((x1 - x0) / resolution)) + 1)
    ny = max(2, int(round((y1 - y0) / resolution)) + 1)
    check_grid_size(nx, ny, f"mesh {path} ({x1 - x0:g} x {y1 - y0:g} m at {resolution:g} m)")
    xs, ys = np.linspace(x0, x1, nx), np.linspace(y0, y1, ny)
    gx, gy = np.meshgrid(xs, ys)
    origins = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, z1 + 1.0)])
    directions = np.tile([0.0, 0.0, -1.0], (origins.shape[0], 1))
    locations, index_ray, _ = mesh.ray.intersects_location(origins, directions,
                                                             multiple_hits=False)
    h = np.full(gx.size, np.nan)
    h[index_ray] = locations[:, 2]
    if np.all(np.isnan(h)):
        raise TerrainError(f"mesh {path}: no downward ray hit it")
    h[np.isnan(h)] = np.nanmin(h)
    xr = (-(x1 - x0) / 2, (x1 - x0) / 2)
    yr = (-(y1 - y0) / 2, (y1 - y0) / 2)
    return Terrain(h.reshape(ny, nx), xr, yr, path.stem)


def make_terrain(spec: str, rng: np.random.Generator,
                 size: tuple[float, float] | str | None = None) -> Terrain:
    """Every `--terrain` value: a built-in name, a .npy/.png height map (needs `size`), or an
    STL/OBJ/PLY mesh. Raises TerrainError with a one-line message on anything else."""
    if isinstance(size, str):
        size = parse_size(size)
    if spec in GENERATORS:
        return GENERATORS[spec](rng) if size is None else GENERATORS[spec](rng, size=size)
    path = Path(spec)
    suffix = path.suffix.lower()
    if suffix in (".npy", ".png") or suffix in MESH_SUFFIXES:
        if path.is_dir():
            raise TerrainError(f"terrain file {spec} is a folder, not a file")
        if not path.is_file():  # (a device or FIFO: not read, it may never end)
            raise TerrainError(f"terrain file {spec} " + ("is not a regular file" if
                               path.exists() else "does not exist"))
        if suffix in MESH_SUFFIXES:
            if size is not None:  # it was recorded in run.json and silently not used
                raise TerrainError(f"mesh {spec} has its own footprint: a terrain size "
                                   f"({size[0]:g} x {size[1]:g} m) applies to generators "
                                   f"and height maps only")
            return from_mesh(path)
        if size is None:
            raise TerrainError(f"height map {spec} needs --terrain-size WIDTHxDEPTH (metres)")
        return from_height_map(path, size)
    names = ", ".join(sorted(GENERATORS))
    raise TerrainError(f"unknown terrain {spec!r}: use one of {names}, a .npy/.png height "
                       f"map or an .stl/.obj/.ply mesh")
