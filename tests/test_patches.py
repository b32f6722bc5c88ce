"""Footprint patches: the OpenCV and JAX extractors against each other and the terrain."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from taljax import terrain as T
from taljax.patches import FOOTPRINT, PatchGeometry, extract_patch, extract_patch_cv2, footprint_points

# The bound between the two extractors (float32 arithmetic gives ~3e-6 m).
EXTRACTORS_TOL = 1e-4
GEOM = PatchGeometry(0.045)


def test_geometry():
    assert GEOM.shape == (13, 9)
    assert FOOTPRINT[0] * FOOTPRINT[1] == pytest.approx(0.24)       # the paper's 0.24 m^2
    X, Y = footprint_points(GEOM, 0.0, 0.0, 0.0)
    assert X[0, 0] == pytest.approx(-0.27) and X[-1, 0] == pytest.approx(0.27)   # first index forward
    assert Y[0, 0] == pytest.approx(-0.18) and Y[0, -1] == pytest.approx(0.18)   # second index left
    Xr, Yr = footprint_points(GEOM, 0.0, 0.0, math.pi / 2)                        # facing +y
    assert np.allclose(Yr, X, atol=1e-6) and np.allclose(Xr, -Y, atol=1e-6)


def test_jax_matches_opencv_on_random_maps_and_poses():
    rng = np.random.default_rng(0)
    f = jax.jit(jax.vmap(lambda h, p: extract_patch(h, GEOM, p)))
    maps = (0.3 * rng.standard_normal((20, 64, 64))).astype(np.float32)
    poses = np.stack([rng.uniform(-1.0, 1.0, 20), rng.uniform(-1.0, 1.0, 20), rng.uniform(-np.pi, np.pi, 20)], 1)
    got = np.asarray(f(jnp.asarray(maps), jnp.asarray(poses, jnp.float32)))
    ref = np.stack([extract_patch_cv2(m, GEOM, *p) for m, p in zip(maps, poses)])
    assert got.shape == (20, 13, 9)
    assert np.abs(got - ref).max() < EXTRACTORS_TOL


def test_both_match_the_terrain_sampled_directly():
    # A map sampled from a known terrain; bilinear of a plane is exact, so both extractors
    # must reproduce the terrain under the footprint.
    ramp = T.slope(math.radians(15), axis="y")
    n, res = 64, 0.045
    c = (0.4, -0.3)
    k = (np.arange(n) - (n - 1) / 2) * res
    heights = ramp.height_at(c[0] + k[:, None], c[1] + k[None, :]).astype(np.float32)
    for pose in [(0.2, -0.1, 0.4), (-0.7, 0.5, -2.0), (0.0, 0.0, math.pi)]:
        X, Y = footprint_points(GEOM, *pose)
        truth = ramp.height_at(X + c[0], Y + c[1])
        assert np.abs(extract_patch_cv2(heights, GEOM, *pose) - truth).max() < EXTRACTORS_TOL
        assert np.abs(np.asarray(extract_patch(heights, GEOM, jnp.array(pose))) - truth).max() < EXTRACTORS_TOL


def test_edge_continues_with_the_edge_value():
    h = np.tile(np.arange(64, dtype=np.float32)[:, None], (1, 64))  # value = row index
    far = (5.0, 0.0, 0.0)  # entirely beyond +x edge
    assert np.allclose(extract_patch_cv2(h, GEOM, *far), 63.0)
    assert np.allclose(np.asarray(extract_patch(h, GEOM, jnp.array(far))), 63.0)
