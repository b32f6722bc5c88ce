import numpy as np
import pytest

from taljax import terrain as T

# float32 storage of heights of order 1 m.
FLOAT32_TOL = 1e-6


def test_grid_convention_and_bilinear_exact_on_plane():
    # A plane z = 0.2 x - 0.1 y + 0.05: bilinear interpolation reproduces it exactly.
    t = T.Terrain(np.zeros((5, 4)), 0.5, (-1.0, -0.75))
    X, Y = np.meshgrid(t.xs(), t.ys(), indexing="ij")
    t = T.Terrain(0.2 * X - 0.1 * Y + 0.05, 0.5, (-1.0, -0.75))
    assert t.heights.shape == (5, 4)  # [nx, ny]: first index along +x
    assert t.extent == (-1.0, 1.0, -0.75, 0.75)
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-1, 1, 100), rng.uniform(-0.75, 0.75, 100)
    assert np.allclose(t.height_at(x, y), 0.2 * x - 0.1 * y + 0.05, atol=FLOAT32_TOL)
    # Outside the grid: the edge value continues.
    assert t.height_at(5.0, 0.0) == pytest.approx(t.height_at(1.0, 0.0), abs=FLOAT32_TOL)


def test_rocks_layout_properties():
    t = T.rocks(seed=7)
    x0, x1, y0, y1 = t.params["testbed"]
    assert (x1 - x0, y1 - y0) == pytest.approx(T.TESTBED_SIZE)
    X, Y = np.meshgrid(t.xs(), t.ys(), indexing="ij")
    inside = (X >= x0) & (X <= x1) & (Y >= y0) & (Y <= y1)
    h = t.heights
    assert h.max() <= 0.6 + FLOAT32_TOL
    assert h[inside].max() > 0.4                   # boulders as large as the robot
    assert (h[inside] > 0.02).mean() > 0.6         # a packed testbed, not a few stones
    far = (np.abs(X) > x1 + 0.3) | (np.abs(Y) > y1 + 0.3)
    assert np.abs(h[far]).max() < FLOAT32_TOL       # flat approach area
    # Steep faces exist: local slopes beyond 60 degrees.
    gx = np.abs(np.diff(h, axis=0)) / t.resolution
    assert (gx > np.tan(np.radians(60))).sum() > 100


def test_rocks_seeds_shuffle_and_repeat():
    a, b, c = T.rocks(1), T.rocks(1), T.rocks(2)
    assert np.array_equal(a.heights, b.heights)
    x0, x1, y0, y1 = a.params["testbed"]
    X, Y = np.meshgrid(a.xs(), a.ys(), indexing="ij")
    inside = (X >= x0) & (X <= x1) & (Y >= y0) & (Y <= y1)
    # A new layout: heights on the testbed differ by about the rocks' own size.
    assert np.abs(a.heights - c.heights)[inside].mean() > 0.1


def test_save_load_round_trip(tmp_path):
    t = T.rocks(3)
    p = tmp_path / "t.npz"
    t.save(p)
    u = T.Terrain.load(p)
    assert np.array_equal(u.heights, t.heights)
    assert (u.resolution, u.origin, u.kind, u.seed, u.params) == (t.resolution, t.origin, t.kind, t.seed, t.params)
    assert [f.name for f in tmp_path.iterdir()] == ["t.npz"]  # no temp file left


def test_load_bad_files(tmp_path):
    with pytest.raises(T.TerrainError, match="no such file"):
        T.Terrain.load(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(T.TerrainError, match="not a readable terrain file"):
        T.Terrain.load(tmp_path / "junk.npz")
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(T.TerrainError, match="missing"):
        T.Terrain.load(tmp_path / "other.npz")


def test_bad_terrain_input():
    with pytest.raises(T.TerrainError, match="NaN"):
        T.Terrain(np.full((3, 3), np.nan), 0.1, (0, 0))
    with pytest.raises(T.TerrainError, match="unknown terrain"):
        T.make("moon")
    with pytest.raises(T.TerrainError, match="resolution"):
        T.Terrain(np.zeros((3, 3)), 0.0, (0, 0))


def test_saved_file_has_normal_permissions(tmp_path):
    import os
    import stat

    T.planar(size=(1.0, 1.0)).save(tmp_path / "p.npz")
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE(os.stat(tmp_path / "p.npz").st_mode) == 0o666 & ~mask  # not tempfile's 0600


def test_course_walls_close_the_testbed_and_leave_the_rocks_alone():
    """Navigation courses are walled along their whole length, COURSE_WALL_GAP beside the
    testbed, so the goal can only be reached across the rocks; inside the walls the
    heights are exactly the unwalled course's, and recorded course bags use that."""
    from taljax import record

    for seed, level in ((1, "tricky"), (1000, "hard")):
        walled, bare = T.course(seed, level), T.course(seed, level, walls=False)
        ys = walled.origin[1] + walled.resolution * np.arange(walled.heights.shape[1])
        wall = walled.params["testbed"][3] + T.COURSE_WALL_GAP
        assert walled.params["walls"] == [-wall, wall] and "walls" not in bare.params
        out = np.abs(ys) >= wall
        assert np.all(walled.heights[:, out] == np.float32(T.COURSE_WALL_HEIGHT))
        np.testing.assert_array_equal(walled.heights[:, ~out], bare.heights[:, ~out])
        assert np.any(bare.heights[:, out] < T.COURSE_WALL_HEIGHT)      # the walls are new
        for x, y in (walled.params["start"][:2], walled.params["goal"]):
            assert abs(y) < wall - 0.3 and walled.height_at(x, y) == 0.0  # flat, inside the walls
    spec = record.preset("courses", 0)[0]
    got = record.make_terrain(spec)
    assert "walls" not in got.params
    np.testing.assert_array_equal(got.heights, T.course(spec.terrain_seed, spec.terrain, walls=False).heights)
