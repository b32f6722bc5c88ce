"""Concrete model variables for tests of how a model wires its inputs."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from taljax.models import tal as T


def drawn(m, seed: int = 0):
    """Concrete variables of the model's shapes, drawn with NumPy (fan-in scaled weights,
    unit BatchNorm statistics, the default normalisation): generic values for tests of
    how the model wires and folds its inputs, without the slow initialisers."""
    abstract = jax.eval_shape(m.init, jax.random.PRNGKey(0))
    rng = np.random.default_rng(seed)

    def draw(s):
        fan_in = int(np.prod(s.shape[:-1])) if len(s.shape) > 1 else 100
        return jnp.asarray(rng.normal(0.0, 1.0 / np.sqrt(fan_in), s.shape), s.dtype)

    def stat(path, s):
        return jnp.ones(s.shape, s.dtype) if "var" in jax.tree_util.keystr(path) else jnp.zeros(s.shape, s.dtype)

    stats = jax.tree_util.tree_map_with_path(stat, abstract["batch_stats"])
    return {"params": jax.tree_util.tree_map(draw, abstract["params"]), "batch_stats": stats, "norm": T.default_norm()}
