"""TAL: exact parameter counts, shapes, the exact fold of the fast preset, step semantics."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from taljax import geometry
from taljax.models import tal as T

from _variables import drawn as _drawn

# The bound on the folded fast step against the unfolded model.
FOLD_TOL = 1e-5
# float32 network arithmetic.
F32_TOL = 1e-5
# The batched rollout regroups the same products (fused heads, folded normalisation) and
# 20 steps compound the round-off: states (metres, radians) agree to a few float32 ulps of
# their magnitude (below 1) per step.
ROLLOUT_TOL = 1e-5


def _conv(cin, cout, k):
    return cin * cout * k * k + cout


def _dense(i, o):
    return i * o + o


def _expected_counts(preset, ta_hidden=64):
    e_m = (_conv(1, 8, 3) + 2 * 8 + _conv(8, 16, 5) + 2 * 16 + _conv(16, 18, 5) + _conv(18, 64, 3)
           + _conv(64, 128, 3) + _conv(128, 160, 3))
    if preset == "reference":
        e_ta = _dense(4, ta_hidden) + 2 * ta_hidden + _dense(ta_hidden, 5760) + 2 * 5760
        fusion = _dense(5760, 2304) + 2 * 2304
    else:
        e_ta = _dense(4, ta_hidden) + 2 * ta_hidden + _dense(ta_hidden, 5760)
        fusion = _dense(160, 64)
    d_tp = _conv(64, 32, 3) + _conv(32, 16, 3) + _conv(16, 8, 3) + _conv(8, 1, 3)
    heads = (_dense(2304, 128) + _dense(128, 16) + _dense(6, 8) + _dense(8, 16) + _dense(2, 8) + _dense(8, 16)
             + _dense(48, 16) + _dense(16, 4) + _dense(48, 16) + _dense(16, 2))
    return {"e_m": e_m, "e_ta": e_ta, "fusion": fusion, "d_tp": d_tp, "e_sa+p_kd": heads,
            "total": e_m + e_ta + fusion + d_tp + heads}


# Counts and shapes need no numbers: abstract variables (jax.eval_shape traces, never
# compiles) spare the op-by-op initialisation, about 20 s for the reference preset here.
@pytest.fixture(scope="module", params=T.PRESETS)
def model(request):
    m = T.TAL(T.preset(request.param))
    return m, jax.eval_shape(m.init, jax.random.PRNGKey(0))


@pytest.fixture(scope="module")
def initialised(model):
    return model[0], _drawn(model[0])


def test_exact_parameter_counts(model):
    m, v = model
    counts = T.param_counts(v)
    assert counts == _expected_counts(m.config.preset)
    if m.config.preset == "reference":
        assert counts["total"] == 14_267_113                         # the reference's ~14.3 M
        assert counts["fusion"] / counts["total"] > 0.9              # the dense fusion dominates
    else:
        assert counts["total"] == 987_945
        assert counts["total"] * 4 < 10 * 2**20                       # a float32 checkpoint under 10 MB


def test_shapes_of_every_intermediate(model):
    m, v = model
    h = jax.ShapeDtypeStruct((3, 64, 64), jnp.float32)
    pm = jax.ShapeDtypeStruct((3, 3), jnp.float32)
    six, two = jax.ShapeDtypeStruct((3, 6), jnp.float32), jax.ShapeDtypeStruct((3, 2), jnp.float32)

    def shape(f, *args):
        return jax.eval_shape(f, v, *args).shape

    assert shape(lambda v, h: m.map_embedding(v, h)[0], h) == (3, 6, 6, 160)
    assert shape(lambda v, pm: m._apply(v, "e_ta_hidden", m.query(pm)), pm) == (3, 64)
    assert shape(lambda v, pm: m._apply(v, "e_ta_out", m._apply(v, "e_ta_hidden", m.query(pm))), pm) == (3, 6, 6, 160)
    assert shape(lambda v, h, pm: m.terrain(v, m.map_embedding(v, h)[0], pm), h, pm) == (3, 6, 6, 64)
    assert shape(lambda v, h, pm: m.reconstruct(v, h, pm)[0], h, pm) == (3, 13, 9)
    assert shape(lambda v, h, pm, d, u: m.predict_normalised(v, m.map_embedding(v, h)[0], pm, d, u),
                 h, pm, six, two) == (3, 6)
    step = jax.eval_shape(lambda v, h: m.step(v, m.embed_map(v, h[0], jnp.zeros(2)),
                                              T.initial_state(jnp.zeros(6)), jnp.zeros(2)), v, h)
    assert step.shape == (12,)


def test_encoder_plan_reaches_6x6_for_the_real_robot_map():
    plan = T.encoder_plan(T.preset("reference", map_cells=360))
    assert [p[2] for p in plan] == [1, 2, 2, 2, 2, 2]               # 360 -> 180 -> 90 -> 45 -> 23 -> 12 -> 6
    m = T.TAL(T.preset("reference", map_cells=360))
    v = jax.eval_shape(m.init, jax.random.PRNGKey(1))
    z = jax.eval_shape(lambda v, h: m.map_embedding(v, h)[0], v, jax.ShapeDtypeStruct((1, 360, 360), jnp.float32))
    assert z.shape == (1, 6, 6, 160)
    assert T.param_counts(v)["total"] == 14_267_113                  # counts do not depend on map size
    with pytest.raises(ValueError, match="too small"):
        T.preset("fast", map_cells=8)


def test_fast_fold_is_exact():
    m = T.TAL(T.preset("fast"))
    v = _drawn(m, seed=3)
    # Non-trivial normalisation so the fold is checked with it in place.
    v["norm"] = {**v["norm"], "state_mean": jnp.full(6, 0.01), "state_std": jnp.full(6, 0.3),
                 "control_mean": jnp.array([0.2, 0.0]), "control_std": jnp.array([0.4, 0.6])}
    rng = np.random.default_rng(2)
    h = jnp.asarray(0.3 * rng.standard_normal((64, 64)), jnp.float32)
    center = jnp.array([0.5, -0.4])
    ctx = jax.jit(m.embed_map)(v, h, center)
    assert ctx["M"].shape == (64, 128) and ctx["c"].shape == (128,)
    n = 256
    poses = np.stack([rng.uniform(-1, 1, n) + 0.5, rng.uniform(-1, 1, n) - 0.4, rng.normal(0, 0.05, n),
                      rng.normal(0, 0.1, n), rng.normal(0, 0.1, n), rng.uniform(-np.pi, np.pi, n)], 1)
    xs = jnp.asarray(np.concatenate([poses, 0.05 * rng.standard_normal((n, 6))], 1), jnp.float32)
    us = jnp.asarray(rng.uniform(-1, 1, (n, 2)), jnp.float32)
    folded = jax.jit(jax.vmap(m.step, in_axes=(None, None, 0, 0)))(v, ctx, xs, us)
    z_m, _ = m.map_embedding(v, h[None])
    pm = jnp.stack([xs[:, 0] - center[0], xs[:, 1] - center[1], xs[:, 5]], 1)
    d = m.predict_normalised(v, jnp.broadcast_to(z_m, (n,) + z_m.shape[1:]), pm, xs[:, 6:], us)
    unfolded = T.to_increment(v, d, xs[:, :6], xs[:, 6:])
    assert np.abs(np.asarray(folded[:, 6:]) - np.asarray(unfolded)).max() < FOLD_TOL


@pytest.mark.parametrize("preset", T.PRESETS)
def test_batched_rollout_is_the_rollout_of_the_step(preset):
    """TAL's batched rollout (control branch for all steps at once, fused heads; ``fast``
    only, ``reference`` falls back to vmap of its step) gives the states of
    :func:`taljax.models.base.rollout` of :meth:`TAL.step` for every sample."""
    from taljax.interfaces import BatchedRollout
    from taljax.models import base

    m = T.TAL(T.preset(preset))
    assert isinstance(m, BatchedRollout)
    v = _drawn(m, seed=4)
    v["norm"] = {**v["norm"], "state_mean": jnp.full(6, 0.01), "state_std": jnp.full(6, 0.3),
                 "control_mean": jnp.array([0.2, 0.0]), "control_std": jnp.array([0.4, 0.6]),
                 "delta_mean": jnp.full(6, 0.002), "delta_std": jnp.full(6, 0.02)}
    rng = np.random.default_rng(5)
    ctx = jax.jit(m.embed_map)(v, jnp.asarray(0.2 * rng.standard_normal((64, 64)), jnp.float32),
                               jnp.array([0.3, -0.2]))
    k, h = (64, 20) if preset == "fast" else (4, 3)     # reference: 14 M multiply-adds a step
    x0 = jnp.asarray([0.2, -0.1, 0.05, 0.04, -0.02, 0.7, 0.01, 0.0, 0.0, 0.04, -0.02, 0.01], jnp.float32)
    us = jnp.asarray(rng.uniform(-1, 1, (k, h, 2)), jnp.float32)
    batched = jax.jit(lambda v, c, u: base.batched_rollout(m, v, c, x0, u))(v, ctx, us)
    single = jax.jit(jax.vmap(lambda v, c, u: base.rollout(m, v, c, x0, u), in_axes=(None, None, 0)))(v, ctx, us)
    assert batched.shape == (k, h, 12)
    # Its step takes and gives the samples as the last axis, [12, K] (base.samples_axis).
    assert base.samples_axis(m) == 1
    aux, inputs = m.rollout_inputs(v, ctx, us)
    first = m.step_batch(aux, base.batch_states(m, x0, k), jax.tree_util.tree_map(lambda a: a[0], inputs))
    assert first.shape == (12, k)
    np.testing.assert_allclose(np.asarray(first).T, np.asarray(single[:, 0]), atol=ROLLOUT_TOL)
    assert np.abs(np.asarray(batched) - np.asarray(single)).max() < ROLLOUT_TOL
    assert np.abs(np.asarray(single[:, -1, :2] - x0[:2])).max() > 0.01   # the robot moved: a real check


# float32 angles of up to 3 pi: the wrap's one rounding and atan2's, sin's and cos's, each an
# ulp or two of pi (2.4e-7).
WRAP_TOL = 1e-6


def test_batched_wrap_is_the_steps_wrap():
    """The batched step's yaw wrap (nearest multiple of 2 pi) against the step's
    atan2(sin, cos) (geometry.apply_heading_delta) in float64, across the branch cut."""
    from taljax.models.tal_rollout import wrap_yaw

    a = np.concatenate([np.linspace(-3 * np.pi, 3 * np.pi, 20001), [np.pi, -np.pi, 0.0]]).astype(np.float32)
    w = np.asarray(jax.jit(wrap_yaw)(jnp.asarray(a)), np.float64)
    ref = np.arctan2(np.sin(a.astype(np.float64)), np.cos(a.astype(np.float64)))
    assert np.all(np.abs(w) <= np.pi + WRAP_TOL)
    # the same heading (at the cut one side may give pi and the other -pi)
    assert np.abs(np.angle(np.exp(1j * (w - ref)))).max() < WRAP_TOL
    assert np.abs(w - ref)[np.abs(ref) < np.pi - 1e-3].max() < WRAP_TOL
    assert float(w[-1]) == 0.0 and abs(w[-3]) == pytest.approx(np.pi, abs=WRAP_TOL)


def test_step_integrates_the_increment_in_the_heading_frame(initialised):
    m, v = initialised
    # Zero output spread: the network's output is exactly the normalisation mean, a
    # residual on the last increment (dx, dy, dz, dyaw) and on the attitude (roll, pitch).
    resid = jnp.array([0.05, 0.01, 0.002, 0.1, -0.2, 0.03])
    v = dict(v, norm={**v["norm"], "delta_mean": resid, "delta_std": jnp.zeros(6)})
    ctx = m.embed_map(v, jnp.zeros((64, 64)), jnp.zeros(2))
    pose = jnp.array([0.3, -0.2, 0.1, 0.15, -0.05, 2.0])
    last = jnp.array([0.02, -0.01, 0.001, 0.15, -0.05, 0.01])
    x1 = m.step(v, ctx, T.initial_state(pose, last), jnp.array([0.5, 0.1]))
    delta = np.array([0.05 + 0.02, 0.01 - 0.01, 0.002 + 0.001, 0.15 + 0.1, -0.05 - 0.2, 0.03 + 0.01])
    assert np.allclose(np.asarray(x1[6:]), delta, atol=F32_TOL)
    expected = geometry.apply_heading_delta(np.asarray(pose, np.float64), delta)
    assert np.allclose(np.asarray(x1[:6]), expected, atol=F32_TOL)
    assert float(x1[3]) == pytest.approx(0.25, abs=F32_TOL)


def test_terrain_enters_relative_to_the_map_centre(initialised):
    m, v = initialised
    rng = np.random.default_rng(4)
    h = jnp.asarray(0.2 * rng.standard_normal((64, 64)), jnp.float32)
    x = T.initial_state(jnp.array([0.1, 0.1, 0.0, 0.0, 0.0, 0.5]))
    u = jnp.array([0.6, 0.2])
    a = m.step(v, m.embed_map(v, h, jnp.zeros(2)), x, u)
    b = m.step(v, m.embed_map(v, h + 0.7, jnp.zeros(2)), x, u)     # the same terrain, 0.7 m higher
    assert np.allclose(np.asarray(a), np.asarray(b), atol=F32_TOL)


def test_bad_config():
    with pytest.raises(ValueError, match="unknown TAL preset"):
        T.preset("huge")
    with pytest.raises(ValueError, match="160 channels"):
        T.TAL(dataclasses.replace(T.preset("fast"), encoder_channels=(8, 16, 18, 64, 128, 100)))


def test_cli_model_info(capsys):
    import json

    from taljax import cli

    assert cli.main(["model", "info", "fast", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["params"] == _expected_counts("fast")
    assert cli.main(["model", "info", "huge"]) == 2
    assert "huge: not a preset (reference, fast) nor a checkpoint" in capsys.readouterr().err


# The map encoder's first layer is written as a matrix product (T.SingleChannelConv) for
# speed; it must be the library convolution's values.
# Nine products summed: a few float32 ulps of values of order 1 on any backend.
CONV_TOL = 1e-6


@pytest.mark.parametrize("n, k, batch", [(64, 3, (1,)), (33, 3, (7,)), (20, 4, (2, 3)), (16, 5, ())])
def test_single_channel_conv_is_the_convolution(n, k, batch):
    """Same parameters (names, shapes, initial values) as nn.Conv and, on XLA:CPU, the same
    bits: both compute each output as one sequential fused multiply-add chain over the taps.
    On CPU a difference here means the navigation results (closed loops amplify round-off)
    would need regenerating: the test is that alarm."""
    import flax.linen as nn

    ref = nn.Conv(8, (k, k), padding="SAME")
    new = T.SingleChannelConv(8, k)
    x = jnp.asarray(np.random.default_rng(n).normal(size=batch + (n, n, 1)), jnp.float32)
    key = jax.random.PRNGKey(k)
    v_ref, v_new = ref.init(key, x), new.init(key, x)
    assert jax.tree_util.tree_structure(v_ref) == jax.tree_util.tree_structure(v_new)
    for a, b in zip(jax.tree_util.tree_leaves(v_ref), jax.tree_util.tree_leaves(v_new)):
        assert a.shape == b.shape and bool(jnp.all(a == b))
    v = {"params": {"kernel": v_ref["params"]["kernel"], "bias": jnp.linspace(-0.5, 0.5, 8)}}
    y_ref = np.asarray(jax.jit(ref.apply)(v, x))
    y_new = np.asarray(jax.jit(new.apply)(v, x))
    assert y_new.shape == y_ref.shape == batch + (n, n, 8)
    assert np.abs(y_new - y_ref).max() < CONV_TOL
    if jax.default_backend() == "cpu":
        assert np.array_equal(y_new, y_ref), "no longer bitwise nn.Conv's values on this XLA:CPU"


def test_unfolded_context_steps_as_the_folded_one():
    """TAL.context (the embedding kept, nothing folded) is the same model for fast: one
    step and the planner's batched rollout (which falls back to vmap of the step)."""
    from taljax.models import base

    m = T.TAL(T.preset("fast"))
    v = _drawn(m, seed=5)
    rng = np.random.default_rng(5)
    h = jnp.asarray(0.3 * rng.standard_normal((64, 64)), jnp.float32)
    center = jnp.array([0.2, 0.1])
    folded = jax.jit(m.embed_map)(v, h, center)
    unfolded = m.context(m.map_embedding(v, h[None])[0][0], center)
    assert "M" in folded and set(unfolded) == {"center", "z_m"}
    x0 = T.initial_state(jnp.array([0.3, 0.0, 0.05, 0.02, -0.01, 0.4]))
    controls = jnp.asarray(rng.uniform(-1, 1, (3, 5, 2)), jnp.float32)
    a = jax.jit(lambda c: base.batched_rollout(m, v, c, x0, controls))(folded)
    b = jax.jit(lambda c: base.batched_rollout(m, v, c, x0, controls))(unfolded)
    assert np.abs(np.asarray(a) - np.asarray(b)).max() < ROLLOUT_TOL
