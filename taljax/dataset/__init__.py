"""Training data sets from robot bags (ROS 1, ROS 2 sqlite3 / MCAP): aligned ticks, transitions, terrain patches, split.

One builder serves the simulator's bags and a real robot's (topics and map sizes differ;
see :data:`TOPIC_PRESETS`). For each bag, streamed message by message (a bag whose data no
data set may hold is refused with the message's stamp: odometry of non-unit orientations,
:data:`QUAT_NORM2_TOL`, or non-finite positions; non-finite commands; maps of absurd heights,
:data:`MAX_ABS_HEIGHT_M`, :data:`MAX_MAP_RELIEF_M`):

1. **Chunks**: odometry stamps that go backwards start a new chunk (each chunk has its own
   clock); duplicated stamps are dropped.
2. **Ticks** at the model rate (default 10 Hz), on the global grid ``k / rate``: odometry
   interpolated (position and twist linearly, orientation by slerp), the command in force
   (the newest at or before the tick, no older than ``cmd_timeout_s``), the newest map
   published at or before the tick (no older than ``map_timeout_s``; maps are stale, as on
   a robot). Odometry gaps longer than ``odom_gap_s``, jumps faster than ``max_speed``,
   and ``reset`` events split the odometry; a tick missing command or map ends a segment.
   A **segment** is a run of consecutive complete ticks; no transition spans two.
3. **Maps** are decoded with the grid_map conventions (:mod:`taljax.bag`), their unknown
   cells filled with the nearest known value (a validity mask is kept), and resampled to
   the model's map (``map_cells`` over ``map_length``) with OpenCV. Each map is stored once;
   ticks refer to it by index.
4. **Patches** for pretraining: for every used map, ``patches_per_map`` query poses in the
   map frame with the footprint inside the map (uniform, plus a share ``path_fraction``
   taken from the driven path through the map: the ticks of the segments that use it),
   each with its yaw-aligned footprint patch (:mod:`taljax.patches`).

A bag given twice, a byte copy, or the same recording in other bytes (a ROS 1 bag and its
MCAP conversion: the digest of what the data set takes from it, ``content_sha256``) is read
once and listed in the manifest's ``duplicates``.

Then the **split**: each segment is cut into blocks of ``block_s`` seconds with one guard
tick between neighbouring blocks; per terrain kind (rocks / planar / ...), a seeded
draw puts about ``test_fraction`` of the transitions' blocks in the test split. A map used
on both sides would leak, so its test-side ticks become guards. Normalisation statistics
come from the train split.

Map frame: origin at the map centre, axes of the map's frame (``odom``), z unchanged.

Storage (a directory, every array a ``.npy`` readable with memory mapping):
``tick_*`` per tick, ``trans_*`` per transition (``trans_tick[n] = i``: x_t is tick i,
x_t+1 is tick i+1), ``map_*`` per map, ``patch_*`` per patch, ``manifest.json`` and
``stats.json``. :class:`Dataset` loads it, checking every index array against what it
indexes and that no file it reads lies outside the data set.

Modules: :mod:`~taljax.dataset.config` (settings, map resampling), :mod:`~taljax.dataset.align`
(one bag: read, chunk, interpolate, segment), :mod:`~taljax.dataset.builder` (the build, split
and statistics), :mod:`~taljax.dataset.store` (loading and views).
"""

from taljax.dataset.align import BagPart, process_bag  # noqa: F401
from taljax.dataset.builder import _assemble, _ignore_sigint, build, expand_inputs, is_dataset  # noqa: F401
from taljax.dataset.split import assign_split, split_warnings  # noqa: F401
from taljax.dataset.config import (FORMAT_VERSION, GUARD, MAX_ABS_HEIGHT_M, MAX_MAP_RELIEF_M,  # noqa: F401
                                   QUAT_NORM2_TOL, SPLITS, TIME_EPS, TOPIC_PRESETS, DatasetConfig, DatasetError,
                                   load_topics, resample_map)
from taljax.dataset.store import Dataset, DatasetView, info, pad_rows  # noqa: F401
from taljax.terrain import ElevationMap, fill_nearest  # noqa: F401  (part of the data-set API too)
