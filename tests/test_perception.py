"""Elevation maps: geometry, orientation, occlusion behind rocks, memory, noise."""

import dataclasses
import math

import numpy as np
import pytest

from taljax import terrain as T
from taljax.sim.perception import ElevationMapper, MapConfig

# The mapper samples the terrain with the same bilinear rule; float32 storage only.
EXACT_TOL = 1e-5
# Sample std of 4096 Gaussian draws is within ~1.1% (1 sigma) of the truth; allow 8%.
NOISE_STD_REL_TOL = 0.08

CLEAN = MapConfig(noise_std=0.0, occlusion=False)


def _pose(x=0.0, y=0.0, yaw=0.0, z=0.06):
    return np.array([x, y, z, 0.0, 0.0, yaw])


def _cells(emap):
    nx, ny = emap.heights.shape
    x0, y0 = emap.origin
    X, Y = np.meshgrid(x0 + emap.resolution * np.arange(nx), y0 + emap.resolution * np.arange(ny), indexing="ij")
    return X, Y


def test_map_geometry_defaults():
    cfg = MapConfig()
    assert cfg.cells == 64 and cfg.cells * cfg.resolution == pytest.approx(2.88)
    m = ElevationMapper(T.planar(), CLEAN, np.random.default_rng(0)).observe(_pose(0.51, -0.33), 1.5)
    assert m.heights.shape == (64, 64) and m.time == 1.5 and m.frame_id == "odom"
    # Robot-centric: centred on the robot, snapped to whole cells.
    assert abs(m.center[0] - 0.51) <= cfg.resolution and abs(m.center[1] + 0.33) <= cfg.resolution
    assert np.allclose(np.array(m.center) / cfg.resolution % 1.0, 0.5, atol=1e-9)  # even cell count


def test_map_orientation_on_ramp():
    ramp = T.slope(math.radians(10), axis="x")
    m = ElevationMapper(ramp, CLEAN, np.random.default_rng(0)).observe(_pose(0.3, 0.2), 0.0)
    X, Y = _cells(m)
    assert np.allclose(m.heights, ramp.height_at(X, Y), atol=EXACT_TOL)
    assert np.all(np.diff(m.heights, axis=0) > 0)           # first index along +x: rising
    assert np.allclose(np.diff(m.heights, axis=1), 0.0, atol=EXACT_TOL)


def test_occlusion_behind_a_wall_and_outside_the_view():
    wall = T.step(0.30, x_step=0.6)  # a 0.3 m wall 0.6 m ahead, taller than the camera
    mapper = ElevationMapper(wall, dataclasses.replace(CLEAN, occlusion=True), np.random.default_rng(0))
    m = mapper.observe(_pose(0.0, 0.0), 0.0)
    X, Y = _cells(m)
    known = np.isfinite(m.heights)
    ahead = (X > 0.35) & (X < 0.55) & (np.abs(Y) < 0.1)
    behind_wall = X > 0.8  # past the first row, which the camera sees at a grazing angle
    behind_robot = X < -0.2
    assert known[ahead].all()
    assert not known[behind_wall].any()       # hidden by the wall
    assert not known[behind_robot].any()      # never in the camera's view
    assert np.allclose(m.heights[known], wall.height_at(X, Y)[known], atol=EXACT_TOL)


def test_memory_keeps_what_was_seen_until_reset():
    mapper = ElevationMapper(T.planar(), dataclasses.replace(CLEAN, occlusion=True), np.random.default_rng(0))
    first = mapper.observe(_pose(yaw=0.0), 0.0)
    X, _ = _cells(first)
    ahead = np.isfinite(first.heights) & (X > 0.5)
    assert ahead.sum() > 100
    turned = mapper.observe(_pose(yaw=math.pi), 0.2)
    assert np.isfinite(turned.heights[ahead]).all()      # still remembered
    assert (np.isfinite(turned.heights) & (X < -0.5)).sum() > 100  # and now the other side
    mapper.reset()
    again = mapper.observe(_pose(yaw=math.pi), 0.4)
    assert not np.isfinite(again.heights[ahead]).any()


def test_noise_has_the_configured_std_and_smoothing_reduces_it():
    cfg = dataclasses.replace(CLEAN, noise_std=0.01)
    m = ElevationMapper(T.planar(), cfg, np.random.default_rng(1)).observe(_pose(), 0.0)
    assert m.heights.std() == pytest.approx(0.01, rel=NOISE_STD_REL_TOL)
    assert abs(m.heights.mean()) < 4 * 0.01 / 64  # 4 sigma of the mean of 4096 draws
    smooth = ElevationMapper(T.planar(), dataclasses.replace(cfg, smoothing_sigma=1.0),
                             np.random.default_rng(1)).observe(_pose(), 0.0)
    assert smooth.heights.std() < 0.5 * m.heights.std()


def test_bad_config():
    with pytest.raises(ValueError, match="at least 4 cells"):
        ElevationMapper(T.planar(), MapConfig(length=0.1), np.random.default_rng(0))


def test_the_map_geometry_is_written_once_and_is_the_shipped_models():
    """The simulator's sensor and a model-free node take the map geometry from
    :mod:`taljax.terrain`; the shipped checkpoints were trained on exactly it."""
    from taljax import checkpoint

    assert (MapConfig().cells, MapConfig().length) == (T.MAP_CELLS, T.MAP_LENGTH)
    for name in ("tal_fast", "wmvct", "explicit", "bc"):
        cfg = checkpoint.load(checkpoint.default_path(name)).config
        assert cfg.map_cells == T.MAP_CELLS and math.isclose(cfg.map_length, T.MAP_LENGTH), name
