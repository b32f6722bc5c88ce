"""Kinodynamic models behind one protocol (:class:`taljax.interfaces.Model`): ``embed_map(variables,
heights, center)`` once per plan, ``step(variables, ctx, x, u)`` per sample and step.

* ``tal``: Terrain-Attentive Learning, presets ``reference`` and ``fast`` (:mod:`.tal`);
* ``wmvct``: the paper's baseline, planar Ackermann + map z + attitude MLP (:mod:`.wmvct`);
* ``kinematic``: planar Ackermann with nominal gains, map z, plane-fit attitude (:mod:`.wmvct`);
* ``explicit``: TAL's heads fed the real footprint patch (:mod:`.explicit`);
* ``cv``: constant velocity, the floor (:mod:`.base`);
* ``bc``: a behaviour-cloning policy for navigation, not a dynamics model (:mod:`.bc`).

:data:`REGISTRY` holds the checkpointed ones: the kind a checkpoint stores -> its config
class and how to build the model from it (:func:`from_config`).
"""

from __future__ import annotations

import dataclasses
from typing import Callable

from taljax.interfaces import Model, Policy
from taljax.models.base import DT, ConstantVelocity, initial_state, rollout
from taljax.models.bc import BCConfig, BCPolicy
from taljax.models.explicit import ExplicitConfig, ExplicitPatch
from taljax.models.tal import TAL, TALConfig, param_counts, preset
from taljax.models.wmvct import WMVCT, WMVCTConfig


@dataclasses.dataclass(frozen=True)
class ModelSpec:
    """One checkpointed model kind: its config class, its builder and a line for help texts."""

    name: str
    config: type
    build: Callable[[object], Model | Policy]
    description: str


REGISTRY: dict[str, ModelSpec] = {s.name: s for s in (
    ModelSpec("tal", TALConfig, TAL, "Terrain-Attentive Learning (presets fast, reference)"),
    ModelSpec("wmvct", WMVCTConfig, WMVCT, "planar Ackermann, map z, attitude MLP (the paper's baseline)"),
    ModelSpec("kinematic", WMVCTConfig, WMVCT, "planar Ackermann with nominal gains, plane-fit attitude"),
    ModelSpec("explicit", ExplicitConfig, ExplicitPatch, "TAL's heads on the real footprint patch"),
    ModelSpec("bc", BCConfig, BCPolicy, "behaviour-cloning navigation policy"),
)}
# A config class builds one model class (WMVCT's config serves "wmvct" and "kinematic").
_BUILDERS = {s.config: s.build for s in REGISTRY.values()}


def from_config(config) -> Model | Policy:
    """The model object for a config (:data:`REGISTRY`)."""
    build = _BUILDERS.get(type(config))
    if build is None:
        raise TypeError(f"not a model config: {type(config).__name__}")
    return build(config)


def kinematic(map_cells: int = 64, map_length: float = 2.88, patch_shape=(13, 9)) -> WMVCT:
    """The kinematic model (no training: nominal gains, :func:`WMVCT.init` gives its variables)."""
    return WMVCT(WMVCTConfig(map_cells, map_length, tuple(patch_shape), attitude="plane"))


__all__ = ["DT", "REGISTRY", "TAL", "BCConfig", "BCPolicy", "WMVCT", "ConstantVelocity", "ExplicitConfig",
           "ExplicitPatch", "Model", "ModelSpec", "Policy", "TALConfig", "WMVCTConfig", "from_config",
           "initial_state", "kinematic", "param_counts", "preset", "rollout"]
