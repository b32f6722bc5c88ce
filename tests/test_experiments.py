"""Experiment scripts run on small data and produce what they promise."""

import pathlib
import subprocess
import sys


from taljax import record

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_plot_recording_makes_a_png(tmp_path):
    spec = record.plan("rocks", 0.2, seed=3)[0]
    record.record_bag(spec, str(tmp_path / "r.mcap"))
    out = tmp_path / "rec.png"
    r = subprocess.run([sys.executable, str(ROOT / "experiments" / "plot_recording.py"), str(tmp_path / "r.mcap"),
                        "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    import cv2

    img = cv2.imread(str(out))
    assert img is not None and img.shape[0] > 400 and img.shape[1] > 800
    assert img.std() > 20  # a drawn figure, not a blank canvas


def test_plot_recording_rejects_a_non_bag(tmp_path):
    (tmp_path / "x.mcap").write_text("nope")
    r = subprocess.run([sys.executable, str(ROOT / "experiments" / "plot_recording.py"), str(tmp_path / "x.mcap"),
                        "--out", str(tmp_path / "o.png")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "not an MCAP file" in r.stderr
    assert not (tmp_path / "o.png").exists()
