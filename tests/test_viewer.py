"""The browser view: mesh geometry, a busy port, bad input, and an end-to-end check in a
real headless Chromium during a short TAL-MPPI episode (screenshots in test-artifacts/)."""

import os
import pathlib
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from taljax import terrain as T
from taljax import viewer

sys.path.insert(0, os.path.dirname(__file__))
from _browser import CHROMIUM, Browser, free_port  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
ARTIFACTS = ROOT / "test-artifacts"
# CI installs Chromium and sets this: there the browser test must run, never skip.
REQUIRE_BROWSER = os.environ.get("TALJAX_REQUIRE_BROWSER") == "1"


def test_terrain_mesh_geometry():
    ter = T.Terrain(np.array([[0.0, 1.0], [2.0, 3.0], [4.0, 5.0]], np.float32), 0.5, (1.0, -1.0))
    v, f, fh = viewer.terrain_mesh(ter)
    assert v.shape == (6, 3) and f.shape == (4, 3)
    assert np.allclose(v[:, 0], [1.0, 1.0, 1.5, 1.5, 2.0, 2.0]) and np.allclose(v[:, 1], [-1, -0.5] * 3)
    assert np.allclose(v[:, 2], ter.heights.ravel())
    # Every face is a right triangle of half a cell: area 0.125 m^2 in the x-y plane.
    p = v[f][:, :, :2]
    d1, d2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    area = 0.5 * np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0])
    assert np.allclose(area, 0.125)
    c = viewer.height_colors(np.array([-1.0, 0.0, 1.0, 9.0]), 0.0, 1.0)
    assert c.dtype == np.uint8 and (c[0] == c[1]).all() and (c[2] == c[3]).all() and (c[2] == 245).all()


def test_busy_port_moves_to_the_next(capsys):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        busy = s.getsockname()[1]
        v = viewer.Viewer(port=busy, controls=False)
        try:
            assert v.port != busy
            assert f"port {busy} is busy, using {v.port}" in capsys.readouterr().out
        finally:
            v.close()


def test_step_lets_one_paused_tick_through_and_nothing_while_driving():
    v = viewer.Viewer(port=free_port(), quiet=True)
    try:
        v.request_step()                                    # driving: not held over to a pause
        v.gui["pause"].value = True
        done = threading.Event()
        th = threading.Thread(target=lambda: (v.wait_if_paused(poll=0.01), done.set()), daemon=True)
        th.start()
        assert not done.wait(0.3) and v.held == 1           # the stale press did not release it
        v.request_step()
        assert done.wait(10.0)
        v.gui["pause"].value = False
        v.wait_if_paused()                                  # not paused: returns, holds nothing
        assert v.held == 1
    finally:
        v.close()


def test_rollouts_redraw_in_place_best_first():
    from taljax import mppi

    K, H = 50, 8
    rng = np.random.default_rng(0)

    def info(shift):
        ro = rng.normal(size=(K, H, 6)).astype(np.float32) + shift
        costs = rng.permutation(K).astype(np.float32)
        costs[3] = np.nan                                   # a diverged sample is never drawn
        return mppi.PlanInfo(ro, np.zeros((K, H, 2)), costs, np.zeros(K), ro[0], ro[1], np.zeros((H, 2))), ro, costs

    v = viewer.Viewer(port=free_port(), quiet=True, controls=False)
    try:
        i1, _, _ = info(0.0)
        v.show_rollouts(i1, best_n=10)
        h = v._lines["/rollouts"]
        i2, ro, costs = info(5.0)
        v.show_rollouts(i2, best_n=10)
        assert v._lines["/rollouts"] is h                    # the same scene node, new arrays
        best = np.argsort(np.where(np.isfinite(costs), costs, np.inf))[:10]
        expect = np.stack([ro[best, :-1, :3], ro[best, 1:, :3]], 2).reshape(-1, 2, 3)
        assert np.array_equal(np.asarray(h.points), expect)
        assert np.asarray(h.colors).shape == expect.shape
        v.show_rollouts(i2, best_n=K)                        # more segments: still one node
        assert v._lines["/rollouts"] is h and len(h.points) == (K - 1) * (H - 1)
    finally:
        v.close()


def test_view_bad_input(tmp_path):
    exe = [sys.executable, "-m", "taljax", "view"]
    bad = tmp_path / "t.npz"
    bad.write_text("nope")
    r = subprocess.run(exe + ["--terrain", str(bad)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "cannot load the terrain" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    from taljax.bag import BagWriter

    path = tmp_path / "nomaps.mcap"
    with BagWriter(str(path)) as w:
        w.event(0.0, {"event": "start"})
    r = subprocess.run(exe + ["--bag", str(path)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    r = subprocess.run(exe + ["--bag", str(tmp_path / "missing.mcap")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "no such bag" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = subprocess.run([sys.executable, "-m", "taljax", "demo", "--planner", "nope"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and "unknown demo planner" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def _pixels(path):
    import cv2

    return cv2.imread(str(path))[:, :, ::-1].astype(int)   # RGB


PIXEL_DIFF = 30         # of 255 per channel: well above JPEG-free PNG noise, below any drawn object
STILL_PX = 20           # pixels two screenshots of a paused, fully drawn frame may differ by (cursor, AA)
SETTLE_S = 30.0         # the longest a frame may take to settle before the test gives up
WAIT_S = 120.0          # the longest the episode may take to reach a paused tick (first compile included)
STEPS = 10              # ticks stepped through before the screenshots: 1 s driven, still in view


def _changed_px(a, b) -> int:
    return int(np.sum(np.any(np.abs(a - b) > PIXEL_DIFF, axis=-1)))


def _changed(a, b) -> float:
    return _changed_px(a, b) / (a.shape[0] * a.shape[1])


def _settle(browser, path, done) -> None:
    """Screenshot to ``path`` until ``done(pixels)`` holds for two screenshots in a row that
    agree to ``STILL_PX`` (the frame is drawn and still), or ``SETTLE_S``; the last one stays."""
    t_end = time.monotonic() + SETTLE_S
    prev = None
    time.sleep(1.0)
    while True:
        browser.screenshot(path)
        px = _pixels(path)
        if done(px) and prev is not None and _changed_px(px, prev) <= STILL_PX or time.monotonic() > t_end:
            return
        prev = px
        time.sleep(1.0)


def _wait(cond, what: str) -> None:
    """Poll until ``cond()`` holds; the deadline only guards against a hang, and what is
    asserted is the event, never how long it took."""
    t_end = time.monotonic() + WAIT_S
    while not cond() and time.monotonic() < t_end:
        time.sleep(0.01)
    assert cond(), f"never happened: {what}"


@pytest.mark.skipif(CHROMIUM is None and not REQUIRE_BROWSER, reason="no Chromium on this machine")
def test_browser_sees_terrain_and_rollouts_during_an_episode():
    assert CHROMIUM is not None, "CI must install chromium (TALJAX_REQUIRE_BROWSER=1)"
    ARTIFACTS.mkdir(exist_ok=True)
    v = viewer.Viewer(port=free_port(), quiet=True)
    v.look(position=(-1.9, -1.0, 2.0), look_at=(-1.8, 0.1, 0.0))   # above the start, rocks ahead
    browser = Browser(v.url)
    try:
        assert v.wait_for_client(30.0), "the page never connected"
        time.sleep(2.0)                                   # first frame of the empty scene
        browser.screenshot(ARTIFACTS / "viewer_empty.png")
        log = []
        # Paused from the start, the episode is at the same simulated time whatever this
        # machine's speed: every tick draws, then waits for Step.
        v.gui["pause"].value = True
        th = threading.Thread(target=viewer.run_demo, kwargs=dict(viewer=v, seed=1000, time_limit=5.0,
                                                                    out=log.append), daemon=True)
        th.start()
        _wait(lambda: v.held >= 1 or not th.is_alive(), "the first paused tick")
        for k in range(STEPS):
            v.request_step()                              # what the GUI's Step button does
            _wait(lambda: v.held >= k + 2 or not th.is_alive(), f"paused tick {k + 2}")
        assert th.is_alive(), log
        n_paused = v.updates
        # A software renderer on a loaded machine can take seconds over a new mesh (shader
        # compiles in SwiftShader): screenshot until the frame settles, with a deadline.
        empty = _pixels(ARTIFACTS / "viewer_empty.png")
        _settle(browser, ARTIFACTS / "viewer_demo.png", lambda px: _changed(px, empty) > 0.2)
        scene = _pixels(ARTIFACTS / "viewer_demo.png")
        v.gui["show_rollouts"].value = False              # the GUI hides the rollouts...
        v._toggle_rollouts()                              # (server-side value changes do not fire on_update)
        _settle(browser, ARTIFACTS / "viewer_no_rollouts.png", lambda px: _changed_px(px, scene) > 300)
        assert v.updates == n_paused and v.held == STEPS + 1   # paused: nothing moved meanwhile
        v.gui["show_rollouts"].value = True
        v.gui["pause"].value = False
        th.join(WAIT_S)
        assert not th.is_alive()
    finally:
        browser.close()
        v.close()
    hidden = _pixels(ARTIFACTS / "viewer_no_rollouts.png")
    changed = _changed(scene, empty)
    assert changed > 0.2, f"only {changed:.1%} of the pixels changed: no terrain drawn"
    # Pixels that only the rollouts and the chosen plan explain (the frame is paused).
    rollout_px = _changed_px(scene, hidden)
    assert rollout_px > 300, f"rollouts cover only {rollout_px} pixels"
    assert v.clients_seen >= 1
    assert any("success" in line or "after" in line for line in log), log
