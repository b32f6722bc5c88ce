"""TAL ``fast``'s rollout of all samples at once (:class:`taljax.interfaces.BatchedRollout`).

The same function as :meth:`taljax.models.tal.TAL.step` under ``vmap`` (to float32
round-off), rearranged by linear algebra so that a step of ``K`` samples runs fewer,
larger operations:

* the control branch depends on the controls alone, which a plan knows for every step
  before it starts: it runs once for all ``[K, H]`` (one large product instead of ``H``
  small ones), together with its share of both heads' first layers;
* the map and state branches' second layers are linear, and so is the heads' first
  layer on their outputs: the state branch's is folded into the heads (``[8, 32]``), and
  both heads' first layers run as one ``[24, 32]`` product;
* both heads' second layers are one block-diagonal ``[32, 6]`` product, its columns in
  the output order.

Per step that leaves the attention encoder's first layer, the folded ``[F, 128]`` product
(:meth:`~taljax.models.tal.TAL.fold`), the map branch's ``[128, 16]``, the state
branch's first layer and the two fused heads' products.
"""

from __future__ import annotations

import jax.numpy as jnp

from taljax.interfaces import POSE, PREV, X, Y, YAW
from taljax.models.base import advance


def _first_head_layer(config, heads):
    """Both heads' first layers as one: kernel rows for the map, state and control
    features ``([16, 32], [16, 32], [16, 32])`` and the bias ``[32]`` (motion, then attitude)."""
    w1 = jnp.concatenate([heads["motion1"]["kernel"], heads["attitude1"]["kernel"]], axis=1)
    b1 = jnp.concatenate([heads["motion1"]["bias"], heads["attitude1"]["bias"]])
    n_m, n_s = config.map_branch[1], config.state_branch[1]
    return (w1[:n_m], w1[n_m:n_m + n_s], w1[n_m + n_s:]), b1


def fused_weights(config, variables, ctx) -> dict:
    """Once per plan: the weights a batched step uses, from ``variables`` and the map's
    folded ``ctx`` (:meth:`~taljax.models.tal.TAL.embed_map`)."""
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
    ws1 = s1["kernel"] / nm["state_std"][:, None]
    bs1 = s1["bias"] - (nm["state_mean"] / nm["state_std"]) @ s1["kernel"]
    return {"center": ctx["center"], "attention": p["e_ta_hidden"], "M": ctx["M"], "c": ctx["c"],
            "w_map": mb["kernel"], "w_s1": ws1, "b_s1": bs1,
            "w1": jnp.concatenate([w1_m, s2["kernel"] @ w1_s]),                 # [16 + 8, 2 * hidden]
            "b1": b1 + mb["bias"] @ w1_m + s2["bias"] @ w1_s, "w2": w2, "b2": b2,
            "norm": {"delta_mean": nm["delta_mean"], "delta_std": nm["delta_std"]}}


def control_inputs(config, variables, controls):
    """The control branch and its share of the heads' first layers for every sample and
    step: controls ``[K, H, 2]`` -> ``[H, K, 2 * hidden]``."""
    p, nm = variables["params"], variables["norm"]
    hd = p["heads"]
    (_, _, w1_a), _ = _first_head_layer(config, hd)
    c1, c2 = hd["control1"], hd["control2"]
    u = (jnp.swapaxes(controls, 0, 1) - nm["control_mean"]) / nm["control_std"]
    return jnp.tanh(u @ c1["kernel"] + c1["bias"]) @ (c2["kernel"] @ w1_a) + c2["bias"] @ w1_a


def step_batch(model, aux: dict, x, u_heads):
    """One step of ``K`` samples: states ``[K, 12]``, this step's :func:`control_inputs`
    ``[K, 2 * hidden]`` -> ``[K, 12]``."""
    from taljax.models.tal import to_increment   # tal imports this module

    pose, prev = x[:, POSE], x[:, PREV]
    pm = jnp.stack([pose[:, X] - aux["center"][0], pose[:, Y] - aux["center"][1], pose[:, YAW]], axis=-1)
    h = model.modules["e_ta_hidden"].apply({"params": aux["attention"]}, model.query(pm))
    z_m = jnp.tanh(h @ aux["M"] + aux["c"]) @ aux["w_map"]
    t_s = jnp.tanh(prev @ aux["w_s1"] + aux["b_s1"])
    g = jnp.tanh(jnp.concatenate([z_m, t_s], axis=-1) @ aux["w1"] + aux["b1"] + u_heads)
    d_n = g @ aux["w2"] + aux["b2"]
    return advance(pose, to_increment({"norm": aux["norm"]}, d_n, pose, prev))
