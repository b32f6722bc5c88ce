"""The explicit-patch model: TAL's kinodynamics heads fed the real footprint patch.

Where TAL asks its attention encoder for a terrain representation at the query pose, this
model cuts the footprint patch out of the elevation map at every step
(:func:`taljax.patches.extract_patch`, bilinear) and feeds it, flattened, to the same map
branch and heads (:class:`taljax.models.tal.MapBranchOut`, :class:`taljax.models.tal.Heads`).
It tells what TAL's learned attention costs in accuracy and saves in compute.

Heights enter relative to the map's centre cell, divided by ``norm["map_scale"]``, as in
TAL; the output is TAL's residual increment (:func:`taljax.models.tal.to_increment`).
Variables: ``{"params": {"map_dense1", "map_branch", "heads"}, "norm": {...}}``.
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from taljax import patches
from taljax.interfaces import POSE, PREV, X, Y, YAW
from taljax.models import tal
from taljax.models.base import advance


@dataclasses.dataclass(frozen=True)
class ExplicitConfig:
    """Static configuration (hashable). Branch sizes are TAL's (:class:`taljax.models.tal.TALConfig`)."""

    map_cells: int = 64
    map_length: float = 2.88
    patch_shape: tuple[int, int] = (13, 9)
    map_branch: tuple[int, int] = (128, 16)
    state_branch: tuple[int, int] = (8, 16)
    control_branch: tuple[int, int] = (8, 16)
    head_hidden: int = 16

    def validate(self) -> None:
        if self.map_cells < 2 or self.map_length <= 0 or min(self.patch_shape) < 2:
            raise ValueError("the map needs at least 2 cells, a positive length and a patch of at least 2 x 2")

    @property
    def resolution(self) -> float:
        return self.map_length / self.map_cells

    @property
    def patch_geometry(self) -> patches.PatchGeometry:
        return patches.PatchGeometry.of_shape(self.resolution, self.patch_shape)


@dataclasses.dataclass(frozen=True)
class ExplicitPatch:
    """The explicit-patch model for one configuration (frozen, hashable)."""

    config: ExplicitConfig = ExplicitConfig()
    name = "explicit"

    def __post_init__(self):
        self.config.validate()
        if self.config.patch_geometry.shape != tuple(self.config.patch_shape):
            raise ValueError(f"patch shape {self.config.patch_shape} does not match the map resolution")

    @property
    def modules(self) -> dict[str, nn.Module]:
        c = self.config
        return {"map_dense1": nn.Dense(c.map_branch[0]), "map_branch": tal.MapBranchOut(c), "heads": tal.Heads(c)}

    def init(self, key):
        c = self.config
        mods = self.modules
        keys = dict(zip(mods, jax.random.split(key, len(mods))))
        n = int(np.prod(c.patch_shape))
        dummy = {"map_dense1": (jnp.zeros((1, n)),), "map_branch": (jnp.zeros((1, c.map_branch[0])),),
                 "heads": (jnp.zeros((1, c.map_branch[1])), jnp.zeros((1, 6)), jnp.zeros((1, 2)))}
        params = {k: m.init(keys[k], *dummy[k])["params"] for k, m in mods.items()}
        return {"params": params, "norm": tal.default_norm()}

    def _apply(self, variables, name, *args):
        return self.modules[name].apply({"params": variables["params"][name]}, *args)

    def predict_normalised(self, variables, patch_rel, prev_delta, control):
        """Batched core: relative patches ``[B, n_l, n_w]`` (metres above the map centre cell),
        last increments ``[B, 6]``, controls ``[B, 2]`` -> normalised residuals ``[B, 6]``."""
        nm = variables["norm"]
        x = (patch_rel / nm["map_scale"]).reshape(patch_rel.shape[:-2] + (-1,))
        zm = self._apply(variables, "map_branch", self._apply(variables, "map_dense1", x))
        s = (prev_delta - nm["state_mean"]) / nm["state_std"]
        u = (control - nm["control_mean"]) / nm["control_std"]
        return self._apply(variables, "heads", zm, s, u)

    def embed_map(self, variables, heights, center):
        heights = jnp.asarray(heights, jnp.float32)
        n = self.config.map_cells
        return {"center": jnp.asarray(center, jnp.float32), "heights": heights, "ref": heights[n // 2, n // 2]}

    def patch(self, ctx, pose):
        """Footprint patch ``[n_l, n_w]`` (metres above the map centre cell) at a world pose ``[6]``."""
        pm = jnp.stack([pose[X] - ctx["center"][0], pose[Y] - ctx["center"][1], pose[YAW]])
        return patches.extract_patch(ctx["heights"], self.config.patch_geometry, pm) - ctx["ref"]

    def step(self, variables, ctx, x, u):
        pose, prev = x[POSE], x[PREV]
        d_n = self.predict_normalised(variables, self.patch(ctx, pose)[None], prev[None], u[None])[0]
        return advance(pose, tal.to_increment(variables, d_n, pose, prev))
