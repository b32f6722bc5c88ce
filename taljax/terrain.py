"""Height grids with their geometry, procedural generators, and save/load.

Grid convention (the one place it is written):

* ``heights[i, j]`` is the terrain height (metres, world z) at the cell centre
  ``x = origin[0] + i * resolution``, ``y = origin[1] + j * resolution``:
  the first index runs along +x, the second along +y. Shape ``[nx, ny]``.
* Between cell centres the surface is bilinear (:meth:`Terrain.height_at`); outside the
  grid it continues with the edge value.
* The world frame is ``odom`` (:mod:`taljax.geometry`); flat ground is at z = 0.

Generators return a new :class:`Terrain`; the ``rocks`` generator draws a new boulder
layout for every seed, like shuffling the rocks of a real testbed.
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Any

import numpy as np

from taljax._fs import atomic_file

FORMAT_VERSION = 1
COURSES = ("tricky", "hard")  # navigation courses (:func:`course`)
KINDS = ("rocks", "planar") + COURSES  # what `taljax simulate --terrain` accepts
# Course seeds below this are navigation's (validation 1..40, test layouts from 1000):
# recorded course layouts draw theirs above it, so no trial drives a layout seen in training.
NAV_SEEDS = 10_000

# The paper's testbed: 3.1 m x 1.3 m of boulders inside flat ground.
TESTBED_SIZE = (3.1, 1.3)
# Flat world around it: room to approach and leave, and for a 2.88 m robot-centric map
# centred anywhere on the drivable area to stay inside the grid.
WORLD_SIZE = (9.0, 4.6)
# Navigation courses are walled in along their length, 0.1 m beside the testbed, so a trial
# crosses the rocks as the paper's do (its goal lies across the testbed), instead of
# driving round them on the flat floor; 0.5 m is 2.5x the robot's height: no wheel climbs it.
COURSE_WALL_GAP = 0.1
COURSE_WALL_HEIGHT = 0.5
DEFAULT_RESOLUTION = 0.02  # 6 cm tyres span 6 cells; 4x fewer hfield prisms per tyre than 0.01


class TerrainError(ValueError):
    """A terrain file or terrain parameters that cannot be used."""


@dataclasses.dataclass(frozen=True, eq=False)
class Terrain:
    """A height grid on the world x-y plane.

    Attributes:
      heights: ``[nx, ny]`` float32, metres; first index along +x, second along +y.
      resolution: cell size, metres.
      origin: world ``(x, y)`` of the centre of cell ``[0, 0]``, metres.
      kind: generator name (``rocks``, ``planar``, ``step``, ...).
      seed: generator seed, or None.
      params: generator parameters (JSON-serialisable), e.g. the testbed bounds.
    """

    heights: np.ndarray
    resolution: float
    origin: tuple[float, float]
    kind: str = "custom"
    seed: int | None = None
    params: dict[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        h = np.asarray(self.heights, dtype=np.float32)
        if h.ndim != 2 or min(h.shape) < 2:
            raise TerrainError(f"heights must be a 2-D grid of at least 2x2 cells, got {h.shape}")
        if not np.all(np.isfinite(h)):
            raise TerrainError("heights contain NaN or infinite values")
        if not (self.resolution > 0 and np.isfinite(self.resolution)):
            raise TerrainError(f"resolution must be positive, got {self.resolution}")
        object.__setattr__(self, "heights", h)
        object.__setattr__(self, "resolution", float(self.resolution))
        object.__setattr__(self, "origin", (float(self.origin[0]), float(self.origin[1])))

    @property
    def shape(self) -> tuple[int, int]:
        return self.heights.shape

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """``(x_min, x_max, y_min, y_max)`` of the cell centres, metres."""
        nx, ny = self.shape
        x0, y0 = self.origin
        return (x0, x0 + (nx - 1) * self.resolution, y0, y0 + (ny - 1) * self.resolution)

    @property
    def center(self) -> tuple[float, float]:
        x0, x1, y0, y1 = self.extent
        return ((x0 + x1) / 2, (y0 + y1) / 2)

    def xs(self) -> np.ndarray:
        """``[nx]`` x of the cell centres."""
        return self.origin[0] + self.resolution * np.arange(self.shape[0])

    def ys(self) -> np.ndarray:
        """``[ny]`` y of the cell centres."""
        return self.origin[1] + self.resolution * np.arange(self.shape[1])

    def height_at(self, x, y) -> np.ndarray:
        """Bilinear height (metres) at world points; ``x``, ``y`` broadcast together."""
        return bilinear(self.heights, self.origin, self.resolution, x, y)

    def save(self, path: str | os.PathLike) -> None:
        """Write to ``.npz`` (heights plus metadata); atomic: a temp file renamed at the end."""
        with atomic_file(os.fspath(path)) as f:
            np.savez_compressed(
                f,
                heights=self.heights,
                resolution=np.float64(self.resolution),
                origin=np.asarray(self.origin, dtype=np.float64),
                meta=np.asarray(json.dumps(
                    {"format_version": FORMAT_VERSION, "kind": self.kind,
                     "seed": self.seed, "params": self.params})),
            )

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Terrain":
        """Read a file written by :meth:`save`; raises :class:`TerrainError` with the reason."""
        path = os.fspath(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                missing = {"heights", "resolution", "origin", "meta"} - set(z.files)
                if missing:
                    raise TerrainError(f"{path}: not a taljax terrain file (missing {sorted(missing)})")
                meta = json.loads(str(z["meta"]))
                if meta.get("format_version") != FORMAT_VERSION:
                    raise TerrainError(
                        f"{path}: terrain format version {meta.get('format_version')}, "
                        f"this taljax reads {FORMAT_VERSION}")
                return cls(heights=z["heights"], resolution=float(z["resolution"]),
                           origin=tuple(z["origin"]), kind=meta["kind"], seed=meta["seed"],
                           params=meta["params"])
        except TerrainError:
            raise
        except FileNotFoundError:
            raise TerrainError(f"{path}: no such file") from None
        except Exception as e:  # zip, pickle and JSON errors all mean "not a terrain file"
            raise TerrainError(f"{path}: not a readable terrain file ({type(e).__name__}: {e})") from None


def bilinear(grid: np.ndarray, origin, resolution: float, x, y) -> np.ndarray:
    """Bilinear sample of ``grid[i, j]`` (i along +x) at world points, edge-clamped.

    NaN cells propagate to the samples that touch them.
    """
    x, y = np.broadcast_arrays(np.asarray(x, np.float64), np.asarray(y, np.float64))
    nx, ny = grid.shape
    fi = np.clip((x - origin[0]) / resolution, 0.0, nx - 1.0)
    fj = np.clip((y - origin[1]) / resolution, 0.0, ny - 1.0)
    i0 = np.minimum(np.floor(fi).astype(np.int64), nx - 2)
    j0 = np.minimum(np.floor(fj).astype(np.int64), ny - 2)
    ti, tj = fi - i0, fj - j0
    g = grid
    return ((1 - ti) * (1 - tj) * g[i0, j0] + ti * (1 - tj) * g[i0 + 1, j0]
            + (1 - ti) * tj * g[i0, j0 + 1] + ti * tj * g[i0 + 1, j0 + 1])


def _grid(size, resolution):
    nx = int(round(size[0] / resolution)) + 1
    ny = int(round(size[1] / resolution)) + 1
    origin = (-(nx - 1) * resolution / 2, -(ny - 1) * resolution / 2)
    return nx, ny, origin


def planar(size=WORLD_SIZE, resolution=DEFAULT_RESOLUTION) -> Terrain:
    """Flat ground at z = 0, centred on the world origin."""
    nx, ny, origin = _grid(size, resolution)
    return Terrain(np.zeros((nx, ny), np.float32), resolution, origin, kind="planar",
                   params={"size": list(size)})


def rocks(seed: int, size=WORLD_SIZE, resolution=DEFAULT_RESOLUTION,
          testbed=TESTBED_SIZE, max_height: float = 0.6, n_rocks: int = 260,
          max_radius: float = 0.175) -> Terrain:
    """A boulder testbed of ``testbed`` (metres, along x and y) centred in flat ground.

    Rocks are super-ellipsoids (rounded to box-like, some with near-vertical faces),
    rotated, some with slanted tops, stacked on what lies beneath them so piles reach
    ``max_height``. Footprint radii run from a few centimetres to ``max_radius``
    (about 0.35 m across). Every seed gives a new layout.

    Returns:
      Terrain with ``params["testbed"] = [x_min, x_max, y_min, y_max]``.
    """
    if not (0 < max_height <= 2.0):
        raise TerrainError(f"max_height must be in (0, 2] m, got {max_height}")
    if testbed[0] > size[0] - 1.0 or testbed[1] > size[1] - 1.0:
        raise TerrainError(f"testbed {testbed} does not fit in world {size} with 0.5 m margins")
    rng = np.random.default_rng(seed)
    nx, ny, origin = _grid(size, resolution)
    h = np.zeros((nx, ny), np.float64)
    xs = origin[0] + resolution * np.arange(nx)
    ys = origin[1] + resolution * np.arange(ny)
    bx, by = testbed[0] / 2, testbed[1] / 2

    # Big rocks first (they set the layout), then smaller ones filling gaps and piling.
    # Sizes: log-uniform from 3 cm to max_radius, skewed toward large boulders.
    radii = np.sort(max_radius * np.exp(np.log(0.03 / max_radius) * rng.uniform(0, 1, n_rocks) ** 1.6))[::-1]
    for r in radii:
        a = r
        b = r * rng.uniform(0.55, 1.0)
        theta = rng.uniform(0, np.pi)
        cx = rng.uniform(-bx + 0.6 * a, bx - 0.6 * a)
        cy = rng.uniform(-by + 0.6 * a, by - 0.6 * a)
        height = min(2.0 * a * rng.uniform(0.25, 0.9), 0.35)
        p = rng.choice([1.6, 2.0, 3.0, 5.0], p=[0.25, 0.35, 0.25, 0.15])  # 5: steep faces
        tilt = rng.normal(0.0, 0.35) if rng.uniform() < 0.5 else 0.0  # slanted top, m/m
        _place_rock(h, xs, ys, origin, resolution, cx, cy, a, b, theta, height, p, tilt)

    # Cap piles, and soften single-cell spikes that no real rock has.
    h = np.minimum(h, max_height)
    h = _box_blur(h, 1)
    return Terrain(h.astype(np.float32), resolution, origin, kind="rocks", seed=int(seed),
                   params={"size": list(size), "testbed": [-bx, bx, -by, by],
                           "max_height": max_height, "n_rocks": n_rocks})


def _place_rock(h, xs, ys, origin, resolution, cx, cy, a, b, theta, height, p, tilt) -> None:
    """Add one super-ellipsoid rock (semi-axes ``a``, ``b``, exponent ``p``, top slanted by
    ``tilt`` m/m along its long axis) resting on what lies beneath it, in place."""
    nx, ny = h.shape
    i0 = max(int((cx - a - origin[0]) / resolution), 0)
    i1 = min(int((cx + a - origin[0]) / resolution) + 2, nx)
    j0 = max(int((cy - a - origin[1]) / resolution), 0)
    j1 = min(int((cy + a - origin[1]) / resolution) + 2, ny)
    X, Y = np.meshgrid(xs[i0:i1] - cx, ys[j0:j1] - cy, indexing="ij")
    u = np.cos(theta) * X + np.sin(theta) * Y
    v = -np.sin(theta) * X + np.cos(theta) * Y
    rr = (np.abs(u / a) ** p + np.abs(v / b) ** p) ** (1.0 / p)
    inside = rr < 1.0
    if not inside.any():
        return
    prof = height * np.clip(1.0 - rr ** p, 0.0, None) ** (1.0 / p) + tilt * u
    prof = np.clip(prof, 0.0, None)
    patch = h[i0:i1, j0:j1]
    base = np.percentile(patch[inside], 35)  # rests on what is under it
    patch[:] = np.where(inside, np.maximum(patch, base + prof), patch)


def course(seed: int, level: str = "tricky", size=WORLD_SIZE, resolution=DEFAULT_RESOLUTION,
           walls: bool = True) -> Terrain:
    """A navigation course: the testbed with a crawlable rock field and "tricky corners".

    The start lies before the testbed and the goal beyond it, both on the centre line
    ``y = 0`` (``params["start"]``, ``params["goal"]``: world x, y, yaw). Along that direct
    line sit big steep or slanted rocks (high roll, rollover or getting stuck when driven
    over), each leaving a careful line beside it through the low field.

    * ``tricky``: 80 rounded field rocks up to 0.06 m (crawlable: the tyres are 6 cm in
      radius), 3 corner rocks 0.26-0.34 m high with steep faces and slanted tops;
    * ``hard``: 160 field rocks up to 0.09 m, some box-like, 5 corner rocks 0.32-0.42 m
      high, more slanted and wider (narrower careful lines).

    ``walls``: two ``COURSE_WALL_HEIGHT`` walls along the whole length, ``COURSE_WALL_GAP``
    beside the testbed (``params["walls"]``: their inner ``y``), so the only way to the goal
    is across the rocks. The rocks are the same with or without them.
    """
    if level not in COURSES:
        raise TerrainError(f"unknown course level {level!r}; choose from {', '.join(COURSES)}")
    hard = level == "hard"
    rng = np.random.default_rng([seed, 7919 if hard else 7907])
    nx, ny, origin = _grid(size, resolution)
    h = np.zeros((nx, ny), np.float64)
    xs = origin[0] + resolution * np.arange(nx)
    ys = origin[1] + resolution * np.arange(ny)
    bx, by = TESTBED_SIZE[0] / 2, TESTBED_SIZE[1] / 2
    n_field, field_h, shapes = (160, 0.09, [1.6, 2.0, 3.0]) if hard else (80, 0.06, [1.6, 2.0])
    for _ in range(n_field):
        a = rng.uniform(0.04, 0.13)
        _place_rock(h, xs, ys, origin, resolution, rng.uniform(-bx + a, bx - a), rng.uniform(-by + a, by - a), a,
                    a * rng.uniform(0.6, 1.0), rng.uniform(0, np.pi), min(field_h, 2 * a * rng.uniform(0.3, 0.8)),
                    rng.choice(shapes), 0.0)
    n_corner = 5 if hard else 3
    xc = np.linspace(-bx + 0.55, bx - 0.55, n_corner) + rng.uniform(-0.12, 0.12, n_corner)
    for x in xc:
        a = rng.uniform(0.22, 0.3) if hard else rng.uniform(0.18, 0.24)
        height = rng.uniform(0.32, 0.42) if hard else rng.uniform(0.26, 0.34)
        tilt = rng.choice([-1, 1]) * (rng.uniform(0.4, 0.7) if hard else rng.uniform(0.25, 0.5))
        _place_rock(h, xs, ys, origin, resolution, x, rng.uniform(-0.08, 0.08), a, a * rng.uniform(0.8, 1.0),
                    rng.uniform(0, np.pi), height, 5.0, tilt)
    h = _box_blur(h, 1)
    params = {"size": list(size), "testbed": [-bx, bx, -by, by], "start": [-bx - 0.9, 0.0, 0.0],
              "goal": [bx + 0.9, 0.0], "corners": [float(x) for x in xc]}
    if walls:
        wall = by + COURSE_WALL_GAP
        h[:, np.abs(ys) >= wall] = COURSE_WALL_HEIGHT
        params["walls"] = [-wall, wall]
    return Terrain(h.astype(np.float32), resolution, origin, kind=level, seed=int(seed), params=params)


def _box_blur(h, r):
    """Separable (2r+1)-cell mean filter with edge replication."""
    k = 2 * r + 1
    p = np.pad(h, r, mode="edge")
    c = np.cumsum(np.cumsum(p, 0), 1)
    c = np.pad(c, ((1, 0), (1, 0)))
    return (c[k:, k:] - c[:-k, k:] - c[k:, :-k] + c[:-k, :-k]) / (k * k)


def step(height: float, x_step: float = 0.0, size=(6.0, 3.0), resolution=DEFAULT_RESOLUTION) -> Terrain:
    """Flat ground with a step (or wall) of ``height`` metres for all x >= ``x_step``."""
    nx, ny, origin = _grid(size, resolution)
    xs = origin[0] + resolution * np.arange(nx)
    h = np.where(xs[:, None] >= x_step, height, 0.0) * np.ones((1, ny))
    return Terrain(h, resolution, origin, kind="step", params={"height": height, "x_step": x_step})


def slope(angle: float, axis: str = "y", size=(6.0, 3.0), resolution=DEFAULT_RESOLUTION) -> Terrain:
    """A plane rising at ``angle`` radians along +``axis`` (``"x"`` or ``"y"``), z = 0 at the centre."""
    nx, ny, origin = _grid(size, resolution)
    xs = origin[0] + resolution * np.arange(nx)
    ys = origin[1] + resolution * np.arange(ny)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    h = np.tan(angle) * (X if axis == "x" else Y)
    return Terrain(h, resolution, origin, kind="slope", params={"angle": angle, "axis": axis})


def make(kind: str, seed: int = 0, **kw) -> Terrain:
    """Generator by name (the CLI's ``--terrain``; ``tricky`` / ``hard``: navigation courses)."""
    if kind == "rocks":
        return rocks(seed, **kw)
    if kind in COURSES:
        return course(seed, kind, **kw)
    if kind == "planar":
        return planar(**kw)
    raise TerrainError(f"unknown terrain {kind!r}; choose from {', '.join(KINDS)}")


# The robot-centric map the shipped models take: 64 x 64 cells over 2.88 m (0.045 m cells),
# the real robot's extent at a resolution that fits CPU training (its own maps are 360 x
# 360 at 0.008 m). The simulator's sensor and a robot's node without a model read it here.
MAP_LENGTH = 2.88    # m, side
MAP_CELLS = 64


@dataclasses.dataclass(frozen=True, eq=False)
class ElevationMap:
    """A robot-centric, gravity-aligned elevation map, in the same layout as :class:`Terrain`.

    Attributes:
      heights: ``[n_x, n_y]`` float32 metres (world z), first index along +x; NaN = unknown.
      resolution: cell size, metres.
      center: world ``(x, y)`` of the map centre, metres. Cell ``[i, j]`` lies at
        ``center + (i - (n_x - 1) / 2, j - (n_y - 1) / 2) * resolution``.
      time: seconds (message stamp).
      frame_id: frame the map is expressed in (axes aligned with it).
    """

    heights: np.ndarray
    resolution: float
    center: tuple[float, float]
    time: float = 0.0
    frame_id: str = "odom"

    @property
    def origin(self) -> tuple[float, float]:
        """World ``(x, y)`` of cell ``[0, 0]``."""
        nx, ny = self.heights.shape
        return (self.center[0] - (nx - 1) / 2 * self.resolution,
                self.center[1] - (ny - 1) / 2 * self.resolution)


def fill_nearest(heights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unknown (NaN) cells of an elevation grid take the value of the nearest known cell
    (OpenCV's 5 x 5 distance transform: within 2% of Euclidean). Returns (filled, known).
    The data sets and the navigation planners fill maps with it."""
    import cv2  # only where maps are filled: not every importer of terrain needs OpenCV

    known = np.isfinite(heights)
    if known.all():
        return heights.astype(np.float32), known
    _, labels = cv2.distanceTransformWithLabels((~known).astype(np.uint8), cv2.DIST_L2, 5,
                                                labelType=cv2.DIST_LABEL_PIXEL)
    table = np.zeros(labels.max() + 1, np.float32)
    table[labels[known]] = heights[known]
    return table[labels], known
