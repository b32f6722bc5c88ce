"""Behaviour cloning policy: (terrain ahead, robot state, relative goal) -> (throttle, steering).

The navigation baseline of the paper (BC). Inputs, all from what the robot observes:

* the terrain ahead: a ``look_shape`` grid of heights over ``look_length`` x ``look_width``
  metres, centred ``look_ahead`` m in front of the robot and aligned with its heading
  (:func:`taljax.patches.extract_patch`), relative to the map height under the robot,
  divided by ``height_scale``;
* the state: roll, pitch and the last increment's forward motion and yaw change;
* the goal in the heading frame: unit direction and distance (clipped to ``goal_clip``).

Trained (``taljax train bc``) on the data-collection driver's recorded commands with
hindsight goals: the pose ``goal_ticks`` later in the same block is the goal.
Variables: ``{"params": MLP}``.
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax.numpy as jnp
import numpy as np

from taljax import patches
from taljax.interfaces import XY, YAW


@dataclasses.dataclass(frozen=True)
class BCConfig:
    """Static configuration (hashable)."""

    map_cells: int = 64
    map_length: float = 2.88
    look_shape: tuple[int, int] = (13, 9)
    look_length: float = 1.2
    look_width: float = 0.8
    look_ahead: float = 0.45
    height_scale: float = 0.1
    goal_clip: float = 2.0
    goal_ticks: int = 30
    hidden: tuple[int, ...] = (128, 64)

    def validate(self) -> None:
        if min(self.look_shape) < 2 or self.look_length <= 0 or self.look_width <= 0:
            raise ValueError("the look-ahead grid needs at least 2 x 2 cells and positive size")

    @property
    def resolution(self) -> float:
        return self.map_length / self.map_cells


class PolicyMLP(nn.Module):
    hidden: tuple[int, ...]

    @nn.compact
    def __call__(self, x):
        for i, f in enumerate(self.hidden):
            x = nn.tanh(nn.Dense(f, name=f"dense{i + 1}")(x))
        return nn.tanh(nn.Dense(2, name="out")(x))


@dataclasses.dataclass(frozen=True)
class BCPolicy:
    config: BCConfig = BCConfig()
    name = "bc"

    def __post_init__(self):
        self.config.validate()

    @property
    def n_features(self) -> int:
        return int(np.prod(self.config.look_shape)) + 4 + 3

    def init(self, key):
        mlp = PolicyMLP(tuple(self.config.hidden))
        return {"params": mlp.init(key, jnp.zeros((1, self.n_features)))["params"]}

    def features(self, heights, center, pose, prev_delta, goal):
        """Policy input ``[F]`` for one robot: map ``[n, n]`` centred at world ``center [2]``,
        pose ``[6]``, last increment ``[6]``, goal world ``[2]`` (unbatched; ``vmap`` it)."""
        c = self.config
        n_l, n_w = c.look_shape
        res_l = c.look_length / (n_l - 1)
        cy, sy = jnp.cos(pose[YAW]), jnp.sin(pose[YAW])
        ahead = pose[XY] + c.look_ahead * jnp.stack([cy, sy]) - center
        # A heading-aligned grid over the look-ahead window, sampled bilinearly.
        a = (jnp.arange(n_l) - (n_l - 1) / 2) * res_l
        b = (jnp.arange(n_w) - (n_w - 1) / 2) * (c.look_width / (n_w - 1))
        xq = ahead[0] + cy * a[:, None] - sy * b[None, :]
        yq = ahead[1] + sy * a[:, None] + cy * b[None, :]
        look = patches.map_height(heights, c.resolution, jnp.stack([xq, yq], -1))
        ground = patches.map_height(heights, c.resolution, pose[XY] - center)
        rel = ((look - ground) / c.height_scale).reshape(-1)
        d = goal - pose[XY]
        gx, gy = cy * d[0] + sy * d[1], -sy * d[0] + cy * d[1]
        dist = jnp.sqrt(gx * gx + gy * gy) + 1e-6
        state = jnp.stack([pose[3], pose[4], prev_delta[0] * 10.0, prev_delta[5] * 10.0])
        goal_f = jnp.stack([gx / dist, gy / dist, jnp.minimum(dist, c.goal_clip) / c.goal_clip])
        return jnp.concatenate([rel, state, goal_f])

    def apply(self, variables, features):
        """Controls ``[..., 2]`` in [-1, 1] from features ``[..., F]``."""
        return PolicyMLP(tuple(self.config.hidden)).apply({"params": variables["params"]}, features)
