"""The hand-written optimiser against an independent NumPy Adam, analytic facts, and a quadratic."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from taljax import optim

# float32 Adam over 30 steps against a float64 reference: a few ulps per step, relative.
STEP_TOL = 1e-5


def _numpy_adam(params, grads_seq, lr_seq, b1=0.9, b2=0.999, eps=1e-8, wd=0.0):
    """Textbook Adam, written independently with explicit loops over the leaves (float64)."""
    p = {k: np.array(v, np.float64) for k, v in params.items()}
    m = {k: np.zeros_like(v) for k, v in p.items()}
    v = {k: np.zeros_like(x) for k, x in p.items()}
    out = []
    for t, (g, lr) in enumerate(zip(grads_seq, lr_seq), start=1):
        for k in p:
            m[k] = b1 * m[k] + (1 - b1) * g[k]
            v[k] = b2 * v[k] + (1 - b2) * g[k] ** 2
            mh = m[k] / (1 - b1 ** t)
            vh = v[k] / (1 - b2 ** t)
            p[k] = p[k] - lr * (mh / (np.sqrt(vh) + eps) + wd * p[k])
        out.append({k: x.copy() for k, x in p.items()})
    return out


@pytest.mark.parametrize("wd", [0.0, 0.01])
def test_adam_matches_numpy_step_by_step(wd):
    rng = np.random.default_rng(0)
    params = {"w": rng.standard_normal((4, 3)).astype(np.float32), "b": rng.standard_normal(3).astype(np.float32)}
    grads = [{k: rng.standard_normal(v.shape).astype(np.float32) for k, v in params.items()} for _ in range(30)]
    lrs = [float(optim.warmup_cosine(s, 1e-2, 5, 30)) for s in range(30)]
    ref = _numpy_adam(params, grads, lrs, wd=wd)
    cfg = optim.AdamConfig(weight_decay=wd)
    update = jax.jit(lambda g, s, p, lr: optim.adam_update(g, s, p, lr, cfg))
    p = jax.tree_util.tree_map(jnp.asarray, params)
    state = optim.adam_init(p)
    for t in range(30):
        p, state = update(jax.tree_util.tree_map(jnp.asarray, grads[t]), state, p, lrs[t])
        assert int(state.count) == t + 1
        for k in params:
            assert np.allclose(np.asarray(p[k]), ref[t][k], rtol=STEP_TOL, atol=STEP_TOL)


def test_first_step_moves_by_lr_times_sign():
    # Bias correction makes m_hat = g and v_hat = g^2 at t = 1: the step is lr * g / (|g| + eps).
    g = {"x": jnp.array([3.0, -0.5, 1e-3])}
    p = {"x": jnp.zeros(3)}
    p1, _ = optim.adam_update(g, optim.adam_init(p), p, 0.1)
    expected = -0.1 * np.array([3.0, -0.5, 1e-3]) / (np.abs([3.0, -0.5, 1e-3]) + 1e-8)
    assert np.allclose(np.asarray(p1["x"]), expected, rtol=1e-6)


def test_eps_is_outside_the_square_root():
    # With g tiny, eps inside the root would dominate differently: |step| = lr g / (g + eps).
    g = 1e-8
    p1, _ = optim.adam_update({"x": jnp.array([g])}, optim.adam_init({"x": jnp.zeros(1)}), {"x": jnp.zeros(1)}, 1.0)
    assert float(-p1["x"][0]) == pytest.approx(g / (g + 1e-8), rel=1e-3)         # 0.5
    assert float(-p1["x"][0]) != pytest.approx(g / math.sqrt(g * g + 1e-8), rel=1e-2)


def test_adam_finds_the_minimum_of_a_quadratic():
    a = jnp.array([[3.0, 0.5], [0.5, 1.0]])
    b = jnp.array([1.0, -2.0])
    loss = lambda p: 0.5 * p["x"] @ a @ p["x"] - b @ p["x"]
    x_star = np.linalg.solve(np.asarray(a), np.asarray(b))

    @jax.jit
    def step(p, s, i):
        lr = optim.warmup_cosine(i, 0.05, 50, 3000, final_fraction=0.01)
        return optim.adam_update(jax.grad(loss)(p), s, p, lr)

    p = {"x": jnp.zeros(2)}
    s = optim.adam_init(p)
    for i in range(3000):
        p, s = step(p, s, i)
    assert np.allclose(np.asarray(p["x"]), x_star, atol=1e-4)


def test_clip_by_global_norm():
    g = {"a": jnp.array([3.0, 0.0]), "b": jnp.array([[0.0, 4.0]])}   # norm 5
    clipped, n = optim.clip_by_global_norm(g, 1.0)
    assert float(n) == pytest.approx(5.0)
    assert float(optim.global_norm(clipped)) == pytest.approx(1.0, rel=1e-6)
    assert np.allclose(np.asarray(clipped["a"]), [0.6, 0.0])
    same, _ = optim.clip_by_global_norm(g, 10.0)
    assert np.array_equal(np.asarray(same["b"]), np.asarray(g["b"]))
    bad, n = optim.clip_by_global_norm({"a": jnp.array([np.nan, 1.0])}, 1.0)
    assert not np.isfinite(float(n))  # reported, not hidden


def test_warmup_cosine_schedule():
    f = lambda s: float(optim.warmup_cosine(s, 1.0, 10, 110, final_fraction=0.1))
    assert f(0) == pytest.approx(0.1) and f(9) == pytest.approx(1.0)
    assert f(10) == pytest.approx(1.0)
    assert f(60) == pytest.approx(0.1 + 0.9 * 0.5)                     # half-way down the cosine
    assert f(110) == pytest.approx(0.1) and f(500) == pytest.approx(0.1)
    vals = [f(s) for s in range(10, 111)]
    assert all(a >= b - 1e-7 for a, b in zip(vals, vals[1:]))          # monotone decay
    with pytest.raises(ValueError, match="must exceed"):
        optim.warmup_cosine(0, 1.0, 10, 10)
