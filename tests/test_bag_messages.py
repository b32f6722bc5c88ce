"""Decoding from a bag's own definitions (rosbags): both GridMap layouts, the refusal of others."""

import os
import sys

import numpy as np
import pytest

from taljax import bag
from taljax.bag import messages
from taljax.terrain import ElevationMap
sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))
import _rosbag_drive as _rosmsgs  # noqa: E402

T_NS = 1_600_000_123_456_789_012   # a 2020 stamp, as the Verti-Wheelers bags carry
EPOCH = 1_600_000_000 * 10**9


def _heights(nx=6, ny=4):
    i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    return (0.1 * i + 0.01 * j).astype(np.float32)  # asymmetric both ways


@pytest.mark.parametrize("row_major", [False, True])
def test_ros1_grid_map_bytes_decode(row_major):
    store = messages.ros1_typestore()
    msgdef, _md5 = store.generate_msgdef(bag.GRID_MAP)
    h = _heights()
    msg = _rosmsgs.grid_map(store, T_NS, h, 0.008, (1.5, -0.25), row_major=row_major, seq=7)
    raw = bytes(store.serialize_ros1(msg, bag.GRID_MAP))
    # rospy names the type without "msg/"; the definition is the connection header's text.
    decoded = bag.decode_ros1(raw, "grid_map_msgs/GridMap", msgdef)
    assert decoded.info.header.seq == 7
    assert bag.check_grid_map_definition("grid_map_msgs/GridMap", msgdef, "/elevation_mapping/elevation_map_raw") \
        == "ros1"
    m = bag.grid_map_from_message(decoded, epoch_ns=EPOCH)
    assert np.array_equal(m.heights, h)
    assert (m.resolution, m.center, m.frame_id) == (0.008, (1.5, -0.25), "odom")
    assert m.time == (T_NS - EPOCH) * 1e-9


def test_ros2_grid_map_decodes_both_ways():
    h = _heights(5, 7)

    emap = ElevationMap(h, 0.1, (0.5, 0.25), 0.0)
    raw = bag.encode_grid_map(T_NS, emap)
    msgdef = bag.message_definition(bag.GRID_MAP)
    assert bag.check_grid_map_definition(bag.GRID_MAP, msgdef) == "ros2"
    m = bag.grid_map_from_message(bag.decode_cdr(raw, bag.GRID_MAP, msgdef), epoch_ns=EPOCH)
    fast = bag.decode_grid_map(raw, epoch_ns=EPOCH)
    assert np.array_equal(m.heights, h) and np.array_equal(fast.heights, h)
    assert (m.time, m.center) == (fast.time, fast.center)


def test_unknown_grid_map_definition_refused():
    text = bag.message_definition(bag.GRID_MAP).replace("string[] layers\n", "string[] layer_names\n", 1)
    with pytest.raises(bag.BagError) as e:
        bag.check_grid_map_definition("grid_map_msgs/GridMap", text, "/my_map")
    msg = str(e.value)
    assert "\n" not in msg and "/my_map" in msg and "grid_map_msgs/msg/GridMap" in msg


def test_bad_bytes_and_bad_text():
    store = messages.ros1_typestore()
    msgdef, _ = store.generate_msgdef(bag.GRID_MAP)
    with pytest.raises(bag.BagError, match="do not decode"):
        bag.decode_ros1(b"\x01\x02", "grid_map_msgs/GridMap", msgdef)
    with pytest.raises(bag.BagError, match="does not parse"):
        bag.decode_ros1(b"", "grid_map_msgs/GridMap", "%%%\n")
    with pytest.raises(bag.BagError, match="does not define grid_map_msgs/msg/GridMapInfo"):
        bag.decode_ros1(b"", "grid_map_msgs/GridMap", "grid_map_msgs/GridMapInfo info\n")
    with pytest.raises(bag.BagError, match="no layer"):
        bag.grid_map_from_message(_rosmsgs.grid_map(store, T_NS, _heights(), 0.1, (0, 0)), layer="traversability")


def _mcap_with_grid_map_layout(tmp_path, layout):
    """An MCAP bag with one GridMap whose schema has ROS 1's layout (header in info) or neither."""
    from mcap.writer import Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    info = ("std_msgs/Header header\n" if layout == "ros1" else "") + \
        "float64 resolution\nfloat64 length_x\nfloat64 length_y\ngeometry_msgs/Pose pose\n"
    store.register(get_types_from_msg(info, "grid_map_msgs/msg/GridMapInfo"))
    store.register(get_types_from_msg(messages.ROS1_GRID_MAP_DEFINITIONS[bag.GRID_MAP], bag.GRID_MAP))
    text, _ = store.generate_msgdef(bag.GRID_MAP, ros_version=2)
    h = _heights()
    raw = bytes(store.serialize_cdr(_rosmsgs.grid_map(store, T_NS, h, 0.1, (0.5, 0.0)), bag.GRID_MAP))
    p = tmp_path / "m.mcap"
    with open(p, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2")
        sid = w.register_schema(bag.GRID_MAP, "ros2msg", text.encode())
        ch = w.register_channel("/elevation_map", "cdr", sid)
        w.add_message(ch, log_time=T_NS, publish_time=T_NS, data=raw)
        w.finish()
    return p, h


def test_mcap_grid_map_schema_decides_the_decoder(tmp_path):
    """ROS 1's layout in an MCAP schema decodes through its own definition; neither layout is
    refused on reading, naming the topic."""
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    p, h = _mcap_with_grid_map_layout(tmp_path / "a", "ros1")
    maps = [v for role, _t, v in bag.iter_bag(p) if role == "elevation_map"]
    assert len(maps) == 1 and np.array_equal(maps[0].heights, h) and maps[0].center == (0.5, 0.0)
    p, _ = _mcap_with_grid_map_layout(tmp_path / "b", "neither")
    with pytest.raises(bag.BagError, match="/elevation_map: unknown grid_map_msgs/msg/GridMap definition"):
        list(bag.iter_bag(p))
