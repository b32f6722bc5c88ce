"""Where a TAL-fast MPPI plan's time goes: each piece jitted on its own and timed.

Pieces (400 samples x 20 steps unless ``--samples`` / ``--horizon``, default cost):

* ``plan``: :func:`taljax.mppi.plan` as users call it (host checks + one XLA program);
  ``plan (no checks)``: the jitted core alone; ``dispatch``: a jitted function taking the
  same arguments and doing nothing (the per-call cost of passing them).
* ``embed_map`` (map CNN and fold), and its two parts: the CNN alone and the fold alone.
* ``noise``: drawing the ``[K, H, 2]`` normals.
* ``rollout (vmap of step)``: the ``vmap``-over-samples ``scan``-over-steps rollout of
  ``model.step`` without costs; ``rollout (batched step)``: the planner's rollout, one
  ``scan`` of TAL fast's batched step (:mod:`taljax.models.tal_rollout`: the control
  branch for all steps at once, fused heads); ``rollout + cost``: with the running and
  terminal cost, as the planner runs it.
* ``chosen``: the one-sample rollout of the updated sequence (what the view draws).
* ``Planner, 2 workers``: :class:`taljax.mppi.Planner` with ``workers=2``, and its
  programs: ``first`` (map fill, embedding, the draw), one block of ``K / 2`` samples'
  rollout and cost alone and two at once (each from its own thread), ``last`` (update,
  chosen rollout).
* ``--ops``: the compiled plan itself, op by op: XLA:CPU's profiler (``jax.profiler``'s
  trace) times every operation the program runs (its fusions, library calls and loops),
  per plan, each with the JAX source it came from; loops are listed but not summed (their
  bodies' ops are). This is where a plan's time goes, inside the one XLA program.
* Per layer of the step, each in a ``scan`` of ``H`` steps whose input is carried from
  step to step (so XLA cannot hoist it out of the loop; the folded product with the
  samples last, as the planner runs it, the others as the model's layers, ``[K,
  features]``): attention hidden layer (4 -> 64,
  LayerNorm, sigmoid), the folded ``64 -> 128`` product, the map branch, the state and
  control branches, the two heads, the pose update (SE(2) increment: sin / cos), and the
  default running cost.

Each piece compiles with the planner's XLA options for the model
(:func:`taljax.mppi.compiler_options`), as the plan does; each is the median of repeated
calls after compilation, with ``block_until_ready``;
FLOPs from XLA's cost analysis where it counts them (loop-free pieces).

    python benchmarks/plan_profile.py [--samples K] [--horizon H] [--ops N] [--json FILE]
"""

from __future__ import annotations

import argparse
import collections
import functools
import glob
import gzip
import json
import os
import re
import statistics
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from _util import write_json, default_out  # noqa: E402

from taljax import checkpoint as ckpt  # noqa: E402
from taljax import mppi  # noqa: E402
from taljax.models import base, tal  # noqa: E402


WARMUP = 5


def timeit(f, *args, repeats: int = 50, budget_s: float = 3.0) -> float:
    """Median seconds of ``f(*args)`` (compiled first, then a few untimed calls: right after
    a compilation the first plans ran up to 40% slower)."""
    for _ in range(WARMUP):
        jax.block_until_ready(f(*args))
    ts = []
    t_end = time.perf_counter() + budget_s
    while len(ts) < 5 or (len(ts) < repeats and time.perf_counter() < t_end):
        t = time.perf_counter()
        jax.block_until_ready(f(*args))
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def flops_of(f, *args, jit=jax.jit) -> float:
    ca = jit(f).lower(*args).compile().cost_analysis()
    if isinstance(ca, (list, tuple)):
        ca = ca[0]
    return float(ca.get("flops", float("nan"))) if ca else float("nan")


def carried(layer, x0, h, jit=jax.jit):
    """``h`` steps of ``x <- layer(x)``: the input carried, so nothing is hoisted."""
    def run(x):
        return jax.lax.scan(lambda c, _: (layer(c), None), x, None, length=h)[0]
    return jit(run)


_INSTR = re.compile(r'^\s*(?:ROOT )?%([\w.\-]+) = ')
_SOURCE = re.compile(r'metadata=\{op_name="([^"]*)"')


def op_profile(compiled, args, plans: int = 50) -> list[dict]:
    """Per operation of the ``compiled`` program (``jax.jit(...).lower(...).compile()``):
    microseconds per call of ``compiled(*args)``, calls per call (a loop body's ops run once
    per iteration) and the JAX source (its op_name without the ``jit(...)/`` prefixes),
    from XLA's own trace of ``plans`` calls; longest first."""
    names = {}
    for line in compiled.as_text().splitlines():
        m = _INSTR.match(line)
        if m:
            src = _SOURCE.search(line)
            names[m.group(1)] = src.group(1) if src else ""
    for _ in range(5):
        jax.block_until_ready(compiled(*args))
    with tempfile.TemporaryDirectory() as d:
        jax.profiler.start_trace(d, create_perfetto_trace=True)
        for _ in range(plans):
            jax.block_until_ready(compiled(*args))
        jax.profiler.stop_trace()
        (trace,) = glob.glob(os.path.join(d, "**", "perfetto_trace.json.gz"), recursive=True)
        with gzip.open(trace) as f:
            events = json.load(f)["traceEvents"]
    spent, calls = collections.Counter(), collections.Counter()
    for e in events:
        if e.get("ph") == "X" and e.get("name") in names:
            spent[e["name"]] += e["dur"]
            calls[e["name"]] += 1
    rows = []
    for name, us in spent.most_common():
        src = re.sub(r"(jit\([^)]*\)/|closed_call/|while/body/|vmap\(\)/)", "", names[name]) or name
        rows.append({"op": name, "us": us / plans, "calls": calls[name] / plans, "source": src,
                     "loop": name.startswith("while")})
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, default=400)
    ap.add_argument("--horizon", type=int, default=20)
    ap.add_argument("--ops", type=int, default=25, metavar="N",
                    help="also list the compiled plan's N longest operations (0: skip)")
    ap.add_argument("--json", default=default_out("plan_profile.json"))
    args = ap.parse_args(argv)
    k, h = args.samples, args.horizon

    c = ckpt.load_default()
    model, v = c.model, jax.tree_util.tree_map(jnp.asarray, c.variables)
    cfg = mppi.MPPIConfig(samples=k, horizon=h)
    rng = np.random.default_rng(0)
    obs = mppi.observation(rng.normal(0, 0.05, (64, 64)), [0.0, 0.0], [0.0, 0.0, 0.06, 0.0, 0.0, 0.0], [1.5, 0.3])
    state = mppi.init_state(cfg, jax.random.PRNGKey(0))
    rows = []

    def row(name, seconds, flops=float("nan"), note=""):
        rows.append({"piece": name, "ms": seconds * 1e3, "gflops": flops / seconds / 1e9 if flops == flops else None,
                     "note": note})
        g = f"{flops / seconds / 1e9:8.1f}" if flops == flops else "       -"
        print(f"{name:<34}{seconds * 1e3:9.3f} ms{g} GFLOP/s  {note}", flush=True)

    print(f"TAL fast, {k} samples x {h} steps, default cost; median of repeats after compilation")
    row("plan", timeit(lambda: mppi.plan(cfg, model, v, state, obs)))
    row("plan (no checks)", timeit(lambda: mppi.core._plan(cfg, model, v, state, obs)))
    nothing = jax.jit(lambda v, s, o: o.goal[0])
    row("dispatch", timeit(nothing, v, state, obs), note="a jitted no-op on the same arguments")
    row("host checks", timeit(lambda: mppi.core._check_inputs(cfg, model, state, obs)))

    # Every piece compiled as the planner compiles its programs (the model's XLA options).
    jit = functools.partial(jax.jit, compiler_options=mppi.compiler_options(model))
    embed = jit(model.embed_map)
    row("embed_map", timeit(embed, v, obs.heights, obs.center),
        flops_of(model.embed_map, v, obs.heights, obs.center, jit=jit))
    cnn = jit(lambda v, hm: model.map_embedding(v, hm[None])[0])
    row("  map CNN", timeit(cnn, v, obs.heights), flops_of(lambda v, hm: model.map_embedding(v, hm[None])[0],
                                                             v, obs.heights, jit=jit))
    z_m = cnn(v, obs.heights)[0]
    fold = jit(model.fold)
    row("  fold", timeit(fold, v, z_m), flops_of(model.fold, v, z_m, jit=jit))

    key = jax.random.PRNGKey(1)
    noise = jit(lambda key: jax.random.normal(key, (k, h, 2)))
    row("noise", timeit(noise, key))

    ctx = embed(v, obs.heights, obs.center)
    controls = jnp.clip(noise(key) * jnp.asarray(cfg.noise_sigma), -1, 1)
    d0 = jnp.float32(1.5)

    def rollout(v, ctx, controls):
        def one(seq):
            return jax.lax.scan(lambda x, u: (model.step(v, ctx, x, u),) * 2, obs.state, seq)[1]
        return jax.vmap(one)(controls)

    row("rollout (vmap of step)", timeit(jit(rollout), v, ctx, controls))
    batched = jit(lambda v, ctx, controls: base.batched_rollout(model, v, ctx, obs.state, controls))
    row("rollout (batched step)", timeit(batched, v, ctx, controls))
    rc = jit(lambda v, ctx, controls: mppi.core._rollout_costs(cfg, model, v, ctx, obs, controls, d0))
    row("rollout + cost", timeit(rc, v, ctx, controls))
    chosen = jit(lambda v, ctx, seq: base.batched_rollout(model, v, ctx, obs.state, seq[None]))
    row("chosen (1 sample)", timeit(chosen, v, ctx, controls[0]))

    # mppi.Planner with two workers: its programs, and two blocks of K / 2 at once.
    with mppi.Planner(cfg, model, v, workers=2) as p2:
        row("Planner, 2 workers", timeit(lambda: p2(state, obs)), note="two host threads, the samples in 2 blocks")
        o2, ctx2, d02, nom2, vs2, aux2, in2, key2 = jax.block_until_ready(
            mppi.workers._first(cfg, model, v, state, obs, parts=2))
        row("  first (embed, draw, inputs)", timeit(lambda: mppi.workers._first(cfg, model, v, state, obs, parts=2)))

        def block(i):
            return jax.block_until_ready(mppi.workers._part(cfg, model, aux2, in2[i], o2, vs2[i], d02))

        def both():
            other = p2._pool.submit(block, 1)
            return block(0), other.result()

        row(f"  one block of {k // 2} (rollout + cost)", timeit(block, 0))
        row("  two blocks at once", timeit(both))
        (xa, ca), (xb, cb) = both()
        row("  last (update, chosen)", timeit(lambda: mppi.workers._last(cfg, model, v, ctx2, o2, nom2, vs2, (xa, xb),
                                                                  (ca, cb), key2)))

    # Per layer, carried through h steps at [k, ...].
    x64 = jnp.asarray(rng.normal(size=(k, 64)), jnp.float32)
    x128 = jnp.asarray(rng.normal(size=(k, 128)), jnp.float32)
    q4 = jnp.asarray(rng.normal(size=(k, 4)), jnp.float32)

    def att_hidden(q):
        return model._apply(v, "e_ta_hidden", q)[:, :4]
    row("  attention 4->64 LN sigmoid", timeit(carried(att_hidden, q4, h, jit), q4) / h, note="per step")

    def folded(x):    # as the planner's step runs it: samples last, [F, K] -> [128, K]
        return (jax.lax.dot_general(ctx["M"], x, (((0,), (0,)), ((), ()))) + ctx["c"][:, None])[:64]
    row("  folded 64->128", timeit(carried(folded, x64.T, h, jit), x64.T) / h, 2 * k * 64 * 128, note="per step")

    def branch(x):
        z = model._apply(v, "map_branch", x)
        return jnp.concatenate([z, z, z, z, z, z, z, z], axis=1)
    row("  map branch 128->16", timeit(carried(branch, x128, h, jit), x128) / h, note="per step")
    s6 = jnp.asarray(rng.normal(size=(k, 6)), jnp.float32)
    u2 = jnp.asarray(rng.normal(size=(k, 2)), jnp.float32)
    z16 = jnp.asarray(rng.normal(size=(k, 16)), jnp.float32)

    def heads(z):
        out = model._apply(v, "heads", z, s6, u2)
        return jnp.concatenate([out, out, out[:, :4]], axis=1)
    row("  state, control branches + heads", timeit(carried(heads, z16, h, jit), z16) / h, note="per step")
    x12 = jnp.tile(obs.state, (k, 1))
    dn = jnp.asarray(rng.normal(0, 0.1, size=(k, 6)), jnp.float32)

    def update(x):
        return jax.vmap(lambda xi, di: tal.advance(xi[:6], tal.to_increment(v, di, xi[:6], xi[6:])))(x, dn)
    row("  pose update (SE(2), sin/cos)", timeit(carried(update, x12, h, jit), x12) / h, note="per step")
    u0 = jnp.zeros((k, 2))

    def cost(x):
        cs = jax.vmap(lambda xi, ui: mppi.default_running_cost(cfg, xi, ui, obs, d0))(x, u0)
        return x + 1e-9 * cs[:, None]
    row("  running cost", timeit(carried(cost, x12, h, jit), x12) / h, note="per step")

    ops = []
    if args.ops:
        compiled = mppi.core._plan.lower(cfg, model, v, state, obs).compile()   # the jit boundary behind plan
        ops = op_profile(compiled, (v, state, obs))
        leaf = sum(r["us"] for r in ops if not r["loop"])
        # Tracing adds its own cost to every op: read the shares, not the sum against "plan".
        print(f"\nThe compiled plan, op by op (XLA's trace, us per plan, tracing included; {leaf / 1e3:.2f} ms "
              f"in its ops, loops not summed):")
        for r in ops[:args.ops]:
            print(f"{r['us']:9.1f} us  x{r['calls']:<4g} {r['op']:<40} {r['source'][-70:]}")
    write_json(args.json, {"samples": k, "horizon": h, "devices": [str(d) for d in jax.devices()],
                           "command": "python benchmarks/plan_profile.py " + " ".join(argv or sys.argv[1:]),
                           "rows": rows, "ops": ops[:60]})
    return 0


if __name__ == "__main__":
    sys.exit(main())
