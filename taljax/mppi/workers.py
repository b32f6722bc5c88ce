""":class:`Planner`: :func:`taljax.mppi.plan` for one config, model and variables held on
the device, its samples' rollouts spread over several host threads (``workers``): the
stages of :func:`taljax.mppi.core._plan_one` as separate programs, the rollouts of
disjoint sample blocks run concurrently, one program per block and thread."""

from __future__ import annotations

import concurrent.futures
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from taljax.models.base import rollout_inputs
from taljax.mppi.config import MPPIConfig, _validated
from taljax.mppi.core import (MPPIState, Observation, _check_batch, _check_inputs, _finish, _plan, _plan_batch,
                              _prepare, _program, _sample, _scan_costs, _update)


def _split(v, parts: int):
    return tuple(jnp.split(v, parts))


@_program(("config", "model", "parts"))
def _first(config: MPPIConfig, model, variables, state: MPPIState, obs: Observation, parts: int):
    obs, ctx, d0, nominal = _prepare(config, model, variables, state, obs)
    v, key = _sample(config, nominal, state.key)
    vs = _split(v, parts)
    # Each block's rollout inputs here (for TAL fast the control branch of every step, run
    # beside the map encoder), so that a block's program takes the model's few fused
    # weights instead of all its variables (45 against 100 us a call to dispatch).
    blocks = [rollout_inputs(model, variables, ctx, b) for b in vs]
    return obs, ctx, d0, nominal, vs, blocks[0][0], tuple(b[1] for b in blocks), key


@_program(("config", "model"))
def _part(config: MPPIConfig, model, aux, inputs, obs: Observation, v, d0):
    return _scan_costs(config, model, aux, inputs, obs, v, d0)


@_program(("config", "model", "parts"))
def _between(config: MPPIConfig, model, variables, ctx, nominal, vs, costs, key, parts: int):
    new, *_ = _update(config, nominal, jnp.concatenate(vs), jnp.concatenate(costs))
    v, key = _sample(config, new, key)
    vs = _split(v, parts)
    blocks = [rollout_inputs(model, variables, ctx, b) for b in vs]
    return new, vs, tuple(b[1] for b in blocks), key


@_program(("config", "model"))
def _last(config: MPPIConfig, model, variables, ctx, obs: Observation, nominal, vs, xs, costs, key):
    v = jnp.concatenate(vs)
    new, costs, w, n_finite = _update(config, nominal, v, jnp.concatenate(costs))
    xs = jnp.concatenate(xs) if config.trajectories else None
    return _finish(config, model, variables, ctx, obs, new, key, xs, v, costs, w, n_finite)


@jax.jit
def _stack(*trees):
    """Same-structured pytrees -> one with each leaf stacked on a new leading axis: one
    program (eagerly, each leaf's stack dispatched on its own took 8x as long)."""
    return jax.tree_util.tree_map(lambda *a: jnp.stack(a), *trees)


def _host_only(tree, instead: str) -> None:
    """Raise ``ValueError`` if ``tree`` holds a tracer: :class:`Planner` runs compiled
    programs from host threads, which ``jit`` or ``vmap`` cannot trace through."""
    if any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(tree)):
        raise ValueError(f"Planner runs compiled programs from host threads; inside jit or vmap, call {instead}")


def check_workers(workers) -> None:
    """Raise ``ValueError`` unless ``workers`` (a :class:`Planner`'s host threads) is an
    integer >= 1."""
    if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1:
        raise ValueError(f"workers must be an integer >= 1, got {workers!r}")


class Planner:
    """:func:`plan` for one ``config``, ``model`` and ``variables``: the variables moved to
    the device once, and with ``workers > 1`` the samples' rollouts spread over that many
    CPU cores.

    ``planner(state, obs) -> (control [2], new MPPIState, PlanInfo)``, checked as
    :func:`plan`. Each program compiles on the first call (and again only for new input
    shapes, never for new maps, states or goals).

    * ``workers=1``: exactly :func:`plan`'s program (bitwise its results).
    * ``workers=W > 1``: :func:`plan`'s draw of ``[K, H, 2]`` samples, split into ``W``
      blocks of ``K / W`` whose rollouts and costs run as ``W`` programs at once, each
      from its own host thread (this one and ``W - 1`` in a pool); the map embedding
      before them and the update after run once. XLA:CPU runs a single program's rollout
      loop mostly on one core (its step is a chain of small operations), so on the 2-core
      development machine a 400 x 20 plan of TAL fast took 0.78-0.90x the time with
      ``W = 2`` (same process, rotating blocks: ``benchmarks/planning_frequency.py``'s
      ``workers`` rows). Everything agrees with :func:`plan` to float32 round-off (the
      draw's normal transform and a block's products compile into other programs and may
      round or sum in another order, ``tests/test_mppi.py``). Costs ``2 + W`` dispatches
      a plan where :func:`plan` costs one; for ``iterations > 1``, ``W + 1`` more per
      extra iteration. More workers than cores are slower (``W = 4`` on 2 cores: 1.2x
      :func:`plan`'s time).

    :meth:`batch` plans ``N`` observations at once (robots, trials), the plans spread over
    the workers, each bitwise :func:`plan`'s.

    Host-side: call it with concrete arrays (inside ``jit`` or ``vmap`` use :func:`plan`).
    :meth:`close` (or ``with``) stops the threads.
    """

    def __init__(self, config: MPPIConfig, model, variables: Any, *, workers: int = 1):
        _validated(config)
        check_workers(workers)
        if config.samples % workers:
            raise ValueError(f"MPPIConfig.samples ({config.samples}) must split into workers={workers} equal "
                             f"blocks")
        self.config, self.model, self.workers = config, model, int(workers)
        self.variables = jax.device_put(variables)
        self._pool = (concurrent.futures.ThreadPoolExecutor(self.workers - 1, thread_name_prefix="taljax-plan")
                      if self.workers > 1 else None)

    def __call__(self, state: MPPIState, obs: Observation):
        _host_only((state, obs), "mppi.plan")
        _check_inputs(self.config, self.model, state, obs)
        if self._pool is None:
            return _plan(self.config, self.model, self.variables, state, obs)
        c, m, v, n = self.config, self.model, self.variables, self.workers
        # Each block's program must start when its thread calls it, not when an input becomes
        # ready on whichever thread finishes it: wait for the inputs first.
        obs, ctx, d0, nominal, vs, aux, inputs, key = jax.block_until_ready(_first(c, m, v, state, obs, parts=n))

        def run(block, inp):
            return jax.block_until_ready(_part(c, m, aux, inp, obs, block, d0))

        for it in range(c.iterations):
            pending = [self._pool.submit(run, b, i) for b, i in zip(vs[1:], inputs[1:])]
            out = [run(vs[0], inputs[0])] + [f.result() for f in pending]
            xs, costs = tuple(o[0] for o in out), tuple(o[1] for o in out)
            if it + 1 < c.iterations:
                nominal, vs, inputs, key = jax.block_until_ready(_between(c, m, v, ctx, nominal, vs, costs, key,
                                                                          parts=n))
        if not c.trajectories:
            # The update alone reads neither the variables nor the map: jit drops unused
            # arguments from the program but still flattens them at each call (0.25 against
            # 0.12 ms for the last stage here).
            v = ctx = obs = None
        return _last(c, m, v, ctx, obs, nominal, vs, xs, costs, key)

    def batch(self, states: MPPIState, obs: Observation):
        """``N`` plans, for ``states`` and ``obs`` holding ``N`` of each as :func:`plan_batch`
        takes them (a leading axis on every array), spread over the workers: each plan is
        :func:`plan`'s program (one compiled program for every ``N``), entry ``i`` bitwise
        what :func:`plan` gives for observation and state ``i``, and each worker thread runs
        every ``workers``-th of them in turn (this thread the first share). Returns
        ``(controls [N, 2], new MPPIState batch, PlanInfo batch)``, checked as
        :func:`plan_batch`. On the 2-core development machine two workers made 1.4x the
        plans per second of :func:`plan_batch`'s one program at ``N`` = 4 and 16, none more
        at ``N`` = 1 (``benchmarks/planning_frequency.py``'s ``batched`` rows)."""
        _host_only((states, obs), "mppi.plan_batch")
        n = _check_batch(self.config, self.model, states, obs)
        if n == 0:      # nothing to spread: plan_batch's empty results, of the same shapes
            return _plan_batch(self.config, self.model, self.variables, states, obs)
        # Each plan's inputs sliced on the host: an eager slice of a device array is a
        # dispatch of its own (about 0.2 ms here, against 5 us for NumPy's view).
        states, obs = jax.tree_util.tree_map(np.asarray, (states, obs))
        c, m, v, w = self.config, self.model, self.variables, self.workers

        def share(first: int):
            # Wait for each plan before the next: programs dispatched from one thread ahead
            # of their turn run one after the other, not beside the other threads'.
            return [jax.block_until_ready(_plan(c, m, v, *jax.tree_util.tree_map(lambda a: a[i], (states, obs))))
                    for i in range(first, n, w)]

        pending = [self._pool.submit(share, k) for k in range(1, min(w, n))] if self._pool else []
        shares = [share(0)] + [f.result() for f in pending]
        return _stack(*(shares[i % w][i // w] for i in range(n)))

    def close(self) -> None:
        """Stop the worker threads (idempotent); with ``workers > 1`` it cannot plan after it."""
        if self._pool is not None:
            self._pool.shutdown()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
