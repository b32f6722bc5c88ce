"""ROS 2 MCAP bags: our CDR codec against mcap_ros2's independent one, grid_map layout, bad files."""

import array
import json

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from mcap_ros2.writer import Writer as Ros2Writer

from taljax import bag, geometry
from taljax.sim.world import VehicleState
from taljax.terrain import ElevationMap

# float64 fields pass through CDR unchanged; quaternion normalisation costs a few ulps.
EXACT = 0.0
QUAT_TOL = 1e-12


def _state():
    q = geometry.quat_from_euler(0.1, -0.2, 2.0)
    return VehicleState(3.25, np.array([1.0, -2.0, 0.3, 0.1, -0.2, 2.0]), q,
                        np.array([0.5, 0.01, -0.02]), np.array([0.03, -0.04, 0.6]))


def _ramp_map(nx=6, ny=4, res=0.1, center=(1.0, -0.5)):
    """Heights rising along +x (and a little along +y): asymmetric both ways."""
    i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    return ElevationMap((0.1 * i + 0.01 * j).astype(np.float32), res, center, 2.5)


def _decode_all(path):
    with open(path, "rb") as f:
        return [(ch.topic, msg) for _s, ch, _m, msg in
                make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(log_time_order=True)]


def test_our_encoding_decodes_with_mcap_ros2(tmp_path):
    p = tmp_path / "a.mcap"
    st = _state()
    emap = _ramp_map()
    with bag.BagWriter(p, metadata={"seed": 5}) as w:
        w.odometry(st.time, st)
        w.command(3.3, 0.4, -0.7)
        w.elevation_map(emap)
        w.event(3.4, "rollover", pose=[1, 2])
    msgs = dict(_decode_all(p))
    o = msgs["/odom"]
    assert o.header.stamp.sec == 1_700_000_003 and o.header.stamp.nanosec == 250_000_000
    assert (o.header.frame_id, o.child_frame_id) == ("odom", "base_link")
    assert [o.pose.pose.position.x, o.pose.pose.position.y, o.pose.pose.position.z] == list(st.pose[:3])
    q = o.pose.pose.orientation
    assert np.allclose([q.w, q.x, q.y, q.z], st.quat, atol=QUAT_TOL)
    assert [o.twist.twist.linear.x, o.twist.twist.angular.z] == [st.linear_velocity[0], st.angular_velocity[2]]
    c = msgs["/cmd_vel"]
    assert (c.linear.x, c.angular.z) == (0.4, -0.7)
    g = msgs["/elevation_map"]
    assert g.layers == ["elevation"] and g.info.resolution == 0.1
    assert (g.info.length_x, g.info.length_y) == pytest.approx((0.6, 0.4))
    assert (g.info.pose.position.x, g.info.pose.position.y) == (1.0, -0.5)
    layer = g.data[0]
    assert layer.layout.dim[0].label == "column_index"
    rows, cols = layer.layout.dim[1].size, layer.layout.dim[0].size
    m = np.array(layer.data, np.float32).reshape(cols, rows).T  # column-major storage
    # grid_map: cell (0, 0) is the (+x, +y) corner, rows grow toward -x, columns toward -y.
    assert m[0, 0] == emap.heights.max() == emap.heights[-1, -1]
    assert np.array_equal(m, emap.heights[::-1, ::-1])
    assert json.loads(msgs["/taljax/events"].data) == {"event": "rollover", "pose": [1, 2]}


def _gridmap_dict(data, rows, cols, row_major, start, res=0.1, center=(0.0, 0.0)):
    dims = ([{"label": "row_index", "size": rows, "stride": rows * cols},
             {"label": "column_index", "size": cols, "stride": cols}] if row_major else
            [{"label": "column_index", "size": cols, "stride": rows * cols},
             {"label": "row_index", "size": rows, "stride": rows}])
    return {"header": {"stamp": {"sec": 1_700_000_001, "nanosec": 0}, "frame_id": "odom"},
            "info": {"resolution": res, "length_x": rows * res, "length_y": cols * res,
                     "pose": {"position": {"x": center[0], "y": center[1], "z": 0.0},
                              "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}},
            "layers": ["traversability", "elevation"], "basic_layers": ["elevation"],
            "data": [{"layout": {"dim": dims, "data_offset": 0}, "data": array.array("f", np.zeros(rows * cols))},
                     {"layout": {"dim": dims, "data_offset": 0}, "data": array.array("f", data)}],
            "outer_start_index": start[0], "inner_start_index": start[1]}


@pytest.mark.parametrize("row_major", [False, True])
@pytest.mark.parametrize("start", [(0, 0), (2, 1)])
def test_mcap_ros2_written_grid_maps_read_back(tmp_path, row_major, start):
    """A robot's bag (written by mcap_ros2, any layout, circular buffer) reads back oriented."""
    emap = _ramp_map()
    rows, cols = emap.heights.shape
    logical = emap.heights[::-1, ::-1]                              # grid_map index order
    stored = np.roll(logical, shift=start, axis=(0, 1))             # circular buffer
    flat = stored.ravel(order="C" if row_major else "F")
    p = tmp_path / "robot.mcap"
    with open(p, "wb") as f:
        w = Ros2Writer(f)
        schema = w.register_msgdef("grid_map_msgs/msg/GridMap", bag.message_definition(bag.GRID_MAP))
        w.write_message(bag.REAL_TOPICS.elevation_map, schema,
                        _gridmap_dict(flat, rows, cols, row_major, start, center=emap.center),
                        log_time=bag.STAMP_EPOCH_NS + 10**9, publish_time=bag.STAMP_EPOCH_NS + 10**9)
        w.finish()
    d = bag.read_bag(p, bag.REAL_TOPICS)
    assert d.maps.shape == (1, rows, cols)
    assert np.array_equal(d.maps[0], emap.heights)
    assert d.map_center.tolist() == [list(emap.center)]
    assert d.map_t.tolist() == [1.0]


def test_layout_functions_are_inverse():
    rng = np.random.default_rng(0)
    h = rng.standard_normal((7, 5)).astype(np.float32)
    for row_major in (False, True):
        for start in ((0, 0), (3, 4), (6, 1)):
            data, rows, cols = bag.heights_to_grid(h, row_major=row_major, start_index=start)
            back = bag.grid_to_heights(data, rows, cols, column_major=not row_major, start_index=start)
            assert np.array_equal(back, h)


def test_round_trip_exact(tmp_path):
    p = tmp_path / "b.mcap"
    st = _state()
    emap = _ramp_map()
    emap.heights[2, 1] = np.nan  # unknown cells survive
    with bag.BagWriter(p, metadata={"seed": 5, "name": "x"}) as w:
        for k in range(3):
            w.odometry(st.time + k * 0.02, st)
        w.command(3.3, 0.4, -0.7)
        w.elevation_map(emap)
    d = bag.read_bag(p)
    assert np.allclose(d.odom_t, [3.25, 3.27, 3.29], atol=1e-9)
    assert np.array_equal(d.odom_position[0], st.pose[:3])
    assert np.allclose(d.odom_pose[0], st.pose, atol=1e-9)
    assert np.array_equal(d.odom_linear[0], st.linear_velocity)
    assert np.array_equal(d.cmd, [[0.4, -0.7]])
    assert np.array_equal(d.maps[0], emap.heights, equal_nan=True)
    assert d.metadata == {"seed": 5, "name": "x"}
    info = bag.bag_info(p)
    counts = {t["topic"]: t["count"] for t in info["topics"]}
    assert counts["/odom"] == 3 and counts["/elevation_map"] == 1 and info["messages"] == 5
    assert info["duration_s"] == pytest.approx(3.3 - 2.5)  # map at 2.5 s .. command at 3.3 s
    assert "nav_msgs/msg/Odometry" in bag.format_info(info)


def test_interrupted_writer_leaves_nothing(tmp_path):
    p = tmp_path / "c.mcap"
    with pytest.raises(KeyboardInterrupt):
        with bag.BagWriter(p) as w:
            w.command(0.0, 1.0, 0.0)
            raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == []


def test_not_mcap_and_truncated(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"hello, this is not a bag at all")
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    for f in (junk, empty):
        with pytest.raises(bag.BagError, match="not an MCAP file"):
            bag.bag_info(f)
        with pytest.raises(bag.BagError, match="not an MCAP file"):
            bag.read_bag(f)
    good = tmp_path / "good.mcap"
    with bag.BagWriter(good) as w:
        for k in range(200):
            w.odometry(k * 0.02, _state())
    data = good.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(bag.BagError, match="truncated"):
        bag.bag_info(cut)
    with pytest.raises(bag.BagError, match="truncated"):
        bag.read_bag(cut)
    with pytest.raises(bag.BagError, match="no such file"):
        bag.bag_info(tmp_path / "missing.mcap")


def test_definitions_are_complete():
    text = bag.message_definition(bag.GRID_MAP)
    assert text.startswith("std_msgs/Header header\ngrid_map_msgs/GridMapInfo info\nstring[] layers")
    assert text.count("=" * 80) == 9  # Header, Time, GridMapInfo, Pose, Point, Quaternion, Float32MultiArray, Layout, Dimension
    assert "uint16 outer_start_index\nuint16 inner_start_index" in text
