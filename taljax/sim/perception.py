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
from taljax.terrain import ElevationMap, Terrain


@dataclasses.dataclass(frozen=True)
class MapConfig:
    """Elevation-map geometry and sensor model. Lengths in metres, angles in radians.

    Defaults give a 64 x 64 map of 2.88 m (the real robot's extent at a resolution that
    fits CPU training); the real robot's resolution is 0.008 m (360 x 360).
    """

    length: float = 2.88
    resolution: float = 0.045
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
        if not (self.resolution > 0 and self.length >= 4 * self.resolution):
            raise ValueError(f"map length {self.length} m must hold at least 4 cells of {self.resolution} m")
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


def _nan_gaussian(h: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian smoothing that ignores NaN cells (normalised convolution) and keeps them NaN."""
    valid = np.isfinite(h)
    num = cv2.GaussianBlur(np.where(valid, h, 0.0).astype(np.float32), (0, 0), sigma)
    den = cv2.GaussianBlur(valid.astype(np.float32), (0, 0), sigma)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = num / den
    return np.where(valid, out, np.nan).astype(np.float32)
