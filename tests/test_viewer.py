"""The browser view: mesh geometry, a busy port, bad input, and an end-to-end check in a
real headless Chromium during a short TAL-MPPI episode (screenshots in test-artifacts/)."""

import json
import os
import pathlib
import shutil
import socket
import sys
import threading
import time

import numpy as np
import pytest

from taljax import geometry
from taljax import terrain as T
from taljax import viewer
from taljax.viewer import scene
from taljax.viewer.episode import QUIET_CSS
from taljax.viewer.timeline import Timeline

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


FLOAT32_M = 1e-6    # m: two float32 additions of a lift at a few metres differ by an ulp or two


def test_rollouts_redraw_in_place_best_first_and_thicker():
    from taljax import mppi

    K, H, N = 50, 8, 30
    rng = np.random.default_rng(0)

    def info(shift):
        ro = rng.normal(size=(K, H, 6)).astype(np.float32) + shift
        costs = rng.permutation(K).astype(np.float32)
        costs[3] = np.nan                                   # a diverged sample is never drawn
        return mppi.PlanInfo(ro, np.zeros((K, H, 2)), costs, np.zeros(K), ro[0], ro[1], np.zeros((H, 2))), ro, costs

    def segs(paths):
        return np.stack([paths[:, :-1], paths[:, 1:]], 2).reshape(-1, 2, 3) + np.float32((0, 0, scene.PATH_LIFT))

    v = viewer.Viewer(port=free_port(), quiet=True, controls=False)
    try:
        i1, _, _ = info(0.0)
        v.show_rollouts(i1, best_n=N)
        best_h, rest_h = v._lines["/rollouts_best"], v._lines["/rollouts"]
        i2, ro, costs = info(5.0)
        v.show_rollouts(i2, best_n=N)
        assert v._lines["/rollouts_best"] is best_h and v._lines["/rollouts"] is rest_h   # same nodes, new arrays
        order = np.argsort(np.where(np.isfinite(costs), costs, np.inf))[:N]
        k = scene.BEST_THICK
        assert np.array_equal(np.asarray(best_h.points), segs(ro[order[:k], :, :3]))
        assert np.array_equal(np.asarray(rest_h.points), segs(ro[order[k:], :, :3]))
        assert best_h.thickness > rest_h.thickness
        # Cheapest green, costliest red, by rank; the chosen plan in blue, thickest of all.
        col = np.asarray(best_h.colors)
        assert tuple(col[0, 0]) == (40, 200, 60) and tuple(np.asarray(rest_h.colors)[-1, 0]) == (230, 40, 40)
        plan = v._lines["/plan"]
        lift = np.float32((0, 0, scene.PLAN_LIFT - scene.PATH_LIFT))
        assert np.allclose(np.asarray(plan.points), segs(ro[1:2, :, :3]) + lift, atol=FLOAT32_M)
        assert tuple(np.asarray(plan.colors)[0, 0]) == scene.PLAN_BLUE
    finally:
        v.close()


def test_timeline_records_ticks_speed_chase_and_plans():
    tl = Timeline(0.1)
    # Straight at 0.5 m/s heading 30 deg, the last tick turning to 60 deg.
    yaw = np.radians([30, 30, 30, 30, 30, 60])
    for i, y in enumerate(yaw):
        d = 0.05 * i
        tl.append(0.1 * i, [d * np.cos(np.radians(30)), d * np.sin(np.radians(30)), 0.1, 0.2, -0.1, y], 0.04)
    s = tl.series()
    assert np.allclose(s["speed"][1:], 0.5) and s["speed"][0] == 0.0
    assert np.allclose(s["plan_hz"], 25.0) and np.allclose(s["roll"], np.degrees(0.2))
    assert np.allclose(s["pitch"], np.degrees(0.1)) and np.all(np.isnan(s["best_cost"]))
    centre, heading = tl.chase(5)
    # The mean heading of the last CHASE_TICKS (5) ticks: four at 30 deg and one at 60 deg.
    expect = np.arctan2(4 * np.sin(np.radians(30)) + np.sin(np.radians(60)),
                        4 * np.cos(np.radians(30)) + np.cos(np.radians(60)))
    assert np.isclose(heading, expect) and np.allclose(centre, tl[5].pose[:3])
    assert tl.trail(5, 3).shape == (3, 3) and np.allclose(tl.trail(5, 3)[-1], tl[5].pose[:3])
    # The chase transform takes the centre to the origin and the heading to +x.
    pos, wxyz = viewer.chase_transform(centre, heading)
    R = geometry.matrix_from_quat(np.asarray(wxyz))
    assert np.allclose(R @ centre + pos, 0.0, atol=1e-12)
    assert np.allclose(R @ [np.cos(heading), np.sin(heading), 0.0], [1.0, 0.0, 0.0])
    # A WMVCT plan (arcs, costs, best): cheapest first, the non-finite one dropped.
    arcs = np.arange(4 * 3 * 6, dtype=np.float32).reshape(4, 3, 6)
    pf = viewer.plan_frame({"arcs": arcs, "costs": np.array([3.0, np.nan, 1.0, 2.0]), "best": 2})
    assert np.array_equal(pf.costs, [1.0, 2.0, 3.0]) and np.array_equal(pf.paths, arcs[[2, 3, 0], :, :3])
    assert np.array_equal(pf.chosen, arcs[2, :, :3])
    assert viewer.plan_frame(None) is None and viewer.plan_frame({"arcs": arcs, "costs": np.full(4, np.inf),
                                                                   "best": 0}) is None


def test_record_path_bad_input_exits_before_the_episode(tmp_path, monkeypatch, capsys):
    from taljax import cli, navigate

    monkeypatch.setattr(viewer, "run_demo", lambda **k: pytest.fail("the episode ran before the path check"))
    monkeypatch.setattr(navigate, "run_trials", lambda *a, **k: pytest.fail("the trials ran before the path check"))
    (tmp_path / "file").write_text("")
    (tmp_path / "old.html").write_text("precious")
    cases = [(["demo", "--headless", "--record", str(tmp_path / "missing" / "x.html")], "does not exist"),
             (["demo", "--headless", "--record", str(tmp_path / "file" / "x.html")], "is not a folder"),
             (["demo", "--headless", "--record", str(tmp_path / "x.mp4")], "one .html file"),
             (["demo", "--headless", "--record", str(tmp_path / "old.html")], "already exists"),
             (["navigate", "--planner", "rb", "--record", str(tmp_path / "file" / "sub")], "is not a directory"),
             (["navigate", "--planner", "rb", "--record", str(tmp_path / "file")], "is not a folder")]
    for argv, reason in cases:
        assert cli.main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and reason in err, (argv, err)
    assert (tmp_path / "old.html").read_text() == "precious"
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        if not os.access(ro, os.W_OK):                  # root ignores permission bits ("is not a folder" above)
            with pytest.raises(viewer.ViewerError, match="is not writable"):
                viewer.check_record_path(str(ro / "x.html"))
    finally:
        ro.chmod(0o700)


def test_view_bad_input(tmp_path, capsys):
    # In this process: the commands' own checks, before any view is served.
    from taljax.cli import main

    def refused(argv):
        code = main(argv)
        err = capsys.readouterr().err
        assert code == 2 and len(err.strip().splitlines()) == 1, err
        return err

    bad = tmp_path / "t.npz"
    bad.write_text("nope")
    assert "cannot load the terrain" in refused(["view", "--terrain", str(bad)])
    from taljax.bag import BagWriter

    path = tmp_path / "nomaps.mcap"
    with BagWriter(str(path)) as w:
        w.event(0.0, {"event": "start"})
    refused(["view", "--bag", str(path)])
    assert "no such bag" in refused(["view", "--bag", str(tmp_path / "missing.mcap")])
    assert "unknown demo planner" in refused(["demo", "--planner", "nope"])


def _pixels(path):
    import cv2

    return cv2.imread(str(path))[:, :, ::-1].astype(int)   # RGB


PIXEL_DIFF = 30         # of 255 per channel: well above PNG noise, below any drawn object
STILL_PX = 20           # pixels two screenshots of a paused, fully drawn frame may differ by (cursor, AA)
SHOT_GAP_S = 0.25      # between screenshots: about one swiftshader frame of the 1280 x 800 page
SETTLE_S = 30.0         # the longest a frame may take to settle before the test gives up
WAIT_S = 120.0          # the longest the episode may take to reach a paused tick (first compile included)
STEPS = 15              # ticks stepped through before the screenshots: 1.6 s driven, up to speed
ROLLOUT_SHARE = 0.02    # the bar: rollouts cover 2% of the frame in the default camera
# ... in the median of this many ticks from STEPS on: one tick's fan follows the path driven
# so far, which float32 round-off in the planner moves (2.5% and 2.0% at tick 15 for two
# XLA builds of the same plan whose controls differ by 1e-5).
ROLLOUT_TICKS = 3
ROBOT_SHARE = 0.01      # ... and the robot 1%
# A recording plays from wherever its clock is when the screenshot comes, and cannot hide
# its rollouts: it is checked by colour. Their lit ramp (max(R, G) >= 190, 55 above blue)
# is 1.7% of the live frame above and 0.2% of it with the rollouts hidden (the goal pole).
RECORD_ROLLOUT_SHARE = 0.005
SCRUB_PX = 5000         # a scrubbed-back tick moves the terrain, trail and rollouts: far more than this
README_SHOT = ROOT / "experiments" / "results" / "viewer_demo.png"
# The uPlot charts' first series colours (taljax.viewer.panel.PLOTS): a chart with data draws its line.
PLOT_JS = """(() => [...document.querySelectorAll('.uplot')].map(u => {
  const c = u.querySelector('canvas'); const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
  const want = [[232, 89, 12], [47, 158, 68], [112, 72, 232], [201, 42, 42]]; let n = 0;
  for (let i = 0; i < d.length; i += 4) for (const w of want)
    if (d[i + 3] > 200 && Math.abs(d[i] - w[0]) + Math.abs(d[i + 1] - w[1]) + Math.abs(d[i + 2] - w[2]) < 60) n++;
  return n; }))()"""


def _changed_px(a, b) -> int:
    return int(np.sum(np.any(np.abs(a - b) > PIXEL_DIFF, axis=-1)))


def _changed(a, b) -> float:
    return _changed_px(a, b) / (a.shape[0] * a.shape[1])


def _settle(browser, path, done, still=True):
    """Screenshot to ``path`` until ``done(pixels)`` holds for two screenshots in a row that
    agree to ``STILL_PX`` (the frame is drawn and still), or ``SETTLE_S``; returns the last.
    ``still=False``: a frame that moves on its own (a playing recording, never still twice):
    the first screenshot for which ``done`` holds."""
    t_end = time.monotonic() + SETTLE_S
    prev = None
    time.sleep(SHOT_GAP_S)
    while True:
        browser.screenshot(path)
        px = _pixels(path)
        settled = not still or prev is not None and _changed_px(px, prev) <= STILL_PX
        if done(px) and settled or time.monotonic() > t_end:
            return px
        prev = px
        time.sleep(SHOT_GAP_S)


def _wait(cond, what: str) -> None:
    """Poll until ``cond()`` holds; the deadline only guards against a hang, and what is
    asserted is the event, never how long it took."""
    t_end = time.monotonic() + WAIT_S
    while not cond() and time.monotonic() < t_end:
        time.sleep(0.01)
    assert cond(), f"never happened: {what}"


def _share(mask) -> float:
    return float(mask.sum()) / mask.size


def _violet(px):
    """The vehicle's colour (130, 70, 210), lit or shaded: blue over red over green."""
    r, g, b = px[..., 0], px[..., 1], px[..., 2]
    return (b > 90) & (b > r + 25) & (r > g + 25)


def _cost_coloured(px):
    """The rollouts' ramp (green - yellow - red) as lit lines render it: bright, warm."""
    m = np.maximum(px[..., 0], px[..., 1])
    return (m >= 190) & (m - px[..., 2] >= 55)


def _recording_drawn(px, blank) -> bool:
    """A recording's frame with everything the test asks of it: the terrain, the chased
    robot and the rollouts' colours."""
    return (_changed(px, blank) > 0.3 and _share(_violet(px)) >= ROBOT_SHARE
            and _share(_cost_coloured(px)) >= RECORD_ROLLOUT_SHARE)


def _step_to(v, th, steps, start=0):
    """Step the paused episode from tick ``start + 1`` to tick ``steps + 1``."""
    _wait(lambda: v.held >= start + 1 or not th.is_alive(), "the first paused tick")
    for k in range(start, steps):
        v.request_step()                              # what the GUI's Step button does
        _wait(lambda: v.held >= k + 2 or not th.is_alive(), f"paused tick {k + 2}")
    assert th.is_alive()


@pytest.mark.skipif(CHROMIUM is None and not REQUIRE_BROWSER, reason="no Chromium on this machine")
def test_browser_default_view_plots_timeline_and_recording(tmp_path):
    """One paused TAL-MPPI episode in headless Chromium: at a fixed simulated time the
    default (chase) camera shows the rollouts and the robot, the plots have data; after the
    episode the status names the outcome and the slider moves the frame; the episode's
    recording then renders from the file alone."""
    assert CHROMIUM is not None, "CI must install chromium (TALJAX_REQUIRE_BROWSER=1)"
    ARTIFACTS.mkdir(exist_ok=True)
    a = {k: ARTIFACTS / f"viewer_{k}.png" for k in ("empty", "demo", "no_rollouts", "no_robot", "end", "scrub",
                                                     "record")}
    rec_path = tmp_path / "episode.html"
    v = viewer.Viewer(port=free_port(), quiet=True)
    browser = Browser(v.url)
    log, result = [], {}
    try:
        assert v.wait_for_client(30.0), "the page never connected"
        # Headless Chromium renders WebGL in software: viser's toast saying so is this
        # machine's, not the view's (the README's screenshot shows the view).
        browser.call("Runtime.evaluate", expression=f"document.head.insertAdjacentHTML('beforeend', "
                                                    f"{json.dumps(QUIET_CSS)})")
        empty = _settle(browser, a["empty"], lambda px: True)
        # Paused from the start, the episode is at the same simulated time whatever this
        # machine's speed: every tick draws, then waits for Step.
        v.gui["pause"].value = True
        th = threading.Thread(target=lambda: result.update(viewer.run_demo(
            viewer=v, seed=1000, time_limit=3.0, out=log.append, record=str(rec_path))), daemon=True)
        th.start()
        rollouts = []
        for tick in range(ROLLOUT_TICKS):
            _step_to(v, th, STEPS + tick, start=STEPS + tick - 1 if tick else 0)
            shot = a["demo"] if tick == 0 else tmp_path / f"demo_{tick}.png"
            px = _settle(browser, shot, lambda px: _changed(px, empty) > 0.2)
            v.gui["show_rollouts"].value = False          # the GUI hides the rollouts
            hidden = _settle(browser, a["no_rollouts"] if tick == 0 else tmp_path / f"hidden_{tick}.png",
                             lambda q: _changed(q, px) > ROLLOUT_SHARE / 2)
            v.gui["show_rollouts"].value = True
            rollouts.append(_changed(px, hidden))
            if tick == 0:
                scene_px = px
                v.vehicle.visible = False
                no_robot = _settle(browser, a["no_robot"], lambda q: _changed(q, scene_px) > ROBOT_SHARE / 2)
                v.vehicle.visible = True
        plots = browser.call("Runtime.evaluate", expression=PLOT_JS, returnByValue=True)["result"]["value"]
        v.gui["pause"].value = False
        th.join(WAIT_S)
        assert not th.is_alive() and result, log
        status = v.gui["status"].content
        end = _settle(browser, a["end"], lambda px: True)
        text = browser.call("Runtime.evaluate", expression="document.body.innerText", returnByValue=True)
        v.gui["timeline"].value = 2                       # the slider, back to the third tick
        scrub = _settle(browser, a["scrub"], lambda px: _changed_px(px, end) > SCRUB_PX)
        browser.call("Page.navigate", url=rec_path.as_uri())
        blank = np.full_like(empty, 255)
        record = _settle(browser, a["record"], lambda px: _recording_drawn(px, blank), still=False)
    finally:
        browser.close()
        v.close()
    assert _changed(scene_px, empty) > 0.2, "no terrain drawn"
    assert float(np.median(rollouts)) >= ROLLOUT_SHARE, \
        f"rollouts cover only {', '.join(f'{r:.1%}' for r in rollouts)} of the frame at ticks {STEPS}+"
    robot = _changed(scene_px, no_robot)
    assert robot >= ROBOT_SHARE, f"the robot covers only {robot:.1%} of the frame"
    assert len(plots) == 4 and min(plots) > 20, f"chart pixels drawn: {plots}"
    outcome = result["outcome"]
    assert f"{outcome} after" in status and outcome in text["result"]["value"], (status, log)
    assert _changed_px(scrub, end) > SCRUB_PX, "moving the timeline slider did not change the frame"
    # The recording, from the file alone: the terrain, the chased robot and the rollouts' colours.
    assert _changed(record, blank) > 0.3 and _share(_violet(record)) >= ROBOT_SHARE, "the recording shows no robot"
    assert _share(_cost_coloured(record)) >= RECORD_ROLLOUT_SHARE, "the recording shows no rollouts"
    assert result["record"]["ticks"] == len(v.timeline) and rec_path.stat().st_size == result["record"]["bytes"]
    if os.environ.get("TALJAX_README_SHOT") == "1":   # asked for: a plain test run leaves the checkout as it was
        shutil.copyfile(a["demo"], README_SHOT)           # the README's screenshot: the default view


def test_bag_replay_slider_scrubs_to_any_tick(small_data):
    """``taljax view --bag``: every tick on the slider; moving it draws that tick's pose
    and the predictions made from it (true path first point = that pose)."""
    bag = sorted((small_data / "bags").rglob("*.mcap"))[0]
    v = viewer.replay_bag(str(bag), port=free_port(), horizon=10, speed=100.0, seconds=0.5, out=lambda *_: None)
    try:
        n = len(v.timeline)
        assert n > 50 and v.gui["timeline"].max == n - 1
        for k in (n // 2, 3):
            v.gui["timeline"].value = k                       # what dragging the slider does
            pose = v.timeline[k].pose
            assert np.allclose(v.vehicle.position, pose[:3])
            true = np.asarray(v._lines["/predictions/true"].points)
            assert np.allclose(true[0, 0], pose[:3], atol=1e-6) and len(true) == 10
            assert len(np.asarray(v._lines["/predictions/tal"].points)) == 10
    finally:
        v.close()
