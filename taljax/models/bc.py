"""Behaviour cloning policy: (terrain ahead, robot state, relative goal) -> (throttle, steering).

The navigation baseline of the paper (BC). Inputs, all from what the robot observes:

* the terrain ahead: a ``look_shape`` grid of heights over ``look_length`` x ``look_width``
  metres, centred ``look_ahead`` m in front of the robot and aligned with its heading
  (:func:`taljax.patches.extract_patch`), relative to the map height under the robot,
  divided by ``height_scale``;
* the state: roll, pitch and the last increment's forward motion and yaw change;
* the goal in the heading frame: unit direction and distance (clipped to ``goal_clip``).

Two heads (``BCConfig.head``):

* ``"mean"``: the paper's regression, ``tanh`` of two outputs trained by MSE. Where the
  demonstrations disagree (left or right round a rock, forward or back) it learns their
  mean, a command no demonstration gave.
* ``"bins"``: a categorical distribution over ``bins`` evenly spaced values for each of
  throttle and steering, trained by cross-entropy on two-hot targets (the target's weight
  split between its two neighbouring bins, so that the expectation is the target). The
  command is the most likely bin, refined by the expectation over it and its two
  neighbours: the policy commits to one mode and still outputs values between bins.

Trained (``taljax train bc``) on recorded commands: the data-collection driver's with
hindsight goals (the pose ``goal_ticks`` later in the same block is the goal; the paper's
setting), or those of navigation trials recorded as bags, to the trial's own goal
(:func:`taljax.train.batches.bc_examples`). Variables: ``{"params": MLP}``.
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from taljax import patches
from taljax.interfaces import XY, YAW


HEADS = ("mean", "bins")       # taljax.train.config.BC_HEADS repeats it (that module imports no JAX)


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
    head: str = "mean"                   # "mean" (MSE regression) or "bins" (categorical)
    bins: int = 21                       # "bins": values per command, evenly spaced over [-1, 1]

    def validate(self) -> None:
        if min(self.look_shape) < 2 or self.look_length <= 0 or self.look_width <= 0:
            raise ValueError("the look-ahead grid needs at least 2 x 2 cells and positive size")
        if self.head not in HEADS:
            raise ValueError(f"unknown policy head {self.head!r}; choose from {', '.join(HEADS)}")
        if self.head == "bins" and self.bins < 3:
            raise ValueError(f"the bins head needs at least 3 bins a command, not {self.bins}")

    @property
    def resolution(self) -> float:
        return self.map_length / self.map_cells


class PolicyMLP(nn.Module):
    """``tanh`` hidden layers, then ``outputs`` linear units."""

    hidden: tuple[int, ...]
    outputs: int = 2

    @nn.compact
    def __call__(self, x):
        for i, f in enumerate(self.hidden):
            x = nn.tanh(nn.Dense(f, name=f"dense{i + 1}")(x))
        return nn.Dense(self.outputs, name="out")(x)


def bin_values(n: int) -> jnp.ndarray:
    """The ``[n]`` command values of the bins head, evenly spaced over [-1, 1]."""
    return jnp.linspace(-1.0, 1.0, n)


def two_hot(u, n: int):
    """Targets ``[..., n]`` for commands ``u [...]`` in [-1, 1]: the weight split between the
    two bins either side, so that ``two_hot(u) @ bin_values(n) == u``."""
    x = (jnp.clip(u, -1.0, 1.0) + 1.0) * 0.5 * (n - 1)
    lo = jnp.clip(jnp.floor(x), 0, n - 2)
    w = x - lo
    i = jnp.arange(n)
    return (i == lo[..., None]) * (1.0 - w)[..., None] + (i == lo[..., None] + 1) * w[..., None]


def decode_bins(logits):
    """Commands ``[...]`` from logits ``[..., n]``: the most likely bin, refined by the
    expectation over it and its two neighbours (one mode, never the mean of two)."""
    n = logits.shape[-1]
    k = jnp.argmax(logits, axis=-1)
    nb = jnp.clip(k[..., None] + jnp.arange(-1, 2), 0, n - 1)
    # The edge bins repeat themselves as their missing neighbour: count each bin once.
    once = jnp.concatenate([jnp.ones_like(nb[..., :1], bool), nb[..., 1:] != nb[..., :-1]], -1)
    lg = jnp.where(once, jnp.take_along_axis(logits, nb, -1), -jnp.inf)
    p = jax.nn.softmax(lg, axis=-1)
    return jnp.sum(p * bin_values(n)[nb], axis=-1)


@dataclasses.dataclass(frozen=True)
class BCPolicy:
    config: BCConfig = BCConfig()
    name = "bc"

    def __post_init__(self):
        self.config.validate()

    @property
    def n_features(self) -> int:
        return int(np.prod(self.config.look_shape)) + 4 + 3

    @property
    def n_outputs(self) -> int:
        return 2 if self.config.head == "mean" else 2 * self.config.bins

    def _mlp(self) -> PolicyMLP:
        return PolicyMLP(tuple(self.config.hidden), self.n_outputs)

    def init(self, key):
        return {"params": self._mlp().init(key, jnp.zeros((1, self.n_features)))["params"]}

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

    def outputs(self, variables, features):
        """The network's outputs from features ``[..., F]``: ``[..., 2]`` before ``tanh``
        (head ``"mean"``) or logits ``[..., 2, bins]`` (throttle, steering; ``"bins"``)."""
        y = self._mlp().apply({"params": variables["params"]}, features)
        return y if self.config.head == "mean" else y.reshape(*y.shape[:-1], 2, self.config.bins)

    def apply(self, variables, features):
        """Controls ``[..., 2]`` (throttle, steering) in [-1, 1] from features ``[..., F]``."""
        y = self.outputs(variables, features)
        return jnp.tanh(y) if self.config.head == "mean" else decode_bins(y)
