"""Robot bags: ROS 2 MCAP (written by the recorder, read fast), ROS 1 ``.bag`` and ROS 2 bag
folders (sqlite3 or MCAP storage), all behind :func:`iter_bag` / :func:`read_bag`.

Modules: :mod:`~taljax.bag.common` (topics, types, :class:`BagError`),
:mod:`~taljax.bag.cdr` (ROS 2 definitions, numpy CDR codec, the grid_map layout),
:mod:`~taljax.bag.mcap` (writer and fast reader), :mod:`~taljax.bag.messages` (``rosbags``
decoding from a bag's own definitions: both GridMap layouts), :mod:`~taljax.bag.ros`
(ROS 1 and sqlite3 bags through rosbags), :mod:`~taljax.bag.sources` (formats, discovery),
:mod:`~taljax.bag.reader` (the one reading interface), :mod:`~taljax.bag.convert` (to ROS 2 MCAP).
"""

from taljax.bag.cdr import (decode_grid_map, decode_odometry, decode_string, decode_twist,  # noqa: F401
                            encode_grid_map, encode_odometry, encode_string, encode_twist, grid_to_heights,
                            heights_to_grid, message_definition)
from taljax.bag.common import (ELEVATION_LAYER, GRID_MAP, ODOMETRY, REAL_TOPICS, ROLE_TYPES, ROLES,  # noqa: F401
                               SIM_TOPICS, STAMP_EPOCH_NS, STRING, TWIST, BagError, Topics)
from taljax.bag.mcap import MCAP_MAGIC, BagWriter, is_mcap_file  # noqa: F401
from taljax.bag.messages import (check_grid_map_definition, decode_cdr, decode_ros1,  # noqa: F401
                                 grid_map_from_message, grid_map_layout, odometry_from_message,
                                 twist_from_message, typestore_for)
from taljax.bag.reader import (BagData, bag_info, check_topics, format_info, iter_bag, read_bag,  # noqa: F401
                               read_events, read_metadata)
from taljax.bag.sources import FORMATS, BagSource, find_bags, open_source  # noqa: F401
from taljax.bag.convert import convert  # noqa: F401  (after the readers it builds on)
