"""The peer benchmark's torch copy of TAL fast's step computes what the JAX step does
(skipped without the optional ``peers`` extra: ``pip install '.[peers]'``)."""

import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

torch = pytest.importorskip("torch")
sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))
from _peers import TorchTALStep  # noqa: E402

from taljax import checkpoint as ckpt  # noqa: E402

# float32 in both, the same operations in another order (torch's and XLA's reductions,
# LayerNorm over 64 features, transcendental approximations): round-off, a few ulps of
# values of order 1.
PEER_TOL = 1e-5


def test_the_torch_step_is_the_jax_step():
    c = ckpt.load_default()
    v = jax.tree_util.tree_map(jnp.asarray, c.variables)
    rng = np.random.default_rng(0)
    ctx = c.model.embed_map(v, jnp.asarray(rng.normal(0, 0.05, (64, 64)), jnp.float32), jnp.array([0.2, -0.1]))
    n = 512
    poses = np.stack([rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), rng.normal(0.06, 0.02, n),
                      rng.normal(0, 0.1, n), rng.normal(0, 0.1, n), rng.uniform(-np.pi, np.pi, n)], 1)
    x = np.concatenate([poses, 0.03 * rng.standard_normal((n, 6))], 1).astype(np.float32)
    u = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
    want = np.asarray(jax.vmap(c.model.step, in_axes=(None, None, 0, 0))(v, ctx, jnp.asarray(x), jnp.asarray(u)))
    got = TorchTALStep(v, ctx)(torch.as_tensor(x), torch.as_tensor(u)).numpy()
    err = np.abs(got - want)
    err[:, 5] = np.abs(np.angle(np.exp(1j * (got[:, 5] - want[:, 5]))))   # yaw: on the circle
    assert err.max() < PEER_TOL
