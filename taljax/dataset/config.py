"""The data set's settings, topic presets and the map resampling to the model's grid."""

from __future__ import annotations

import dataclasses
import json
import os

import cv2
import numpy as np

from taljax.bag import REAL_TOPICS, SIM_TOPICS, Topics
from taljax.patches import PatchGeometry
from taljax.terrain import ElevationMap, fill_nearest


FORMAT_VERSION = 1
TOPIC_PRESETS = {"sim": SIM_TOPICS, "real": REAL_TOPICS}
SPLITS = {"train": 0, "test": 1}
GUARD = -1
# Stamps are integer nanoseconds; the tick grid is k / rate in float64. A microsecond of
# slack makes "at or before the tick" immune to that rounding.
TIME_EPS = 1e-6
# What a bag's data must be for a data set (refused with the bag and the message's stamp):
# Orientation quaternions: |w^2 + x^2 + y^2 + z^2 - 1| at most this. ROS's own bound (tf's, and
# RViz's QUATERNION_NORMALIZATION_TOLERANCE): what passes is normalised where it is used
# (geometry.slerp, euler_from_quat); what fails, zeros above all, would be NaN poses.
QUAT_NORM2_TOL = 1e-2
# Heights of an elevation map's known cells (NaN and +-inf cells are unknown, filled as
# before), metres: beyond +-1e4 m no terrain on Earth lies (8849 m up, 430 m down on land),
# whatever the map frame (odom, or one at absolute altitude); -1e30, -FLT_MAX are sentinels.
MAX_ABS_HEIGHT_M = 1e4
# ... and their spread within one map: a robot-centric map spans metres to tens of metres, over
# which a ground robot's terrain varies by metres (1 km would be a kilometre-high wall beside
# the robot), so a larger spread is a sentinel among real cells (-9999, a common no-data value).
MAX_MAP_RELIEF_M = 1e3


class DatasetError(ValueError):
    """Bad input for a data set (with the reason), or a data set that cannot be read."""


@dataclasses.dataclass(frozen=True)
class DatasetConfig:
    """How bags become a data set. Times in seconds, lengths in metres."""

    rate_hz: float = 10.0
    map_cells: int = 64
    map_length: float = 2.88
    odom_gap_s: float = 0.25
    cmd_timeout_s: float = 0.5
    map_timeout_s: float = 1.0
    max_speed: float = 5.0            # faster apparent motion between odometry samples = a reset
    min_map_known: float = 0.02       # maps with a smaller known fraction are unusable
    patches_per_map: int = 16
    path_fraction: float = 0.25       # share of patch poses taken from the driven path
    footprint: tuple[float, float] = (0.6, 0.4)
    block_s: float = 30.0
    test_fraction: float = 0.1
    seed: int = 0

    @property
    def map_resolution(self) -> float:
        return self.map_length / self.map_cells

    @property
    def patch_geometry(self) -> PatchGeometry:
        return PatchGeometry(self.map_resolution, *self.footprint)

    def validate(self) -> None:
        if not (self.rate_hz > 0 and self.map_cells >= 8 and self.map_length > 0):
            raise DatasetError("rate, map cells (>= 8) and map length must be positive")
        if not 0 < self.test_fraction < 1:
            raise DatasetError(f"test fraction must be in (0, 1), got {self.test_fraction}")
        if self.patch_geometry.half_diagonal >= self.map_length / 2:
            raise DatasetError("the footprint does not fit in the map")
        if self.patches_per_map < 0 or not 0 <= self.path_fraction <= 1:
            raise DatasetError("patches per map must be >= 0 and the path fraction in [0, 1]")


def load_topics(spec: str) -> Topics:
    """A topic preset name (``sim``, ``real``) or a JSON file ``{"odometry": ..., ...}``."""
    if spec in TOPIC_PRESETS:
        return TOPIC_PRESETS[spec]
    if not os.path.isfile(spec):
        raise DatasetError(f"--topics {spec!r}: not a preset ({', '.join(TOPIC_PRESETS)}) nor a file")
    try:
        with open(spec) as f:
            d = json.load(f)
        return dataclasses.replace(Topics(), **d)
    except (ValueError, TypeError) as e:
        raise DatasetError(f"--topics {spec}: not a JSON object of topic names ({e})") from None


# ---------------------------------------------------------------------------------------
# Maps

def resample_map(emap: ElevationMap, cfg: DatasetConfig) -> tuple[np.ndarray, np.ndarray] | None:
    """A decoded map -> (filled heights ``[n, n]`` float32, known ``[n, n]`` bool) on the model grid.

    Same extent: ``cv2.resize`` with area averaging; otherwise ``cv2.warpAffine`` (bilinear)
    over the model's extent, centred on the map centre. None if (almost) nothing is known.
    """
    filled, known = fill_nearest(emap.heights)
    if known.mean() < cfg.min_map_known:
        return None
    n, sx, sy = cfg.map_cells, *emap.heights.shape
    if (sx, sy) == (n, n) and abs(emap.resolution - cfg.map_resolution) < 1e-9:
        return filled, known
    same_extent = (abs(sx * emap.resolution - cfg.map_length) < emap.resolution
                   and abs(sy * emap.resolution - cfg.map_length) < emap.resolution)
    if same_extent:
        out = cv2.resize(filled, (n, n), interpolation=cv2.INTER_AREA)
        frac = cv2.resize(known.astype(np.float32), (n, n), interpolation=cv2.INTER_AREA)
    else:
        k = cfg.map_resolution / emap.resolution
        m = np.array([[k, 0, (sy - 1) / 2 - k * (n - 1) / 2], [0, k, (sx - 1) / 2 - k * (n - 1) / 2]])
        out = cv2.warpAffine(filled, m, (n, n), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        frac = cv2.warpAffine(known.astype(np.float32), m, (n, n), flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
    return out.astype(np.float32), frac >= 0.5
