"""ROS 1 bags and ROS 2 bag folders written by rosbags (not taljax): decoded values, identical
data sets across formats, discovery, conversion, and bad input."""

import json
import math
import os
import shutil
import sqlite3
import sys

import numpy as np
import pytest

from taljax import bag, cli, dataset as D
from taljax.bag import messages

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))
import _rosbag_drive as RD  # noqa: E402

# A short drive with 72 x 72 maps at 0.04 m (2.88 m, the model's extent): small and fast.
DRIVE = RD.Drive(duration=6.0, map_cells=72, map_resolution=0.04)
TOPICS = bag.Topics(**RD.TOPICS)
FORMATS = {"ros1-none": ("ros1", None), "ros1-bz2": ("ros1", "bz2"), "ros1-lz4": ("ros1", "lz4"),
           "sqlite3-split": ("sqlite3", 2), "mcap-folder": ("mcap", 1)}
# Stamps: integer ns in every format, seconds since the fixed epoch in float64 (1e8 s away:
# ~1.5e-8 s resolution).
STAMP_TOL = 1e-7
# Area resampling 72 -> 64 cells of a ramp with a 0.05 m bump (curvature <= 0.31 / m) against
# the terrain at the model's cell centres: weights spread over ~0.085 m, 0.31 * 0.085^2 / 2.
TERRAIN_TOL = 1.2e-3


def _write(d, name):
    kind, arg = FORMATS[name]
    if kind == "ros1":
        return RD.write_ros1(os.path.join(d, name + ".bag"), DRIVE, arg)
    return RD.write_ros2(os.path.join(d, name), DRIVE, kind, split=arg)


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    d = str(tmp_path_factory.mktemp("formats"))
    return {name: _write(d, name) for name in FORMATS}


def test_formats_detected_and_decoded_to_known_values(bags):
    fmts = {name: bag.bag_info(p)["format"] for name, p in bags.items()}
    assert fmts == {"ros1-none": "ros1", "ros1-bz2": "ros1", "ros1-lz4": "ros1", "sqlite3-split": "ros2-sqlite3",
                    "mcap-folder": "ros2-mcap"}
    assert [os.path.basename(f) for f in bag.bag_info(bags["sqlite3-split"])["files"]] == \
        ["sqlite3-split_0.db3", "sqlite3-split_1.db3"]
    for name, p in bags.items():
        d = bag.read_bag(p, TOPICS)
        assert (len(d.odom_t), len(d.cmd_t), len(d.map_t)) == (300, 120, 30), name
        epoch = (RD.EPOCH_NS - bag.STAMP_EPOCH_NS) * 1e-9
        t = np.array([round((0.013 + k / 50) * 1e9) * 1e-9 for k in range(300)])  # as the drive stamps them
        assert np.allclose(d.odom_t - epoch, t, atol=STAMP_TOL), name
        xy = np.array([RD.circle(x)[:2] for x in t])
        assert np.array_equal(d.odom_position[:, :2], xy), name            # float64 through every codec
        yaw = np.array([RD.circle(x)[2] for x in t])
        assert np.allclose(d.odom_pose[:, 5], np.arctan2(np.sin(yaw), np.cos(yaw)), atol=1e-12), name
        assert np.array_equal(d.cmd, np.stack([0.001 * np.arange(120), np.full(120, -0.5)], 1)), name
        k = 7
        assert np.array_equal(d.maps[k], DRIVE.map_heights(*RD.circle(round((0.07 + k / 5) * 1e9) * 1e-9)[:2])), name
        assert d.map_resolution == 0.04 and d.maps.shape == (30, 72, 72), name


def _build(inputs, out, **kw):
    return D.build(inputs, out, topics=TOPICS, kind="rocks", show_progress=False, jobs=1, **kw)


def test_same_drive_same_data_set_in_every_format(bags, tmp_path):
    built = {}
    for name, p in bags.items():
        m = _build([p], str(tmp_path / name))
        assert m["sources"][0]["format"] == bag.bag_info(p)["format"]
        built[name] = D.Dataset.load(str(tmp_path / name), mmap=False).arrays
    ref = built["ros1-none"]
    for name, a in built.items():
        assert a.keys() == ref.keys()
        for k in ref:
            assert np.array_equal(a[k], ref[k]), (name, k)     # identical, not only within 1e-5
    # The maps are the known terrain at the model's cell centres.
    n, res = 64, 2.88 / 64
    off = (np.arange(n) - (n - 1) / 2) * res
    for i in range(0, len(ref["map_center"]), 5):
        cx, cy = ref["map_center"][i]
        x, y = np.meshgrid(cx + off, cy + off, indexing="ij")
        assert np.abs(ref["map_heights"][i] - RD.terrain_height(x, y)).max() < TERRAIN_TOL


def test_bags_at_two_depths_and_a_folder_with_its_file(bags, tmp_path, capsys):
    root = tmp_path / "robot"
    (root / "day2").mkdir(parents=True)
    shutil.copy(bags["ros1-lz4"], root / "a.bag")
    shutil.copytree(bags["mcap-folder"], root / "day2" / "run1")
    (root / "notes.txt").write_text("not a bag")
    found = bag.sources.find_bags([str(root)])
    assert found == [str(root / "a.bag"), str(root / "day2" / "run1")]
    assert cli.main(["bag", "info", str(root), "--json"]) == 0
    assert [i["format"] for i in json.loads(capsys.readouterr().out)] == ["ros1", "ros2-mcap"]
    storage = str(root / "day2" / "run1" / "mcap-folder.mcap")
    m = _build([str(root), storage], str(tmp_path / "ds"))
    # The storage file is its folder, read once; the folder holds the drive of a.bag (another
    # format, other bytes): the same recording, left out.
    assert [s["format"] for s in m["sources"]] == ["ros1"]
    assert [(d["reason"], d["path"]) for d in m["duplicates"]] == [
        ("same file", str(root / "day2" / "run1")), ("same recording", str(root / "day2" / "run1"))]


def test_convert_to_ros2_mcap(bags, tmp_path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out = str(tmp_path / "conv.mcap")
    assert cli.main(["bag", "convert", bags["ros1-bz2"], out]) == 0
    a, b = bag.read_bag(bags["ros1-bz2"], TOPICS), bag.read_bag(out, TOPICS)
    for f in ("odom_t", "odom_position", "odom_quat", "odom_linear", "cmd_t", "cmd", "map_t", "maps", "map_center"):
        assert np.array_equal(getattr(a, f), getattr(b, f)), f
    with open(out, "rb") as f:   # an independent ROS 2 decoder sees ROS 2 types: header at the top
        r = make_reader(f, decoder_factories=[DecoderFactory()])
        _s, ch, _m, g = next(x for x in r.iter_decoded_messages() if x[1].topic == TOPICS.elevation_map)
        assert g.header.stamp.sec == 1_600_000_000 and not hasattr(g.info, "header")
    folder = str(tmp_path / "conv_folder")
    assert cli.main(["bag", "convert", bags["sqlite3-split"], folder]) == 0
    assert bag.bag_info(folder)["format"] == "ros2-mcap"
    assert np.array_equal(bag.read_bag(folder, TOPICS).maps, a.maps)
    assert cli.main(["bag", "convert", bags["ros1-bz2"], out]) == 2                    # exists: kept
    assert cli.main(["bag", "convert", bags["mcap-folder"], str(tmp_path / "x.mcap")]) == 2
    assert not os.path.exists(tmp_path / "x.mcap")


def _unknown_grid_map_store():
    """ROS Noetic's types with a GridMap whose header is nowhere (neither layout)."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    store.register(get_types_from_msg("float64 resolution\nfloat64 length_x\nfloat64 length_y\n"
                                      "geometry_msgs/Pose pose\n", "grid_map_msgs/msg/GridMapInfo"))
    store.register(get_types_from_msg(messages.ROS1_GRID_MAP_DEFINITIONS[bag.GRID_MAP], bag.GRID_MAP))
    return store


def _bad_inputs(d, bags):
    short = RD.Drive(duration=2.0, map_cells=72, map_resolution=0.04)
    no_map = RD.write_ros1(os.path.join(d, "no_map.bag"), short, roles=("odometry", "command"))
    truncated = os.path.join(d, "truncated.bag")
    with open(bags["ros1-lz4"], "rb") as f:
        data = f.read()
    with open(truncated, "wb") as f:
        f.write(data[: len(data) // 2])
    not_bag = os.path.join(d, "notes.db3")
    con = sqlite3.connect(not_bag)
    con.execute("CREATE TABLE notes (text TEXT)")
    con.commit()
    con.close()
    missing = shutil.copytree(bags["sqlite3-split"], os.path.join(d, "missing"))
    os.unlink(os.path.join(missing, "sqlite3-split_1.db3"))
    unknown = RD.write_ros1(os.path.join(d, "unknown.bag"), short, store=_unknown_grid_map_store())
    return {no_map: "missing topic /elevation_mapping/elevation_map_raw",
            truncated: "not a readable ROS 1 bag", not_bag: "not a ROS 2 bag",
            missing: "names storage files that are missing: sqlite3-split_1.db3",
            unknown: "/elevation_mapping/elevation_map_raw: unknown grid_map_msgs/msg/GridMap definition"}


def test_bad_input_one_line_and_no_data_set(bags, tmp_path, capsys):
    d = tmp_path / "bad"
    d.mkdir()
    for path, reason in _bad_inputs(str(d), bags).items():
        out = tmp_path / "ds"
        code = cli.main(["dataset", "build", path, "--out", str(out), "--topics", str(_topics_file(tmp_path)),
                         "--kind", "rocks", "--jobs", "1", "--no-progress"])
        err = capsys.readouterr().err.strip()
        assert code == 2 and "\n" not in err and reason in err, (path, err)
        assert not out.exists() and sorted(os.listdir(tmp_path)) == ["bad", "topics.json"]
    with pytest.raises(bag.BagError, match="unknown grid_map_msgs/msg/GridMap definition"):
        bag.read_bag(str(d / "unknown.bag"), TOPICS)


def _topics_file(d):
    p = d / "topics.json"
    p.write_text(json.dumps(RD.TOPICS))
    return p


def test_real_map_size_native_and_resampled(bags, tmp_path):
    """72 x 72 maps at the model's 64 cells (as default) and at native size with --map-cells 72."""
    m = _build([bags["ros1-none"]], str(tmp_path / "native"), cfg=D.DatasetConfig(map_cells=72))
    a = D.Dataset.load(str(tmp_path / "native")).arrays
    assert m["map_geometry"]["cells"] == 72 and a["map_heights"].shape[1:] == (72, 72)
    src = bag.read_bag(bags["ros1-none"], TOPICS)
    t = np.asarray(a["map_time"])
    k = int(np.argmin(np.abs(src.map_t - t[0])))
    assert math.isclose(src.map_t[k], t[0], abs_tol=STAMP_TOL)
    assert np.array_equal(a["map_heights"][0], src.maps[k])     # native: the map itself, not resampled


# ---------------------------------------------------------------------------------------
# One recording in several formats; the replay's reading

def test_same_recording_in_another_format_is_read_once(bags, tmp_path):
    """A ROS 1 bag and the same drive in other bytes (converted by taljax, by rosbags' own
    converter, or recorded as a split sqlite3 bag) is one recording: read once, listed as a
    duplicate, the data set exactly the one built without the copies (the bag after them
    keeps its patch draw)."""
    from pathlib import Path

    from rosbags.convert.converter import convert as rosbags_convert

    a = bags["ros1-none"]
    conv = str(tmp_path / "a.mcap")
    bag.convert(a, conv)
    rb = tmp_path / "rosbags"
    rosbags_convert([Path(a)], rb, "mcap", 8, None, "file", None, None, [], [], [], [])
    other = RD.write_ros1(str(tmp_path / "other.bag"), RD.Drive(duration=4.0, map_cells=72, map_resolution=0.04))
    ref = _build([a, other], str(tmp_path / "ref"))
    m = _build([a, conv, other, str(rb), bags["sqlite3-split"]], str(tmp_path / "ds"))
    assert m["duplicates"] == [{"path": p, "same_as": a, "reason": "same recording"}
                               for p in (conv, str(rb), bags["sqlite3-split"])]
    assert ref["duplicates"] == [] and m["sources"] == ref["sources"] and m["split"] == ref["split"]
    x, y = D.Dataset.load(str(tmp_path / "ref")).arrays, D.Dataset.load(str(tmp_path / "ds")).arrays
    assert x.keys() == y.keys() and all(np.array_equal(x[k], y[k]) for k in x)


SIM = {"odometry": "/odom", "elevation_map": "/elevation_map", "command": "/cmd_vel"}
SHORT = RD.Drive(duration=3.0, map_cells=72, map_resolution=0.04)


def test_replay_reads_a_sqlite3_bag_folder(tmp_path):
    """``taljax view --bag``'s reading (:func:`taljax.viewer.app.read_replay`) of a ROS 2
    sqlite3 folder: the same ticks as from the same drive as a ROS 1 bag."""
    from taljax.viewer.app import read_replay

    folder = RD.write_ros2(str(tmp_path / "sq"), SHORT, "sqlite3", topics=SIM)
    ros1 = RD.write_ros1(str(tmp_path / "drive.bag"), SHORT, topics=SIM)
    assert bag.bag_info(folder)["format"] == "ros2-sqlite3"
    (d, part), (_, part1) = read_replay(folder), read_replay(ros1)
    assert d.maps.shape == (15, 72, 72) and len(part.ticks["pose"]) > 20
    assert all(np.array_equal(part.ticks[k], part1.ticks[k]) for k in part.ticks)


def test_replay_of_a_bag_without_maps_says_so(tmp_path):
    """A bag of odometry only on other topics than the ones asked for was "truncated or corrupt
    ros1 bag (KeyError: 0)": rosbags reads every connection when given none. Now it reads as
    empty, and ``taljax view --bag`` says there are no elevation maps (exit 2, one line)."""
    import subprocess

    from taljax.viewer.app import read_replay

    p = RD.write_ros1(str(tmp_path / "odom.bag"), SHORT, roles=("odometry",))     # the real robot's topics
    d = bag.read_bag(p)                                                         # the simulator's topics
    assert (len(d.odom_t), len(d.cmd_t), len(d.map_t)) == (0, 0, 0)
    assert len(bag.read_bag(p, TOPICS).odom_t) == 150
    with pytest.raises(bag.BagError, match=r"odom.bag: the bag has no elevation maps \(no messages on "
                                           r"/elevation_map\)"):
        read_replay(p)
    r = subprocess.run([sys.executable, "-m", "taljax", "view", "--bag", p, "--seconds", "1"], capture_output=True,
                       text=True, timeout=120, cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    err = r.stderr.strip()
    assert r.returncode == 2 and len(err.splitlines()) == 1 and "the bag has no elevation maps" in err, r.stderr
