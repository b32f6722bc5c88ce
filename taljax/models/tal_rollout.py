"""TAL ``fast``'s rollout of all samples at once (:class:`taljax.interfaces.BatchedRollout`).

The same function as :meth:`taljax.models.tal.TAL.step` under ``vmap`` (to float32
round-off), rearranged so that a step of ``K`` samples runs fewer, larger operations:

* **the samples are the last axis**: a state batch is ``[12, K]`` and every layer's
  activations ``[features, K]``, so each product is ``W^T [out, in] @ [in, K]`` with the
  long dimension contiguous, the pose's components are rows (no strided columns to gather
  for the query, the SE(2) update and the cost's probes), and LayerNorm's statistics
  are sums of rows. On the 2-core development machine a whole 400 x 20 plan ran about 10%
  faster than with ``[K, features]`` (``benchmarks/plan_profile.py``);
* the control branch depends on the controls alone, which a plan knows for every step
  before it starts: it runs once for all ``[H, K]`` (one large product instead of ``H``
  small ones), together with its share of both heads' first layers;
* the map and state branches' second layers are linear, and so is the heads' first
  layer on their outputs: the state branch's is folded into the heads (``[32, 8]``), and
  both heads' first layers run as one ``[32, 24]`` product;
* both heads' second layers are one block-diagonal ``[6, 32]`` product, its rows in the
  output order;
* the new yaw is wrapped by subtracting the nearest multiple of ``2 pi`` (:func:`wrap_yaw`),
  not by ``atan2`` of its sine and cosine.

Per step that leaves the attention encoder's first layer, the folded ``[128, F]`` product
(:meth:`~taljax.models.tal.TAL.fold`), the map branch's ``[16, 128]``, the state
branch's first layer and the two fused heads' products.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from taljax.interfaces import ATTITUDE, POSE, PREV, X, XYZ, Y, YAW, Z

# flax.linen.LayerNorm's default, which the attention encoder's hidden layer uses.
LN_EPSILON = 1e-6
TWO_PI = np.float32(2 * np.pi)


def _first_head_layer(config, heads):
    """Both heads' first layers as one: kernel rows for the map, state and control
    features ``([16, 32], [16, 32], [16, 32])`` and the bias ``[32]`` (motion, then attitude)."""
    w1 = jnp.concatenate([heads["motion1"]["kernel"], heads["attitude1"]["kernel"]], axis=1)
    b1 = jnp.concatenate([heads["motion1"]["bias"], heads["attitude1"]["bias"]])
    n_m, n_s = config.map_branch[1], config.state_branch[1]
    return (w1[:n_m], w1[n_m:n_m + n_s], w1[n_m + n_s:]), b1


def _col(b):
    return b[:, None]


def _wt(w, x):
    """``w^T @ x`` for a kernel ``w [in, out]`` and activations ``x [in, K]`` -> ``[out, K]``:
    the kernel's first axis contracted as it is stored. XLA:CPU emits this product itself;
    with the kernel transposed beforehand (``[out, in] @ [in, K]``) it became a library
    (YNN) call, which for the folded ``[128, 64] @ [64, 400]`` took 80 us a step against 50."""
    return jax.lax.dot_general(w, x, (((0,), (0,)), ((), ())))


def fused_weights(config, variables, ctx) -> dict:
    """Once per plan: the weights a batched step uses (kernels ``[in, out]`` for
    :func:`_wt`, biases ``[out, 1]``), from ``variables`` and the map's folded ``ctx``
    (:meth:`~taljax.models.tal.TAL.embed_map`)."""
    p, nm = variables["params"], variables["norm"]
    hd = p["heads"]
    (w1_m, w1_s, _), b1 = _first_head_layer(config, hd)
    mb, s2 = p["map_branch"]["dense2"], hd["state2"]
    # Second layers: block-diagonal, columns [dx, dy, dz, roll, pitch, dyaw] (Heads' order).
    m2, a2 = hd["motion2"], hd["attitude2"]
    n_h = m2["kernel"].shape[0]
    w2 = jnp.zeros((2 * n_h, 6), jnp.float32)
    w2 = w2.at[:n_h, jnp.array([0, 1, 2, 5])].set(m2["kernel"]).at[n_h:, 3:5].set(a2["kernel"])
    b2 = jnp.concatenate([m2["bias"][:3], a2["bias"], m2["bias"][3:]])
    # The state branch's input normalisation, folded into its first layer.
    s1 = hd["state1"]
    ws1 = s1["kernel"] / _col(nm["state_std"])
    bs1 = s1["bias"] - (nm["state_mean"] / nm["state_std"]) @ s1["kernel"]
    att = p["e_ta_hidden"]
    failure = {}
    if "failure" in p:      # the failure head (TALConfig.failure_hidden), for failure_batch
        f1, f2 = p["failure"]["dense1"], p["failure"]["dense2"]
        failure = {"w_f1": f1["kernel"], "b_f1": _col(f1["bias"]), "w_f2": f2["kernel"], "b_f2": _col(f2["bias"])}
        if config.failure_motion:     # the last increment's rows, normalised as the head was trained
            failure.update(f_mean=_col(nm["state_mean"]), f_std=_col(nm["state_std"]))
    return {**failure, "center": ctx["center"],
            "w_q": att["dense"]["kernel"], "b_q": _col(att["dense"]["bias"]),              # [4, F]
            "ln_scale": _col(att["ln"]["scale"]), "ln_bias": _col(att["ln"]["bias"]),
            "M": ctx["M"], "c": _col(ctx["c"]), "w_map": mb["kernel"],                     # [F, 128], [128, 16]
            "w_s1": ws1, "b_s1": _col(bs1),                                                # [6, 8]
            "w1": jnp.concatenate([w1_m, s2["kernel"] @ w1_s]),                            # [16 + 8, 2 * hidden]
            "b1": _col(b1 + mb["bias"] @ w1_m + s2["bias"] @ w1_s), "w2": w2, "b2": _col(b2),
            "delta_mean": _col(nm["delta_mean"]), "delta_std": _col(nm["delta_std"])}


def control_inputs(config, variables, controls):
    """The control branch and its share of the heads' first layers for every sample and
    step: controls ``[K, H, 2]`` -> ``[H, 2 * hidden, K]``."""
    p, nm = variables["params"], variables["norm"]
    hd = p["heads"]
    (_, _, w1_a), _ = _first_head_layer(config, hd)
    c1, c2 = hd["control1"], hd["control2"]
    h_k = controls.shape[1] * controls.shape[0]
    u = (jnp.swapaxes(controls, 0, 1).reshape(h_k, 2).T - _col(nm["control_mean"])) / _col(nm["control_std"])
    t = jnp.tanh(_wt(c1["kernel"], u) + _col(c1["bias"]))                               # [8, H * K]
    out = _wt(c2["kernel"] @ w1_a, t) + _col(c2["bias"] @ w1_a)                           # [32, H * K]
    return jnp.swapaxes(out.reshape(-1, controls.shape[1], controls.shape[0]), 0, 1)


def _map_hidden(model, aux: dict, pose, c, s):
    """The map branch's hidden features ``tanh(pre)`` ``[128, K]`` at poses ``[6, K]``
    (``c``, ``s``: cosine and sine of their yaw ``[K]``)."""
    half = model.config.map_length / 2
    # The attention encoder's hidden layer (Dense, LayerNorm, sigmoid) on the query
    # (TAL.query: map-frame x, y scaled to [-1, 1], sin and cos of yaw), LayerNorm as flax
    # computes it (mean and mean square over the features, variance clamped at 0).
    q = jnp.stack([(pose[X] - aux["center"][0]) / half, (pose[Y] - aux["center"][1]) / half, s, c])
    a = _wt(aux["w_q"], q) + aux["b_q"]                                                  # [F, K]
    mean = jnp.mean(a, axis=0, keepdims=True)
    var = jnp.maximum(0.0, jnp.mean(jnp.square(a), axis=0, keepdims=True) - jnp.square(mean))
    h = jax.nn.sigmoid((a - mean) * (jax.lax.rsqrt(var + LN_EPSILON) * aux["ln_scale"]) + aux["ln_bias"])
    return jnp.tanh(_wt(aux["M"], h) + aux["c"])


def failure_batch(model, aux: dict, x):
    """The failure head's probability for ``K`` states ``[12, K]`` -> ``[K]``
    (:meth:`taljax.models.tal.TAL.failure` of each)."""
    pose = x[POSE]
    feat = _map_hidden(model, aux, pose, jnp.cos(pose[YAW]), jnp.sin(pose[YAW]))
    if model.config.failure_motion:
        feat = jnp.concatenate([feat, (x[PREV] - aux["f_mean"]) / aux["f_std"]])
    g = jnp.tanh(_wt(aux["w_f1"], feat) + aux["b_f1"])
    return jax.nn.sigmoid(_wt(aux["w_f2"], g) + aux["b_f2"])[0]


def step_batch(model, aux: dict, x, u_heads):
    """One step of ``K`` samples: states ``[12, K]`` (pose rows, then the last increment's),
    this step's :func:`control_inputs` ``[2 * hidden, K]`` -> ``[12, K]``."""
    pose, prev = x[POSE], x[PREV]
    yaw = pose[YAW]
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    z_m = _wt(aux["w_map"], _map_hidden(model, aux, pose, c, s))                        # [16, K]
    t_s = jnp.tanh(_wt(aux["w_s1"], prev) + aux["b_s1"])                                 # [8, K]
    g = jnp.tanh(_wt(aux["w1"], jnp.concatenate([z_m, t_s])) + aux["b1"] + u_heads)      # [32, K]
    r = (_wt(aux["w2"], g) + aux["b2"]) * aux["delta_std"] + aux["delta_mean"]          # [6, K]
    # tal.to_increment (residuals on the last increment, absolute roll and pitch), then
    # geometry.apply_heading_delta, on rows (tests/test_models.py holds them to the step's).
    d = jnp.concatenate([r[XYZ] + prev[XYZ], r[ATTITUDE] + pose[ATTITUDE], r[YAW:] + prev[YAW:]])
    nxt = jnp.stack([pose[X] + c * d[X] - s * d[Y], pose[Y] + s * d[X] + c * d[Y], pose[Z] + d[Z],
                     d[ATTITUDE][0], d[ATTITUDE][1], wrap_yaw(yaw + d[YAW])])
    return jnp.concatenate([nxt, d])


def wrap_yaw(a):
    """Angles (radians) into ``[-pi, pi]``: ``a`` less the nearest multiple of ``2 pi``, the
    wrap that :func:`taljax.geometry.apply_heading_delta` computes as ``atan2(sin a, cos a)``
    (the two agree to float32 round-off, ``tests/test_models.py``). XLA:CPU runs sin, cos and
    atan2 as scalar calls, 27 ns a sample for the three against about 1 for this."""
    return a - TWO_PI * jnp.round(a * (1 / TWO_PI))
