"""Robot-centric elevation maps, as an onboard elevation mapper would publish them.

The map is gravity-aligned and axis-aligned with the ``odom`` frame, centred on the robot
with the centre snapped to whole cells (like elevation_mapping, which moves its map by
whole cells). What the robot has seen is remembered: every published cell comes from a
world-anchored memory that a depth camera at the front of the robot fills in. Cells the
camera never saw (hidden behind rocks, outside its field of view or range) are NaN.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

from taljax.geometry import matrix_from_euler
from taljax.terrain import MAP_CELLS, MAP_LENGTH, ElevationMap, Terrain


# Cells a side of a published map at most. The real robot's map is 360 x 360 (2.88 m at
# 0.008 m). What bounds it is ElevationMapper.observe's line-of-sight test, which holds
# [ray_samples, n, n] arrays (three float64 coordinates, two int64 indices, the heights
# looked up: about 45 B a cell and ray sample): one observation with the default 16 ray
# samples on a course took 0.1 s and 0.26 GiB peak at 360 a side, 1.1 s and 1.6 GiB at
# 1024, 5.1 s and 6.1 GiB at 2048 (the 2-core, 23 GiB development machine); 4096 would
# need about 24 GiB. Beyond it a typo in the resolution (1e-9 m) would ask for terabytes.
MAX_MAP_CELLS = 2048
# The same bound on the line-of-sight test for other numbers of ray samples: cells of the
# map times ray samples, at most what the largest map with the default 16 samples takes.
MAX_RAY_CELLS = MAX_MAP_CELLS ** 2 * 16
# Cells of the mapper's world-anchored memory at most (the terrain plus half a map around
# it, two float32 grids: truth and memory): 2**28 cells is 2 GiB, a 120 x 120 m terrain at
# the real robot's 0.008 m (15720 cells a side with the margin); the courses here are 10-20 m.
MAX_MEMORY_CELLS = 2 ** 28


@dataclasses.dataclass(frozen=True)
class MapConfig:
    """Elevation-map geometry and sensor model. Lengths in metres, angles in radians.

    Defaults give a 64 x 64 map of 2.88 m (the real robot's extent at a resolution that
    fits CPU training); the real robot's resolution is 0.008 m (360 x 360).
    """

    length: float = MAP_LENGTH
    resolution: float = MAP_LENGTH / MAP_CELLS        # 0.045 m
    rate_hz: float = 5.0
    noise_std: float = 0.005          # per-observation height noise
    smoothing_sigma: float = 0.0      # Gaussian smoothing of the published map, cells
    occlusion: bool = True            # False: every cell in the map is known
    camera_position: tuple[float, float, float] = (0.22, 0.0, 0.16)  # in base_link
    camera_fov: float = math.radians(87.0)   # horizontal, like a RealSense D435
    camera_range: float = 3.0
    ray_samples: int = 16             # points tested along each line of sight

    @property
    def cells(self) -> int:
        return int(round(self.length / self.resolution))

    def validate(self) -> None:
        """Raise ``ValueError`` (one line) if the geometry or sensor model is out of range:
        the map at least 4 and at most :data:`MAX_MAP_CELLS` cells a side (and its cells
        times ``ray_samples`` at most :data:`MAX_RAY_CELLS`), finite positive lengths and
        rate, non-negative noise and smoothing."""
        for f in ("length", "resolution", "rate_hz", "noise_std", "smoothing_sigma"):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not np.isfinite(v):
                raise ValueError(f"map {f} must be a finite number, got {v!r}")
        if not (self.resolution > 0 and self.length >= 4 * self.resolution):
            raise ValueError(f"map length {self.length} m must hold at least 4 cells of {self.resolution} m")
        if self.length / self.resolution > MAX_MAP_CELLS + 0.5:
            raise ValueError(f"map length {self.length} m at {self.resolution} m cells is "
                             f"{self.length / self.resolution:.4g} cells a side, above the limit of {MAX_MAP_CELLS} "
                             f"(the real robot's map is 360): use larger cells or a shorter map")
        if isinstance(self.ray_samples, bool) or not isinstance(self.ray_samples, (int, np.integer)) \
                or self.ray_samples < 1:
            raise ValueError(f"map ray_samples must be an integer >= 1, got {self.ray_samples!r}")
        if self.cells ** 2 * self.ray_samples > MAX_RAY_CELLS:
            raise ValueError(f"map of {self.cells} x {self.cells} cells with {self.ray_samples} ray samples is "
                             f"{self.cells ** 2 * self.ray_samples:.3g} line-of-sight tests an observation, above the "
                             f"limit of {MAX_RAY_CELLS:.3g}: fewer ray samples or larger cells")
        if self.rate_hz <= 0:
            raise ValueError("map rate must be positive")
        if self.noise_std < 0 or self.smoothing_sigma < 0:
            raise ValueError("noise and smoothing must be non-negative")


class ElevationMapper:
    """Turns the true terrain and the robot pose into published elevation maps."""

    def __init__(self, terrain: Terrain, config: MapConfig, rng: np.random.Generator):
        config.validate()
        self.terrain = terrain
        self.config = config
        self.rng = rng
        res = config.resolution
        x0, x1, y0, y1 = terrain.extent
        # World-anchored memory on the lattice of multiples of `res`, covering the terrain
        # plus half a map, so that any robot-centric window is a plain slice of it.
        pad = config.cells
        self._i0 = int(math.floor(x0 / res)) - pad
        self._j0 = int(math.floor(y0 / res)) - pad
        nx = int(math.ceil(x1 / res)) + pad - self._i0 + 1
        ny = int(math.ceil(y1 / res)) + pad - self._j0 + 1
        if nx * ny > MAX_MEMORY_CELLS:
            raise ValueError(f"the map memory over this terrain ({x1 - x0:g} x {y1 - y0:g} m) at {res} m cells "
                             f"would be {nx} x {ny} cells, above the limit of {MAX_MEMORY_CELLS} "
                             f"({_gib(8 * MAX_MEMORY_CELLS)} for truth and memory): use larger map cells")
        ix, jy = (self._i0 + np.arange(nx)) * res, (self._j0 + np.arange(ny)) * res
        self._truth = terrain.height_at(ix[:, None], jy[None, :]).astype(np.float32)
        self._memory = np.full((nx, ny), np.nan, np.float32)

    def reset(self) -> None:
        """Forget everything (a restarted mapper, e.g. after the robot is picked up)."""
        self._memory[:] = np.nan

    def observe(self, pose: np.ndarray, time: float) -> ElevationMap:
        """Take one camera observation at ``pose`` ``[6]`` and return the map around the robot."""
        cfg, res, n = self.config, self.config.resolution, self.config.cells
        ci = int(round(pose[0] / res)) - self._i0
        cj = int(round(pose[1] / res)) - self._j0
        a, b = ci - n // 2, cj - n // 2
        window = (slice(a, a + n), slice(b, b + n))
        truth = self._truth[window]
        if cfg.occlusion:
            seen = self._visible(pose, a, b)
        else:
            seen = np.ones_like(truth, bool)
        noisy = truth + cfg.noise_std * self.rng.standard_normal(truth.shape).astype(np.float32)
        mem = self._memory[window]
        mem[seen] = noisy[seen]
        out = mem.copy()
        if cfg.smoothing_sigma > 0:
            out = _nan_gaussian(out, cfg.smoothing_sigma)
        center = ((a + self._i0 + (n - 1) / 2) * res, (b + self._j0 + (n - 1) / 2) * res)
        return ElevationMap(out, res, center, time)

    def _visible(self, pose, a, b) -> np.ndarray:
        """``[n, n]`` cells of the window at memory offset (a, b) seen by the camera now."""
        cfg, res, n = self.config, self.config.resolution, self.config.cells
        x, y, z, roll, pitch, yaw = pose
        cam = np.array(cfg.camera_position)
        # Camera position in the world (the small effect of roll/pitch on it is kept).
        pc = np.array([x, y, z]) + matrix_from_euler(roll, pitch, yaw) @ cam
        gi = (a + self._i0 + np.arange(n)) * res
        gj = (b + self._j0 + np.arange(n)) * res
        X, Y = np.meshgrid(gi, gj, indexing="ij")
        dx, dy = X - pc[0], Y - pc[1]
        dist = np.hypot(dx, dy)
        bearing = np.arctan2(dy, dx) - yaw
        bearing = np.arctan2(np.sin(bearing), np.cos(bearing))
        in_view = (np.abs(bearing) <= cfg.camera_fov / 2) & (dist <= cfg.camera_range) & (dist > 0.05)
        # Line of sight: terrain along the ray must stay below it. Sample strictly between
        # camera and cell, against the true surface (memory lattice, nearest cell).
        zt = self._truth[a:a + n, b:b + n] + 0.02
        t = (np.arange(1, cfg.ray_samples + 1) / (cfg.ray_samples + 1))[:, None, None]
        px = pc[0] + t * dx
        py = pc[1] + t * dy
        pz = pc[2] + t * (zt - pc[2])
        ii = np.clip(np.rint(px / res).astype(np.int64) - self._i0, 0, self._truth.shape[0] - 1)
        jj = np.clip(np.rint(py / res).astype(np.int64) - self._j0, 0, self._truth.shape[1] - 1)
        blocked = (self._truth[ii, jj] > pz).any(axis=0)
        return in_view & ~blocked


def _gib(n: float) -> str:
    return f"{n / 2 ** 30:.3g} GiB"


def _nan_gaussian(h: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian smoothing that ignores NaN cells (normalised convolution) and keeps them NaN."""
    valid = np.isfinite(h)
    num = cv2.GaussianBlur(np.where(valid, h, 0.0).astype(np.float32), (0, 0), sigma)
    den = cv2.GaussianBlur(valid.astype(np.float32), (0, 0), sigma)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = num / den
    return np.where(valid, out, np.nan).astype(np.float32)
