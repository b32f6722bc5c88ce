"""The terrain patch under the robot's footprint: OpenCV (data building) and JAX (rollouts).

Geometry (written once, shared by both extractors):

* A map is ``heights[i, j]`` with i along +x (:mod:`taljax.terrain`); in the map frame
  (origin at the map centre, axes of ``odom``) cell ``[i, j]`` lies at
  ``((i - (n_x - 1) / 2) * res, (j - (n_y - 1) / 2) * res)``.
* A query pose ``(x, y, yaw)`` is in the map frame. Patch cell ``[a, b]`` is the body-frame
  point ``u = (a - (n_l - 1) / 2) * res`` forward, ``v = (b - (n_w - 1) / 2) * res`` left:
  the first patch index runs along the heading, the second to the left, centred on the
  pose. Shape ``[n_l, n_w]`` = footprint length x width at map resolution.
* Between cells the surface is bilinear; beyond the map edge it continues with the edge
  value (``BORDER_REPLICATE``).

The two extractors agree to float32 rounding (tests check 1e-4 m).
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import jax.numpy as jnp
import numpy as np

# The paper's footprint area is 0.24 m^2.
FOOTPRINT = (0.6, 0.4)


@dataclasses.dataclass(frozen=True)
class PatchGeometry:
    """Footprint size (metres) and the map resolution it is sampled at."""

    resolution: float
    length: float = FOOTPRINT[0]
    width: float = FOOTPRINT[1]

    @classmethod
    def of_shape(cls, resolution: float, shape) -> "PatchGeometry":
        """The geometry whose :attr:`shape` is ``shape`` at ``resolution`` (models store the shape)."""
        return cls(resolution, shape[0] * resolution, shape[1] * resolution)

    @property
    def shape(self) -> tuple[int, int]:
        """``(n_l, n_w)``: cells along the heading and to the left."""
        return (max(2, int(round(self.length / self.resolution))), max(2, int(round(self.width / self.resolution))))

    @property
    def half_diagonal(self) -> float:
        """Radius (m) that contains the footprint at any yaw."""
        n_l, n_w = self.shape
        return 0.5 * math.hypot((n_l - 1) * self.resolution, (n_w - 1) * self.resolution)


def _source_coords(map_shape, geom: PatchGeometry, x, y, yaw, xp):
    """Fractional map indices ``(fi, fj)``, each ``[n_l, n_w]``, of the patch cells."""
    n_l, n_w = geom.shape
    res = geom.resolution
    a = xp.arange(n_l, dtype=xp.float32)[:, None] - (n_l - 1) / 2
    b = xp.arange(n_w, dtype=xp.float32)[None, :] - (n_w - 1) / 2
    c, s = xp.cos(yaw), xp.sin(yaw)
    fi = x / res + (map_shape[0] - 1) / 2 + c * a - s * b
    fj = y / res + (map_shape[1] - 1) / 2 + s * a + c * b
    return fi, fj


def extract_patch_cv2(heights: np.ndarray, geom: PatchGeometry, x: float, y: float, yaw: float) -> np.ndarray:
    """Footprint patch ``[n_l, n_w]`` (metres) of a NaN-free map at map-frame pose, via ``cv2.warpAffine``."""
    n_l, n_w = geom.shape
    nx, ny = heights.shape
    res = geom.resolution
    c, s = math.cos(yaw), math.sin(yaw)
    ca, cb = (n_l - 1) / 2, (n_w - 1) / 2
    i0 = x / res + (nx - 1) / 2
    j0 = y / res + (ny - 1) / 2
    # cv2 images are [row, col] = [i, j]; with WARP_INVERSE_MAP, M maps destination
    # (col b, row a) to source (col j, row i).
    m = np.array([[c, s, j0 - s * ca - c * cb],
                  [-s, c, i0 - c * ca + s * cb]], dtype=np.float64)
    return cv2.warpAffine(np.ascontiguousarray(heights, np.float32), m, (n_w, n_l),
                          flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)


def _bilinear(heights, fi, fj):
    """JAX: bilinear heights at fractional indices (edge value beyond the map)."""
    nx, ny = heights.shape
    fi = jnp.clip(fi, 0.0, nx - 1.0)
    fj = jnp.clip(fj, 0.0, ny - 1.0)
    i0 = jnp.clip(jnp.floor(fi).astype(jnp.int32), 0, nx - 2)
    j0 = jnp.clip(jnp.floor(fj).astype(jnp.int32), 0, ny - 2)
    ti, tj = fi - i0, fj - j0
    h00 = heights[i0, j0]
    h10 = heights[i0 + 1, j0]
    h01 = heights[i0, j0 + 1]
    h11 = heights[i0 + 1, j0 + 1]
    return (1 - ti) * (1 - tj) * h00 + ti * (1 - tj) * h10 + (1 - ti) * tj * h01 + ti * tj * h11


def extract_patch(heights, geom: PatchGeometry, pose):
    """JAX: footprint patch ``[n_l, n_w]`` of ``heights`` ``[n_x, n_y]`` at ``pose = (x, y, yaw)``.

    Pure and jittable (``geom`` static); ``vmap`` over poses or maps as needed.
    """
    heights = jnp.asarray(heights)
    fi, fj = _source_coords(heights.shape, geom, pose[0], pose[1], pose[2], jnp)
    return _bilinear(heights, fi, fj)


def map_height(heights, resolution: float, xy):
    """JAX: height (m) of ``heights`` ``[n_x, n_y]`` at map-frame point(s) ``xy`` ``[..., 2]``.

    Same geometry as the patches (cell centres, bilinear, edge value beyond the map).
    """
    heights = jnp.asarray(heights)
    nx, ny = heights.shape
    fi = xy[..., 0] / resolution + (nx - 1) / 2
    fj = xy[..., 1] / resolution + (ny - 1) / 2
    return _bilinear(heights, fi, fj)


def footprint_points(geom: PatchGeometry, x: float, y: float, yaw: float) -> tuple[np.ndarray, np.ndarray]:
    """Map-frame ``(X, Y)`` ``[n_l, n_w]`` of the patch cells (for checks against terrain)."""
    fi, fj = _source_coords((1, 1), geom, x, y, yaw, np)
    return fi * geom.resolution, fj * geom.resolution
