"""Other MPPI libraries driving the same network: TAL fast's step with the shipped weights.

Both peers get what the previous comparison gave them: the step of TAL fast on one fixed
map (its fold computed once, so no map embedding per plan: less work than
:func:`taljax.mppi.plan` does) and a simple cost, ``5 |xy - goal|^2 + 2 |roll| + |pitch|``
per step, 400 samples x 20 steps, lambda 0.1, sigma (0.2, 0.5), controls in [-1, 1].

* ``pytorch_mppi`` (``pip install '.[peers]'``: torch CPU and pytorch-mppi): the step as a
  torch module (:class:`TorchTALStep`, the same arithmetic layer by layer; tested against
  :meth:`taljax.models.tal.TAL.step` to 1e-5), eager.
* ``taljax`` on the peers' workload (:func:`taljax_same_workload`): :func:`taljax.mppi.plan`
  with the fold given (:class:`Prefolded`: no map embedding) and the simple cost, so that
  the three differ only in how the planner runs the same network.
* ``jax_mppi`` (from a source checkout: its PyPI release builds a CUDA extension; give
  ``--jax-mppi-src DIR/src``; it needs ``jaxtyping`` and ``chex``): its ``command`` jitted
  with the step and cost static.
"""

from __future__ import annotations

import dataclasses
import functools
import sys

import jax
import jax.numpy as jnp
import numpy as np

GOAL = (1.5, 0.3)
SIGMA = (0.2, 0.5)
LAMBDA = 0.1


def simple_cost_jax(x, u):
    return 5.0 * jnp.sum(jnp.square(x[..., :2] - jnp.asarray(GOAL))) + 2.0 * jnp.abs(x[..., 3]) + jnp.abs(x[..., 4])


class TorchTALStep:
    """TAL fast's step (:meth:`taljax.models.tal.TAL.step`, folded) as torch operations on a
    batch: ``x [K, 12]``, ``u [K, 2]`` -> ``[K, 12]``, for the map whose fold ``ctx`` is given."""

    def __init__(self, variables, ctx, map_length: float = 2.88):
        import torch

        t = lambda a: torch.tensor(np.array(a), dtype=torch.float32)  # noqa: E731
        p, nm = variables["params"], variables["norm"]
        self.torch = torch
        self.half = map_length / 2
        self.center = t(ctx["center"])
        q = p["e_ta_hidden"]
        self.wq, self.bq, self.ln_s, self.ln_b = (t(q["dense"]["kernel"]), t(q["dense"]["bias"]),
                                                  t(q["ln"]["scale"]), t(q["ln"]["bias"]))
        self.m, self.c = t(ctx["M"]), t(ctx["c"])
        self.w_mb, self.b_mb = t(p["map_branch"]["dense2"]["kernel"]), t(p["map_branch"]["dense2"]["bias"])
        self.heads = {k: (t(d["kernel"]), t(d["bias"])) for k, d in p["heads"].items()}
        self.norm = {k: t(a) for k, a in nm.items()}

    def _dense(self, name, x):
        w, b = self.heads[name]
        return x @ w + b

    def __call__(self, x, u):
        torch, nm = self.torch, self.norm
        pose, prev = x[:, :6], x[:, 6:]
        qx = (pose[:, 0] - self.center[0]) / self.half
        qy = (pose[:, 1] - self.center[1]) / self.half
        q = torch.stack([qx, qy, torch.sin(pose[:, 5]), torch.cos(pose[:, 5])], dim=1)
        a = q @ self.wq + self.bq
        mean = a.mean(dim=1, keepdim=True)
        var = (a * a).mean(dim=1, keepdim=True) - mean * mean     # flax's fast variance
        h = torch.sigmoid((a - mean) * torch.rsqrt(var + 1e-6) * self.ln_s + self.ln_b)
        zm = torch.tanh(h @ self.m + self.c) @ self.w_mb + self.b_mb
        s = (prev - nm["state_mean"]) / nm["state_std"]
        c = (u - nm["control_mean"]) / nm["control_std"]
        zs = self._dense("state2", torch.tanh(self._dense("state1", s)))
        za = self._dense("control2", torch.tanh(self._dense("control1", c)))
        z = torch.cat([zm, zs, za], dim=1)
        mo = self._dense("motion2", torch.tanh(self._dense("motion1", z)))
        at = self._dense("attitude2", torch.tanh(self._dense("attitude1", z)))
        d_n = torch.cat([mo[:, :3], at, mo[:, 3:]], dim=1)
        r = d_n * nm["delta_std"] + nm["delta_mean"]
        d = torch.cat([r[:, :3] + prev[:, :3], r[:, 3:5] + pose[:, 3:5], r[:, 5:] + prev[:, 5:]], dim=1)
        cy, sy = torch.cos(pose[:, 5]), torch.sin(pose[:, 5])
        yaw = pose[:, 5] + d[:, 5]
        nxt = torch.stack([pose[:, 0] + cy * d[:, 0] - sy * d[:, 1], pose[:, 1] + sy * d[:, 0] + cy * d[:, 1],
                           pose[:, 2] + d[:, 2], d[:, 3], d[:, 4], torch.atan2(torch.sin(yaw), torch.cos(yaw))], dim=1)
        return torch.cat([nxt, d], dim=1)


def pytorch_mppi_planner(variables, ctx, samples: int = 400, horizon: int = 20):
    """A ``pytorch_mppi.MPPI`` with TAL fast's step and the simple cost; returns ``(mppi, x0)``."""
    import torch
    from pytorch_mppi import MPPI

    step = TorchTALStep(variables, ctx)
    goal = torch.tensor(GOAL)

    def cost(x, u):
        return 5.0 * ((x[:, :2] - goal) ** 2).sum(dim=1) + 2.0 * x[:, 3].abs() + x[:, 4].abs()

    ctrl = MPPI(step, cost, nx=12, noise_sigma=torch.diag(torch.tensor(SIGMA) ** 2), num_samples=samples,
                horizon=horizon, lambda_=LAMBDA, u_min=torch.tensor([-1.0, -1.0]), u_max=torch.tensor([1.0, 1.0]),
                device="cpu")
    return ctrl


def jax_mppi_command(model, variables, ctx, samples: int = 400, horizon: int = 20, src: str | None = None):
    """jax_mppi's ``command`` jitted with TAL fast's step and the simple cost; returns
    ``(command, state)``: ``command(state, x0) -> (action, state)``."""
    if src and src not in sys.path:
        sys.path.insert(0, src)
    from jax_mppi import mppi as jm

    def dynamics(x, u):
        return model.step(variables, ctx, x, u)

    cfg, state = jm.create(nx=12, nu=2, noise_sigma=jnp.asarray(SIGMA) ** 2, num_samples=samples, horizon=horizon,
                           lambda_=LAMBDA, u_min=jnp.array([-1.0, -1.0]), u_max=jnp.array([1.0, 1.0]),
                           key=jax.random.PRNGKey(0))
    return jax.jit(functools.partial(jm.command, cfg, dynamics=dynamics, running_cost=simple_cost_jax)), state


@dataclasses.dataclass(frozen=True)
class Prefolded:
    """A TAL model whose map context is given, not embedded: ``variables = {"inner": the
    model's variables, "ctx": its embed_map of the map}`` (the peers' workload)."""

    inner: object
    name = "tal"

    @property
    def config(self):
        return self.inner.config

    @property
    def compiler_options(self):
        return getattr(self.inner, "compiler_options", ())

    def embed_map(self, variables, heights, center):
        return variables["ctx"]

    def step(self, variables, ctx, x, u):
        return self.inner.step(variables["inner"], ctx, x, u)

    def rollout_inputs(self, variables, ctx, controls):
        return self.inner.rollout_inputs(variables["inner"], ctx, controls)

    def step_batch(self, aux, x, inputs_t):
        return self.inner.step_batch(aux, x, inputs_t)


def _simple_running(config, x, u, obs):
    return simple_cost_jax(x, u)


def _no_terminal(config, x, obs):
    return jnp.float32(0.0)


def taljax_same_workload(model, variables, ctx, samples: int = 400, horizon: int = 20):
    """``(config, model, variables)`` for :func:`taljax.mppi.plan` doing what the peers do:
    the fold given, the simple cost, the peers' lambda and sigma."""
    from taljax import mppi

    cfg = mppi.MPPIConfig(samples=samples, horizon=horizon, temperature=LAMBDA, noise_sigma=SIGMA,
                          running_cost=_simple_running, terminal_cost=_no_terminal)
    return cfg, Prefolded(model), {"inner": variables, "ctx": ctx}
