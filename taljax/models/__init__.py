"""Kinodynamic models behind one protocol (:mod:`taljax.models.base`): ``embed_map(variables,
heights, center)`` once per plan, ``step(variables, ctx, x, u)`` per sample and step.

* ``tal``: Terrain-Attentive Learning, presets ``reference`` and ``fast`` (:mod:`.tal`);
* ``wmvct``: the paper's baseline, planar Ackermann + map z + attitude MLP (:mod:`.wmvct`);
* ``kinematic``: planar Ackermann with nominal gains, map z, plane-fit attitude (:mod:`.wmvct`);
* ``explicit``: TAL's heads fed the real footprint patch (:mod:`.explicit`);
* ``cv``: constant velocity, the floor (:mod:`.base`);
* ``bc``: a behaviour-cloning policy for navigation, not a dynamics model (:mod:`.bc`).
"""

from taljax.models.base import DT, ConstantVelocity, initial_state, rollout
from taljax.models.bc import BCConfig, BCPolicy
from taljax.models.explicit import ExplicitConfig, ExplicitPatch
from taljax.models.tal import TAL, TALConfig, param_counts, preset
from taljax.models.wmvct import WMVCT, WMVCTConfig

# Checkpointed models: the name stored in a checkpoint -> its config class.
CONFIGS = {"tal": TALConfig, "wmvct": WMVCTConfig, "kinematic": WMVCTConfig, "explicit": ExplicitConfig,
           "bc": BCConfig}


def from_config(config):
    """The model object for a config (TAL, WMVCT / kinematic, explicit-patch)."""
    if isinstance(config, TALConfig):
        return TAL(config)
    if isinstance(config, WMVCTConfig):
        return WMVCT(config)
    if isinstance(config, ExplicitConfig):
        return ExplicitPatch(config)
    if isinstance(config, BCConfig):
        return BCPolicy(config)
    raise TypeError(f"not a model config: {type(config).__name__}")


def kinematic(map_cells: int = 64, map_length: float = 2.88, patch_shape=(13, 9)) -> WMVCT:
    """The kinematic model (no training: nominal gains, :func:`WMVCT.init` gives its variables)."""
    return WMVCT(WMVCTConfig(map_cells, map_length, tuple(patch_shape), attitude="plane"))


__all__ = ["CONFIGS", "DT", "TAL", "BCConfig", "BCPolicy", "WMVCT", "ConstantVelocity", "ExplicitConfig", "ExplicitPatch", "TALConfig",
           "WMVCTConfig", "from_config", "initial_state", "kinematic", "param_counts", "preset", "rollout"]
