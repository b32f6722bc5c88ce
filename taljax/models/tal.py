"""Terrain-Attentive Learning (TAL): the model, as pure functions over explicit variables.

Components (Flax linen modules; the paper's names):
* ``e_m``  map encoder: CNN over the elevation map -> ``z_m`` ``[6, 6, 160]``.
* ``e_ta`` terrain-attentive encoder: MLP over the query pose ``(x, y, sin yaw, cos yaw)``
  in the map frame -> attention weights ``[6, 6, 160]`` that gate ``z_m`` element-wise.
* fusion: one linear layer -> terrain representation ``m_t`` ``[6, 6, 64]``.
* ``d_tp`` patch decoder: four transposed convolutions -> the footprint patch.
* ``e_sa`` state-action encoder (state 6 -> 8 -> 16, control 2 -> 8 -> 16) and ``p_kd``
  kinodynamics predictor (heads for ``(dx, dy, dz, dyaw)`` and ``(roll, pitch)``).

Presets (:func:`preset`):

* ``reference``: the public reference implementation's sizes, including the dense
  5760 -> 2304 fusion (13.3 M of its ~14.3 M parameters), sigmoid-squashed attention and
  a LayerNorm + LeakyReLU after the fusion.
* ``fast``: the same structure with every layer between the attention encoder's hidden
  features ``h`` and the map branch's first dense layer linear (attention weights not
  squashed, fusion a 1x1 convolution, no activation before the map branch). For a fixed
  map the chain ``h -> attention * z_m -> fusion -> first dense`` is then one affine map,
  folded per plan into ``M [F, 128]`` and ``c [128]`` (:meth:`TAL.embed_map`): a rollout
  step costs a few thousand multiply-adds instead of ~14 million.

Variables are a dict ``{"params", "batch_stats", "norm"}``; ``norm`` holds the data set's
normalisation statistics (not trained). The model state is ``x = [pose (6), last
increment (6)]`` (:func:`taljax.geometry.heading_delta`); outputs follow the reference:
an SE(2) increment in the heading frame for x, y, z, yaw and absolute roll and pitch
(the network itself predicts a residual on constant velocity and steady attitude:
:func:`to_increment`).

Maps ``[n, n]``, first index along +x (:mod:`taljax.terrain`), origin at the map centre;
heights enter relative to the centre cell, over ``norm["map_scale"]``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from taljax.interfaces import POSE, PREV, X, Y, YAW
from taljax.models import tal_rollout
from taljax.models.base import advance, generic_inputs, generic_step, initial_state  # noqa: F401

PRESETS = ("reference", "fast")
EMBED = (6, 6, 160)     # z_m and the attention weights
TERRAIN = (6, 6, 64)    # m_t


@dataclasses.dataclass(frozen=True)
class TALConfig:
    """Static model configuration (hashable: safe as a ``jit`` static argument)."""

    preset: str = "fast"
    map_cells: int = 64
    map_length: float = 2.88
    patch_shape: tuple[int, int] = (13, 9)
    ta_hidden: int = 64                        # F: attention encoder hidden width
    encoder_channels: tuple[int, ...] = (8, 16, 18, 64, 128, 160)
    encoder_kernels: tuple[int, ...] = (3, 5, 5, 3, 3, 3)
    decoder_channels: tuple[int, ...] = (32, 16, 8, 1)
    map_branch: tuple[int, int] = (128, 16)
    state_branch: tuple[int, int] = (8, 16)
    control_branch: tuple[int, int] = (8, 16)
    head_hidden: int = 16
    # Width of the failure head (:class:`FailureHead`; 0: none, as every checkpoint before it),
    # and whether it reads the state's last increment beside the terrain (failure_motion).
    failure_hidden: int = 0
    failure_motion: bool = False

    def validate(self) -> None:
        if self.preset not in PRESETS:
            raise ValueError(f"unknown TAL preset {self.preset!r}; choose from {', '.join(PRESETS)}")
        if not isinstance(self.failure_hidden, int) or isinstance(self.failure_hidden, bool) \
                or self.failure_hidden < 0:
            raise ValueError(f"failure_hidden must be an integer >= 0 (0: no failure head), "
                             f"got {self.failure_hidden!r}")
        if not isinstance(self.failure_motion, bool) or (self.failure_motion and not self.failure_hidden):
            raise ValueError(f"failure_motion must be True or False, and True only with a failure head, got "
                             f"{self.failure_motion!r}")
        if self.encoder_channels[-1] != EMBED[2]:
            raise ValueError("the map encoder must end with 160 channels")
        encoder_plan(self)  # raises for maps too small

    @property
    def folded(self) -> bool:
        return self.preset == "fast"


def preset(name: str, map_cells: int = 64, map_length: float = 2.88, patch_shape=(13, 9)) -> TALConfig:
    cfg = TALConfig(preset=name, map_cells=map_cells, map_length=map_length, patch_shape=tuple(patch_shape))
    cfg.validate()
    return cfg


def encoder_plan(cfg: TALConfig) -> list[tuple[int, int, int, str]]:
    """Map encoder layers ``(features, kernel, stride, padding)`` that take ``map_cells`` to 6.

    Layer 1 keeps the size and is followed by 2x2 max pooling; later layers halve it (SAME
    padding) while the result stays >= 6, as in the reference (360 -> 180 -> ... -> 6);
    the last layer is VALID with the kernel that lands exactly on 6 when halving no
    longer does (64 -> 32 -> 16 -> 8 -> 8 -> 8 -> 6).
    """
    s = math.ceil(cfg.map_cells / 2)
    plan = [(cfg.encoder_channels[0], cfg.encoder_kernels[0], 1, "SAME")]
    n = len(cfg.encoder_channels)
    for i in range(1, n):
        f, k = cfg.encoder_channels[i], cfg.encoder_kernels[i]
        last = i == n - 1
        if math.ceil(s / 2) >= EMBED[0] and (not last or math.ceil(s / 2) == EMBED[0]):
            plan.append((f, k, 2, "SAME"))
            s = math.ceil(s / 2)
        elif last:
            k_last = s - EMBED[0] + 1
            if k_last < 1:
                raise ValueError(f"map of {cfg.map_cells} cells is too small for a 6 x 6 embedding")
            plan.append((f, k_last, 1, "VALID"))
            s = EMBED[0]
        else:
            plan.append((f, k, 1, "SAME"))
    if s != EMBED[0]:
        raise ValueError(f"map of {cfg.map_cells} cells does not reach a 6 x 6 embedding")
    return plan


class SingleChannelConv(nn.Module):
    """A stride-1 ``SAME`` ``k x k`` convolution of one-channel maps ``[B, n, n, 1]`` ->
    ``[B, n, n, features]``, with ``nn.Conv``'s parameters (names, shapes, initialisers).

    Computed as one matrix product whose contracting dimension is the ``k * k`` shifted
    copies of the map, kernel rows first (im2col, the taps as rows). XLA:CPU runs the
    library convolution of a single input channel at about 1.5 GFLOP/s; this product runs
    2.4x faster alone (1.3x inside a plan, where the shifted copies cost more), the map
    encoder's gradient at 64 maps 20% faster, and, there, it is the same sequential fused
    multiply-add chain over the taps: bitwise the convolution's values (``tests/test_models.py``).
    """

    features: int
    kernel_size: int

    @nn.compact
    def __call__(self, x):
        k, f = self.kernel_size, self.features
        w = self.param("kernel", nn.initializers.lecun_normal(), (k, k, 1, f))
        b = self.param("bias", nn.initializers.zeros_init(), (f,))
        lead, n_r, n_c = x.shape[:-3], x.shape[-3], x.shape[-2]
        lo, hi = (k - 1) // 2, k // 2     # "SAME": the extra row / column of an even kernel after
        xp = jnp.pad(x[..., 0], [(0, 0)] * len(lead) + [(lo, hi), (lo, hi)])
        taps = jnp.stack([xp[..., i:i + n_r, j:j + n_c] for i in range(k) for j in range(k)])
        # [features, k * k] @ [k * k, pixels], written as the contraction XLA emits itself
        # (taps leading, the output's pixels leading): the library's product reorders the sum.
        y = jnp.einsum("ft,tp->pf", w.reshape(k * k, f).T, taps.reshape(k * k, -1))
        return y.reshape(lead + (n_r, n_c, f)) + b


class MapEncoder(nn.Module):
    """``e_m``: ``[B, n, n, 1]`` -> ``[B, 6, 6, 160]``."""

    config: TALConfig

    @nn.compact
    def __call__(self, x, train: bool = False):
        plan = encoder_plan(self.config)
        for i, (f, k, s, pad) in enumerate(plan):
            if i == 0:   # stride 1, SAME, the map's single channel (encoder_plan)
                x = SingleChannelConv(f, k, name="conv1")(x)
            else:
                x = nn.Conv(f, (k, k), strides=(s, s), padding=pad, name=f"conv{i + 1}")(x)
            if i < len(plan) - 1:
                x = nn.leaky_relu(x)
            if i < 2:  # BatchNorm after the first two layers, as the reference
                x = nn.BatchNorm(use_running_average=not train, momentum=0.9, name=f"bn{i + 1}")(x)
            if i == 0:
                x = nn.max_pool(x, (2, 2), strides=(2, 2), padding="SAME")
        return x


class AttentionHidden(nn.Module):
    """First layer of ``e_ta``: query ``[B, 4]`` -> hidden features ``h`` ``[B, F]``."""

    config: TALConfig

    @nn.compact
    def __call__(self, q):
        return nn.sigmoid(nn.LayerNorm(name="ln")(nn.Dense(self.config.ta_hidden, name="dense")(q)))


class AttentionOut(nn.Module):
    """Second layer of ``e_ta``: ``h`` -> attention weights ``[B, 6, 6, 160]`` (linear in ``fast``)."""

    config: TALConfig

    @nn.compact
    def __call__(self, h):
        a = nn.Dense(int(np.prod(EMBED)), name="dense")(h)
        if not self.config.folded:
            a = nn.sigmoid(nn.LayerNorm(name="ln")(a))
        return a.reshape(a.shape[:-1] + EMBED)


class Fusion(nn.Module):
    """Gated embedding ``[B, 6, 6, 160]`` -> ``m_t`` ``[B, 6, 6, 64]``."""

    config: TALConfig

    @nn.compact
    def __call__(self, g):
        if self.config.folded:
            return nn.Dense(TERRAIN[2], name="conv1x1")(g)  # per-cell channel mixing, linear
        b = g.shape[:-3]
        m = nn.Dense(int(np.prod(TERRAIN)), name="dense")(g.reshape(b + (-1,)))
        m = nn.leaky_relu(nn.LayerNorm(name="ln")(m))
        return m.reshape(b + TERRAIN)


class PatchDecoder(nn.Module):
    """``d_tp``: ``m_t`` ``[B, 6, 6, 64]`` -> patch ``[B, n_l, n_w]`` (normalised heights)."""

    config: TALConfig

    @nn.compact
    def __call__(self, m):
        x = m
        chans = self.config.decoder_channels
        n_l, n_w = self.config.patch_shape
        # Upsample by 2 only while the patch needs it (6 -> 12 for a 13 x 9 patch, 6 -> 48
        # for the real robot's 75 x 50): decoding finer than the patch is wasted work.
        n_up = int(np.clip(math.floor(math.log2(max(n_l, n_w) / TERRAIN[0])), 0, len(chans) - 1))
        for i, f in enumerate(chans):
            s = 2 if i < n_up else 1
            x = nn.ConvTranspose(f, (3, 3), strides=(s, s), padding="SAME", name=f"convT{i + 1}")(x)
            if i < len(chans) - 1:
                x = nn.leaky_relu(x)
        x = jax.image.resize(x, x.shape[:-3] + (n_l, n_w, 1), method="linear")
        return x[..., 0]


class MapBranchOut(nn.Module):
    """Rest of the map branch after its first dense layer: ``[B, 128]`` pre-activation -> ``[B, 16]``."""

    config: TALConfig

    @nn.compact
    def __call__(self, pre):
        return nn.Dense(self.config.map_branch[1], name="dense2")(nn.tanh(pre))


class Heads(nn.Module):
    """``e_sa`` + ``p_kd``: map features ``[B, 16]``, state ``[B, 6]``, control ``[B, 2]`` -> ``[B, 6]``.

    Output order ``[dx, dy, dz, roll, pitch, dyaw]`` (normalised).
    """

    config: TALConfig

    @nn.compact
    def __call__(self, zm, s, u):
        c = self.config
        zs = nn.Dense(c.state_branch[1], name="state2")(nn.tanh(nn.Dense(c.state_branch[0], name="state1")(s)))
        za = nn.Dense(c.control_branch[1], name="control2")(
            nn.tanh(nn.Dense(c.control_branch[0], name="control1")(u)))
        z = jnp.concatenate([zm, zs, za], axis=-1)
        xyz_yaw = nn.Dense(4, name="motion2")(nn.tanh(nn.Dense(c.head_hidden, name="motion1")(z)))
        rp = nn.Dense(2, name="attitude2")(nn.tanh(nn.Dense(c.head_hidden, name="attitude1")(z)))
        return jnp.concatenate([xyz_yaw[..., :3], rp, xyz_yaw[..., 3:]], axis=-1)


class FailureHead(nn.Module):
    """The chance that the robot fails (stalls or rolls over) soon after a pose: the map
    branch's hidden features ``tanh(pre)`` ``[B, 128]`` (the map, the map-frame position and
    heading), with ``failure_motion`` also the normalised last increment ``[B, 6]``
    (:meth:`TAL.failure_features`) -> logit ``[B]``.

    Trained after stage 2, everything else frozen, on navigation-trial bags whose events
    say where the robot failed (:mod:`taljax.train.failure`). By default it sees no
    velocity: standing still is what a stall looks like, so a head given the speed and
    every stalled tick would learn persistence (as TAL's increments did, docs/results.md)
    and not the terrain; one with the motion is meant for the approach alone
    (``taljax train failure --motion --approach-only``)."""

    config: TALConfig

    @nn.compact
    def __call__(self, features):
        g = nn.tanh(nn.Dense(self.config.failure_hidden, name="dense1")(features))
        return nn.Dense(1, name="dense2")(g)[..., 0]


# The modules, by component name (the order of the parameter tree).
def _modules(cfg: TALConfig) -> dict[str, nn.Module]:
    mods = {"e_m": MapEncoder(cfg), "e_ta_hidden": AttentionHidden(cfg), "e_ta_out": AttentionOut(cfg),
            "fusion": Fusion(cfg), "d_tp": PatchDecoder(cfg),
            "map_dense1": nn.Dense(cfg.map_branch[0]), "map_branch": MapBranchOut(cfg), "heads": Heads(cfg)}
    if cfg.failure_hidden:
        mods["failure"] = FailureHead(cfg)
    return mods


COMPONENT_GROUPS = {
    "e_m": ("e_m",), "e_ta": ("e_ta_hidden", "e_ta_out"), "fusion": ("fusion",), "d_tp": ("d_tp",),
    "e_sa+p_kd": ("map_dense1", "map_branch", "heads"), "failure": ("failure",),
}
STAGE1 = ("e_m", "e_ta_hidden", "e_ta_out", "fusion", "d_tp")   # trained on patches
STAGE2 = ("map_dense1", "map_branch", "heads")                  # trained on transitions, e_m and e_ta frozen
FAILURE = ("failure",)                                          # trained on trial bags' failures, the rest frozen


def default_norm() -> dict[str, jnp.ndarray]:
    """Identity normalisation (replaced by the data set's statistics for training)."""
    return {"delta_mean": jnp.zeros(6), "delta_std": jnp.ones(6), "state_mean": jnp.zeros(6),
            "state_std": jnp.ones(6), "control_mean": jnp.zeros(2), "control_std": jnp.ones(2),
            "map_scale": jnp.asarray(0.2)}


def norm_from_stats(stats: dict) -> dict[str, jnp.ndarray]:
    """Normalisation from a data set's ``stats.json`` (:mod:`taljax.dataset`).

    The network's output is normalised with the ``change`` statistics: increments with
    roll and pitch as *changes* (see :meth:`TAL.step`).
    """
    return {"delta_mean": jnp.asarray(stats["change"]["mean"], jnp.float32),
            "delta_std": jnp.asarray(stats["change"]["std"], jnp.float32),
            "state_mean": jnp.asarray(stats["state"]["mean"], jnp.float32),
            "state_std": jnp.asarray(stats["state"]["std"], jnp.float32),
            "control_mean": jnp.asarray(stats["control"]["mean"], jnp.float32),
            "control_std": jnp.asarray(stats["control"]["std"], jnp.float32),
            "map_scale": jnp.asarray(stats["map_height_rel_robot"]["std"][0], jnp.float32)}


@dataclasses.dataclass(frozen=True)
class TAL:
    """The TAL model for one configuration. Frozen and hashable: pass it as a static argument.

    Model protocol (shared by every taljax model): ``ctx = embed_map(variables, heights,
    center)`` once per plan, ``x_next = step(variables, ctx, x, u)`` per sample and step on
    unbatched inputs (callers ``vmap``).
    """

    config: TALConfig
    name = "tal"

    def __post_init__(self):
        self.config.validate()

    @property
    def modules(self) -> dict[str, nn.Module]:
        return _modules(self.config)

    @property
    def compiler_options(self) -> tuple[tuple[str, str], ...]:
        """XLA options for the planner's programs (:func:`taljax.mppi.compiler_options`): ``fast``
        without XLA:CPU's YNNPACK fusions (0.93x a plan's time, docs/results.md), else none."""
        return (("xla_cpu_experimental_ynn_fusion_type", ""),) if self.config.folded else ()

    # -- variables
    def init(self, key: jax.Array, only: tuple[str, ...] | None = None) -> dict[str, Any]:
        """Fresh variables ``{"params", "batch_stats", "norm"}``; with ``only`` (component
        names, e.g. :data:`STAGE2`) those components alone, drawn as the full init draws them."""
        c = self.config
        mods = self.modules
        base = [m for m in mods if m not in FAILURE]
        keys = dict(zip(base, jax.random.split(key, len(base))))
        # Its own key, so that a head leaves every other component's draw as it was.
        keys.update({m: jax.random.fold_in(key, len(base) + i) for i, m in enumerate(FAILURE) if m in mods})
        n = c.map_cells
        dummy = {"e_m": (jnp.zeros((1, n, n, 1)),), "e_ta_hidden": (jnp.zeros((1, 4)),),
                 "e_ta_out": (jnp.zeros((1, c.ta_hidden)),), "fusion": (jnp.zeros((1,) + EMBED),),
                 "d_tp": (jnp.zeros((1,) + TERRAIN),), "map_dense1": (jnp.zeros((1, int(np.prod(TERRAIN)))),),
                 "map_branch": (jnp.zeros((1, c.map_branch[0])),),
                 "heads": (jnp.zeros((1, c.map_branch[1])), jnp.zeros((1, 6)), jnp.zeros((1, 2))),
                 "failure": (jnp.zeros((1, c.map_branch[0] + (6 if c.failure_motion else 0))),)}
        params, batch_stats = {}, {}
        for name, mod in mods.items():
            if only is not None and name not in only:
                continue
            v = mod.init(keys[name], *dummy[name])
            params[name] = v["params"]
            if "batch_stats" in v:
                batch_stats[name] = v["batch_stats"]
        return {"params": params, "batch_stats": batch_stats, "norm": default_norm()}

    # -- pieces
    def normalise_map(self, variables, heights):
        """``[..., n, n]`` heights -> ``[..., n, n, 1]`` relative to the centre cell, scaled."""
        n = self.config.map_cells
        ref = heights[..., n // 2, n // 2][..., None, None]
        return ((heights - ref) / variables["norm"]["map_scale"])[..., None]

    def map_embedding(self, variables, heights, train: bool = False):
        """``e_m`` on ``[B, n, n]`` maps -> (``z_m`` ``[B, 6, 6, 160]``, new batch_stats or None)."""
        mod = self.modules["e_m"]
        v = {"params": variables["params"]["e_m"], "batch_stats": variables["batch_stats"]["e_m"]}
        x = self.normalise_map(variables, heights)
        if train:
            z, upd = mod.apply(v, x, train=True, mutable=["batch_stats"])
            return z, upd["batch_stats"]
        return mod.apply(v, x, train=False), None

    def query(self, pose_map):
        """Map-frame ``(x, y, yaw)`` ``[..., 3]`` -> attention input ``[..., 4]`` (x, y scaled to [-1, 1])."""
        half = self.config.map_length / 2
        return jnp.stack([pose_map[..., 0] / half, pose_map[..., 1] / half,
                          jnp.sin(pose_map[..., 2]), jnp.cos(pose_map[..., 2])], axis=-1)

    def _apply(self, variables, name, *args):
        return self.modules[name].apply({"params": variables["params"][name]}, *args)

    def terrain(self, variables, z_m, pose_map):
        """``m_t`` ``[B, 6, 6, 64]`` for embeddings ``[B, 6, 6, 160]`` and map-frame poses ``[B, 3]``."""
        h = self._apply(variables, "e_ta_hidden", self.query(pose_map))
        a = self._apply(variables, "e_ta_out", h)
        return self._apply(variables, "fusion", a * z_m)

    def reconstruct(self, variables, heights, pose_map, train: bool = False):
        """Stage 1: maps ``[B, n, n]`` and query poses ``[B, 3]`` -> (patches ``[B, n_l, n_w]`` in
        metres relative to each map's centre cell, new batch_stats or None)."""
        z_m, stats = self.map_embedding(variables, heights, train)
        patch = self._apply(variables, "d_tp", self.terrain(variables, z_m, pose_map))
        return patch * variables["norm"]["map_scale"], stats

    def predict_normalised(self, variables, z_m, pose_map, prev_delta, control):
        """Stage 2 core, batched: normalised increment ``[B, 6]`` from embeddings ``[B, 6, 6, 160]``."""
        return self._heads(variables, self._pre(variables, z_m, pose_map), prev_delta, control)

    def _pre(self, variables, z_m, pose_map):
        """The map branch's first dense layer, pre-activation ``[B, 128]``, for embeddings
        ``[B, 6, 6, 160]`` and map-frame poses ``[B, 3]``."""
        m = self.terrain(variables, z_m, pose_map)
        return self._apply(variables, "map_dense1", m.reshape(m.shape[:-3] + (-1,)))

    def _pre_at(self, variables, ctx, pose):
        """:meth:`_pre` ``[128]`` at one world pose ``[6]`` on the map of ``ctx``: folded
        (``fast``'s :meth:`embed_map`) or unfolded (:meth:`context`)."""
        pm = jnp.stack([pose[X] - ctx["center"][0], pose[Y] - ctx["center"][1], pose[YAW]])
        if "M" in ctx:
            h = self._apply(variables, "e_ta_hidden", self.query(pm)[None])[0]
            return h @ ctx["M"] + ctx["c"]
        return self._pre(variables, ctx["z_m"][None], pm[None])[0]

    @staticmethod
    def _normalised_state(variables, prev):
        """Last increments ``[..., 6]`` by the data set's state statistics (the heads' input)."""
        nm = variables["norm"]
        return (prev - nm["state_mean"]) / nm["state_std"]

    # -- the failure head (FailureHead; taljax.train.failure trains it)
    def failure_features(self, variables, z_m, pose_map, prev=None):
        """The failure head's input, batched: ``tanh(pre)`` ``[B, 128]`` (the map branch's
        hidden features) for embeddings ``[B, 6, 6, 160]`` and map-frame poses ``[B, 3]``;
        with the last increments ``prev [B, 6]`` (a head with ``failure_motion``) those
        too, normalised by the model's state statistics: ``[B, 134]``."""
        feat = jnp.tanh(self._pre(variables, z_m, pose_map))
        return feat if prev is None else jnp.concatenate([feat, self._normalised_state(variables, prev)], axis=-1)

    def failure_logit(self, variables, features):
        """The failure head on :meth:`failure_features` ``[B, 128]`` -> logits ``[B]``."""
        self._need_failure("failure" in variables["params"])
        return self._apply(variables, "failure", features)

    def _need_failure(self, has_params: bool = True):
        """Refuse a config without a head, or (``has_params`` False) variables without one."""
        if not self.config.failure_hidden:
            raise ValueError("this TAL has no failure head (TALConfig.failure_hidden is 0): train one with "
                             "taljax train failure")
        if not has_params:
            raise ValueError("these TAL variables hold no failure head (params['failure']) for a config that has "
                             "one: load the checkpoint taljax train failure wrote")

    def failure(self, variables, ctx, x):
        """The failure head's probability ``[]`` at state ``x [12]`` on the map of ``ctx``
        (:meth:`embed_map`, folded or not); unbatched, as :meth:`step`."""
        self._need_failure("failure" in variables["params"])
        feat = jnp.tanh(self._pre_at(variables, ctx, x[POSE]))
        if self.config.failure_motion:
            feat = jnp.concatenate([feat, self._normalised_state(variables, x[PREV])])
        return jax.nn.sigmoid(self._apply(variables, "failure", feat[None])[0])

    def failure_batch(self, aux, x):
        """:meth:`failure` of every sample, ``x`` in :meth:`step_batch`'s layout ``[12, K]``
        (its ``aux`` from :meth:`rollout_inputs`) -> ``[K]``."""
        if isinstance(aux, tuple):
            variables, ctx = aux
            return jax.vmap(self.failure, in_axes=(None, None, 1))(variables, ctx, x)
        self._need_failure("w_f1" in aux)      # tal_rollout.fused_weights: the head's, where params have it
        return tal_rollout.failure_batch(self, aux, x)

    def _heads(self, variables, pre, prev_delta, control):
        nm = variables["norm"]
        zm = self._apply(variables, "map_branch", pre)
        s = self._normalised_state(variables, prev_delta)
        u = (control - nm["control_mean"]) / nm["control_std"]
        return self._apply(variables, "heads", zm, s, u)

    # -- the model protocol
    def embed_map(self, variables, heights, center):
        """Once per plan: ``heights`` ``[n, n]`` (metres), ``center`` ``[2]`` (world x, y) -> ctx.

        ``fast``: folds the attention -> fusion -> first dense chain into ``M [F, 128]``,
        ``c [128]`` for this map (:meth:`fold`). ``reference``: keeps ``z_m``. :meth:`step`
        also takes the unfolded ``{"center", "z_m"}`` of either preset (:meth:`context`).
        """
        z_m, _ = self.map_embedding(variables, heights[None])
        z_m = z_m[0]
        ctx = {"center": jnp.asarray(center, jnp.float32)}
        if not self.config.folded:
            ctx["z_m"] = z_m
            return ctx
        ctx.update(self.fold(variables, z_m))
        return ctx

    @staticmethod
    def context(z_m, center):
        """The unfolded ctx for an embedding ``z_m [6, 6, 160]`` (:meth:`map_embedding`) and the
        map's world ``center [2]``: :meth:`step` runs the whole attention -> fusion -> map
        branch chain from it, about 1 M multiply-adds a step against the fold's 42 M a map,
        so it is the cheaper form where a map serves a step or two (evaluation, training)."""
        return {"center": jnp.asarray(center, jnp.float32), "z_m": z_m}

    def fold(self, variables, z_m):
        """``fast``: the attention -> fusion -> first dense chain for the embedding ``z_m``
        ``[6, 6, 160]`` as ``{"M": [F, 128], "c": [128]}``: ``pre = h @ M + c``."""
        ctx = {}
        p = variables["params"]
        w2 = p["e_ta_out"]["dense"]["kernel"]            # [F, 5760]
        b2 = p["e_ta_out"]["dense"]["bias"]              # [5760]
        wf = p["fusion"]["conv1x1"]["kernel"]            # [160, 64]
        bf = p["fusion"]["conv1x1"]["bias"]              # [64]
        wm = p["map_dense1"]["kernel"].reshape(TERRAIN + (-1,))   # [6, 6, 64, 128]
        bm = p["map_dense1"]["bias"]
        # pre[k] = sum_{p, d} wm[p, d, k] (sum_c wf[c, d] a[p, c] z[p, c] + bf[d]) + bm[k] over cells p,
        # and a = h @ w2 + b2. Contract over c first, then (p, d): 2 x 21 M multiply-adds,
        # half of forming the map-specific [5760, 128] matrix first; both as plain
        # row-major products ([F * 36, 160] @ [160, 64], [F, 2304] @ [2304, 128]), which
        # run about a fifth faster than the same einsums with their transposes.
        n_f = w2.shape[0]
        n_p = int(np.prod(EMBED[:2]))
        zc = z_m.reshape(n_p, EMBED[2])                                     # [36, 160]
        wm_p = wm.reshape(n_p * TERRAIN[2], -1)                            # [36 * 64, 128]
        a_w = ((w2.reshape(n_f, n_p, EMBED[2]) * zc).reshape(n_f * n_p, EMBED[2]) @ wf)   # [F * 36, 64]
        a_b = (b2.reshape(zc.shape) * zc) @ wf + bf                        # [36, 64]
        ctx["M"] = a_w.reshape(n_f, -1) @ wm_p                             # [F, 128]
        ctx["c"] = a_b.reshape(-1) @ wm_p + bm                             # [128]
        return ctx

    def step(self, variables, ctx, x, u):
        """One 0.1 s step: state ``x`` ``[12]`` (pose, last increment), control ``u`` ``[2]`` -> ``[12]``."""
        pose, prev = x[POSE], x[PREV]
        # fast's folded ctx (embed_map) or the unfolded one (context): _pre_at takes either.
        d_n = self._heads(variables, self._pre_at(variables, ctx, pose)[None], prev[None], u[None])[0]
        return advance(pose, to_increment(variables, d_n, pose, prev))

    # -- the batched rollout (taljax.interfaces.BatchedRollout)
    def rollout_inputs(self, variables, ctx, controls):
        """Once per plan, controls ``[K, H, 2]`` -> ``(aux, inputs)``, inputs leading with
        ``[H]``: ``fast`` fuses its layers (:mod:`taljax.models.tal_rollout`), an unfolded
        ctx (``reference``, :meth:`context`) steps by ``vmap``."""
        if "M" not in ctx:
            return generic_inputs(variables, ctx, controls)
        return (tal_rollout.fused_weights(self.config, variables, ctx),
                tal_rollout.control_inputs(self.config, variables, controls))

    def step_batch(self, aux, x, inputs_t):
        """One step of all samples, ``x [12, K]`` -> ``[12, K]`` (see :meth:`rollout_inputs`)."""
        if isinstance(aux, tuple):      # generic_inputs' (variables, ctx): an unfolded ctx
            return generic_step(self, aux, x, inputs_t, axis=1)
        return tal_rollout.step_batch(self, aux, x, inputs_t)


def to_increment(variables, d_n, pose, prev):
    """Network output -> the reference's increment form ``[..., 6]`` (absolute roll, pitch).

    The network predicts a residual on "keep going as before": the changes of dx, dy, dz,
    dyaw from the last increment ``prev`` and of roll and pitch from the current ``pose``
    (normalised by ``norm["delta_mean"/"delta_std"]``). Constant velocity and a steady
    attitude are then its zero; absolute targets (roll spread over +-pi by rollovers) and
    raw increments are harder to learn to that precision.
    """
    nm = variables["norm"]
    r = d_n * nm["delta_std"] + nm["delta_mean"]
    return jnp.concatenate([r[..., :3] + prev[..., :3], r[..., 3:5] + pose[..., 3:5], r[..., 5:] + prev[..., 5:]],
                           axis=-1)


def param_counts(variables) -> dict[str, int]:
    """Trainable parameters per component group (paper names) and ``total``."""
    p = variables["params"]
    out = {g: sum(int(np.prod(x.shape)) for m in mods for x in jax.tree_util.tree_leaves(p[m]))
           for g, mods in COMPONENT_GROUPS.items() if g != "failure" or "failure" in p}
    out["total"] = sum(out.values())
    return out
