"""Planning frequency of the jitted MPPI planner (:func:`taljax.mppi.plan`) for every model.

For each model (TAL reference, TAL fast, WMVCT, explicit-patch, kinematic) at 400 samples
x 20 steps, then scaling with samples (100 to 6400, horizon 20) and horizon (10 to 80, 400
samples): median wall time of repeated plans after compilation (``block_until_ready``),
the compile time, XLA's temporary buffer size and the process's peak RSS, and the
achieved FLOP/s next to that of a large float32 matrix product measured in the same run.

FLOPs per plan are counted from XLA's cost analysis of the loop-free pieces (one batched
model step and the map embedding; XLA does not multiply a while loop's body by its trip
count): ``iterations * (K + 1) * H * step + embed``. The cost function is not counted.

TAL reference uses freshly initialised variables unless ``--reference`` names a
checkpoint (the cost of a plan does not depend on the values); its scaling rows stop at
800 samples and 40 steps (a 6400-sample plan takes about a minute on 2 cores).

    python benchmarks/planning_frequency.py [--quick] [--json FILE] [--reference CKPT] [--no-peers]
        [--jax-mppi-src CHECKOUT/src]

Also: :func:`taljax.mppi.plan_batch` and :meth:`taljax.mppi.Planner.batch` (2 workers) for
1 to 64 observations at once (:func:`batched`), TAL fast's plan by
:class:`taljax.mppi.Planner` with 1 and 2 workers (:func:`workers`), after the machine sat
idle between plans (:func:`idle_gaps`), and against jax_mppi and pytorch_mppi driving the
same network (``benchmarks/_peers.py``; each where installed), in rotating blocks and
interleaved call by call (:func:`peers`), with each peer's time over taljax's round by
round (:func:`paired_ratios`: the machine's drift cancels) and the CPU time the host stole.

Prints a table; writes one JSON row per measurement
(``{"model", "samples", "horizon", "hz", "compile_s", ...}``; the peers' under ``peers``
and ``peers_paired``) to ``--json``
(default ``benchmarks/out/planning_frequency.json``, git-ignored; the committed
results are written with ``--json benchmarks/results/planning_frequency.json``).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import os
import platform
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from _util import PeakMemory, cpu_info, cpu_times, steal_share, write_json, default_out  # noqa: E402

from taljax import checkpoint as ckpt  # noqa: E402
from taljax import models, mppi  # noqa: E402

SAMPLES = (100, 200, 400, 800, 1600, 3200, 6400)
HORIZONS = (10, 20, 40, 80)
REFERENCE_LIMIT = (800, 40)   # largest samples, horizon measured for TAL reference


def load_models(reference: str | None):
    out = {}
    if reference:
        c = ckpt.load(reference, preset="reference")
        out["tal_reference"] = (c.model, c.variables)
    else:
        m = models.TAL(models.preset("reference"))
        out["tal_reference"] = (m, m.init(jax.random.PRNGKey(0)))
    for name, file in (("tal_fast", "tal_fast"), ("wmvct", "wmvct"), ("explicit", "explicit")):
        c = ckpt.load(ckpt.default_path(file))
        out[name] = (c.model, c.variables)
    k = models.kinematic()
    out["kinematic"] = (k, k.init())
    return {n: (m, jax.tree_util.tree_map(jnp.asarray, v)) for n, (m, v) in out.items()}


def _obs(rng):
    return mppi.observation(rng.normal(0, 0.05, (64, 64)), [0.0, 0.0], [0.0, 0.0, 0.06, 0.0, 0.0, 0.0], [1.5, 0.3])


def _flops(compiled) -> float:
    ca = compiled.cost_analysis()
    if isinstance(ca, (list, tuple)):
        ca = ca[0]
    return float(ca.get("flops", float("nan"))) if ca else float("nan")


def _jit(model):
    """``jax.jit`` with the planner's XLA options for ``model`` (:func:`taljax.mppi.compiler_options`)."""
    return functools.partial(jax.jit, compiler_options=mppi.compiler_options(model))


def embed_flops(model, variables, obs) -> float:
    """FLOPs of one ``embed_map`` (map encoder and, for TAL fast, the fold), by XLA's count."""
    return _flops(_jit(model)(model.embed_map).lower(variables, obs.heights, obs.center).compile())


def plan_flops(model, variables, cfg: mppi.MPPIConfig, obs, embed: float) -> float:
    """FLOPs per plan, given ``embed``: :func:`embed_flops`."""
    ctx_v = jax.jit(model.embed_map)(variables, obs.heights, obs.center)
    x = jnp.tile(obs.state, (cfg.samples, 1))
    u = jnp.zeros((cfg.samples, 2))
    step = jax.jit(jax.vmap(model.step, in_axes=(None, None, 0, 0))).lower(variables, ctx_v, x, u).compile()
    return cfg.iterations * (cfg.samples + 1) / cfg.samples * cfg.horizon * _flops(step) + embed


def matmul_gflops(n: int = 2048, repeats: int = 10) -> float:
    a = jnp.asarray(np.random.default_rng(0).normal(size=(n, n)), jnp.float32)
    f = jax.jit(lambda a: a @ a)
    f(a).block_until_ready()
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        f(a).block_until_ready()
        ts.append(time.perf_counter() - t)
    return 2 * n ** 3 / statistics.median(ts) / 1e9


def measure(name, model, variables, samples, horizon, rng, min_repeats=5, budget_s=8.0) -> dict:
    cfg = mppi.MPPIConfig(samples=samples, horizon=horizon)
    state = mppi.init_state(cfg, jax.random.PRNGKey(0))
    obs = _obs(rng)
    with PeakMemory() as mem:
        t = time.perf_counter()
        lowered = mppi.core._plan.lower(cfg, model, variables, state, obs)   # the jit boundary behind plan's checks
        compiled = lowered.compile()
        compile_s = time.perf_counter() - t
        # Untimed calls first, at least 3 and 0.5 s: right after another model's rows (TAL
        # reference's 1.4 s plans, 1.3 GB), TAL fast's first 50 plans read 9.4 ms against
        # 6.4 ms a minute later in the same run.
        t_warm = time.perf_counter() + 0.5
        for i in range(20):
            jax.block_until_ready(mppi.plan(cfg, model, variables, state, obs))
            if i >= 2 and time.perf_counter() > t_warm:
                break
        ts = []
        t_end = time.perf_counter() + budget_s
        while len(ts) < min_repeats or (time.perf_counter() < t_end and len(ts) < 50):
            t = time.perf_counter()
            u, state, info = mppi.plan(cfg, model, variables, state, obs)
            jax.block_until_ready((u, state, info))
            ts.append(time.perf_counter() - t)
    med = statistics.median(ts)
    e_flops = embed_flops(model, variables, obs)
    flops = plan_flops(model, variables, cfg, obs, e_flops)
    embed = _jit(model)(model.embed_map)      # as the plan compiles it
    # 200 calls (0.3 s for TAL fast) after 5: 30 after 1 read up to a third slower in the
    # first row of a model, right after another model's rows.
    embed_s = _median_time(lambda: embed(variables, obs.heights, obs.center), repeats=200, warmup=5)
    ma = compiled.memory_analysis()
    temp = getattr(ma, "temp_size_in_bytes", None) if ma is not None else None
    return {"model": name, "samples": samples, "horizon": horizon, "hz": 1.0 / med, "ms": med * 1e3,
            "ms_p90": float(np.percentile(ts, 90)) * 1e3, "ms_p99": float(np.percentile(ts, 99)) * 1e3,
            "embed_ms": embed_s * 1e3, "embed_share": embed_s / med,
            "embed_gflops": e_flops / embed_s / 1e9, "repeats": len(ts),
            "compile_s": compile_s,
            "gflop_per_plan": flops / 1e9, "achieved_gflops": flops / med / 1e9,
            "xla_temp_mib": temp / 2**20 if temp is not None else None, "peak_rss_mib": mem.peak / 2**20}


def _median_time(f, repeats: int = 30, warmup: int = 1) -> float:
    for _ in range(warmup):
        jax.block_until_ready(f())
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(f())
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def _percentiles(ts) -> dict:
    return {"ms": statistics.median(ts) * 1e3, "ms_p90": float(np.percentile(ts, 90)) * 1e3,
            "ms_p99": float(np.percentile(ts, 99)) * 1e3, "repeats": len(ts)}


def batched(model, variables, sizes=(1, 4, 16, 64), rng=None, budget_s: float = 6.0) -> list[dict]:
    """Plans per second for ``N`` observations at once: :func:`taljax.mppi.plan_batch` (one
    program, the plans one after the other inside it) and :meth:`taljax.mppi.Planner.batch`
    with 2 workers (plan's program for each, two host threads), alternating call by call."""
    cfg = mppi.MPPIConfig()
    rng = rng or np.random.default_rng(0)
    rows = []
    with mppi.Planner(cfg, model, variables, workers=2) as two:
        for n in sizes:
            obs = [_obs(rng) for _ in range(n)]
            obs = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *obs)
            states = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *[mppi.init_state(cfg, k) for k in
                                                                        jax.random.split(jax.random.PRNGKey(0), n)])
            calls = {"plan_batch": lambda: mppi.plan_batch(cfg, model, variables, states, obs),
                     "Planner.batch, 2 workers": lambda: two.batch(states, obs)}
            compile_s = {}
            for how, f in calls.items():
                t = time.perf_counter()
                jax.block_until_ready(f())
                compile_s[how] = time.perf_counter() - t
            ts, t_end = {how: [] for how in calls}, time.perf_counter() + budget_s
            while len(ts["plan_batch"]) < 5 or (time.perf_counter() < t_end and len(ts["plan_batch"]) < 50):
                for how, f in calls.items():
                    t = time.perf_counter()
                    jax.block_until_ready(f())
                    ts[how].append(time.perf_counter() - t)
            for how in calls:
                r = {"batch": n, "how": how, **_percentiles(ts[how]), "compile_s": compile_s[how]}
                r["plans_per_s"] = n / (r["ms"] / 1e3)
                rows.append(r)
                print(f"{how:<25} N={n:<4}{r['ms']:>9.2f} ms{r['plans_per_s']:>10.1f} plans/s "
                      f"(first call {compile_s[how]:.1f} s)", flush=True)
    return rows


def idle_gaps(model, variables, gaps_ms=(0, 10, 50, 100), calls: int = 40) -> list[dict]:
    """TAL fast's 400 x 20 plan after the machine sat idle for each gap (``time.sleep``)
    and, for 10 ms, after that long of other work on one thread (NumPy): a robot plans
    once per control tick, not back to back."""
    cfg = mppi.MPPIConfig()
    obs = _obs(np.random.default_rng(0))
    state = mppi.init_state(cfg, jax.random.PRNGKey(0))
    busy = np.random.default_rng(1).normal(size=(400, 400))

    def plan():
        return mppi.plan(cfg, model, variables, state, obs)

    for _ in range(5):
        jax.block_until_ready(plan())
    rows = []
    for gap, before in [(g, "idle") for g in gaps_ms] + [(10, "other work")]:
        ts = []
        for _ in range(calls):
            if before == "idle":
                time.sleep(gap / 1e3)
            else:
                t0 = time.perf_counter()
                while time.perf_counter() - t0 < gap / 1e3:
                    np.sin(busy)      # one thread (a BLAS product's threads spin on after it)
            t = time.perf_counter()
            jax.block_until_ready(plan())
            ts.append(time.perf_counter() - t)
        rows.append({"gap_ms": gap, "before": before, **_percentiles(ts)})
        print(f"after {gap:>4} ms {before:<11}{rows[-1]['ms']:>9.2f} ms  p90 {rows[-1]['ms_p90']:>7.2f}", flush=True)
    return rows


def workers(model, variables, counts=(1, 2), rounds: int = 20, block: int = 10) -> list[dict]:
    """TAL fast's 400 x 20 plan by :class:`taljax.mppi.Planner` with 1 and 2 workers (the
    samples' rollouts split over that many host threads), in rotating blocks as
    :func:`peers` times them."""
    cfg = mppi.MPPIConfig()
    obs = _obs(np.random.default_rng(0))
    state = mppi.init_state(cfg, jax.random.PRNGKey(0))
    planners = {n: mppi.Planner(cfg, model, variables, workers=n) for n in counts}
    for p in planners.values():
        for _ in range(5):
            jax.block_until_ready(p(state, obs))
    ts = {n: [] for n in counts}
    names = list(counts)
    for r in range(rounds):
        for n in names[r % len(names):] + names[:r % len(names)]:
            jax.block_until_ready(planners[n](state, obs))
            for _ in range(block):
                t = time.perf_counter()
                jax.block_until_ready(planners[n](state, obs))
                ts[n].append(time.perf_counter() - t)
    rows = []
    for n in counts:
        planners[n].close()
        r = {"workers": n, **_percentiles(ts[n])}
        r["hz"], r["p99_over_median"] = 1e3 / r["ms"], r["ms_p99"] / r["ms"]
        rows.append(r)
        print(f"workers={n}{r['ms']:>10.2f} ms  p90 {r['ms_p90']:>7.2f}  p99 {r['ms_p99']:>7.2f} "
              f"({r['p99_over_median']:.2f}x the median)  {r['hz']:>7.1f} Hz", flush=True)
    return rows


def peers(model, variables, jax_mppi_src: str | None, rounds: int = 20,
          block: int = 10) -> tuple[list[dict], list[dict]]:
    """taljax's plan (TAL fast, default cost, map embedded every plan), by :func:`mppi.plan`
    and by :class:`mppi.Planner` with 2 workers (with PlanInfo's trajectories and, as the
    peers return none, without: ``MPPIConfig(trajectories=False)``), against the peers
    driving the same network (no map, simple cost, ``_peers``), and taljax's plan on the
    peers' workload (the fold given, the simple cost).

    Each planner is timed in ``rounds`` blocks of ``block`` calls, after one untimed call,
    the blocks' order rotating every round (so all share the machine's drift): in use a
    planner runs alone, and called one after the other they slow each other down, which
    the ``interleaved`` columns show (each planner called once per turn, the order
    rotating). After pytorch_mppi its OpenMP threads spin on for a while (a plan took 13.6
    ms against 11.5 ms after a JAX call, same process, same minute), and even two JAX
    programs evict each other's data from the caches (TAL fast's plan 8.25 ms interleaved
    with the other JAX planners against 7.6 ms in blocks).

    Returns ``(rows, paired)``: a row per planner (its blocks' and interleaved times, and
    its block median in each round), and :func:`paired_ratios` of those round medians,
    with the share of CPU time the host stole meanwhile (:func:`_util.steal_share`)."""
    import _peers

    cfg = mppi.MPPIConfig()
    rng = np.random.default_rng(0)
    obs = _obs(rng)
    ctx = jax.jit(model.embed_map)(variables, obs.heights, obs.center)
    state = mppi.init_state(cfg, jax.random.PRNGKey(0))
    calls = {"taljax plan": lambda: mppi.plan(cfg, model, variables, state, obs)}
    two = mppi.Planner(cfg, model, variables, workers=2)
    calls["taljax Planner, 2 workers"] = lambda: two(state, obs)
    # What the peers return: the control and the next warm start, no trajectories kept.
    bare = mppi.Planner(dataclasses.replace(cfg, trajectories=False), model, variables, workers=2)
    calls["taljax Planner(2), no trajectories"] = lambda: bare(state, obs)
    s_cfg, s_model, s_vars = _peers.taljax_same_workload(model, variables, ctx)
    s_state = mppi.init_state(s_cfg, jax.random.PRNGKey(0))
    calls["taljax, peers' workload"] = lambda: mppi.plan(s_cfg, s_model, s_vars, s_state, obs)
    try:
        cmd, st = _peers.jax_mppi_command(model, variables, ctx, src=jax_mppi_src)
        calls["jax_mppi command"] = lambda: cmd(st, obs.state)
    except ImportError as e:
        print(f"peers: jax_mppi not available ({e}); give --jax-mppi-src CHECKOUT/src")
    try:
        import torch

        ctrl = _peers.pytorch_mppi_planner(variables, ctx)
        x0 = torch.tensor(np.array(obs.state))
        calls["pytorch_mppi command"] = lambda: ctrl.command(x0)
    except ImportError as e:
        print(f"peers: pytorch_mppi not available ({e}); pip install '.[peers]'")
    for f in calls.values():
        jax.block_until_ready(f())
    names = list(calls)

    def timed(n):
        t = time.perf_counter()
        jax.block_until_ready(calls[n]())
        return time.perf_counter() - t

    blocks = {n: [] for n in names}
    mixed = {n: [] for n in names}
    per_round = {n: [] for n in names}        # each round's block median: the paired ratios
    cpu0 = cpu_times()
    for r in range(rounds):
        order = names[r % len(names):] + names[:r % len(names)]
        for n in order:
            jax.block_until_ready(calls[n]())      # after another planner: untimed
            ts = [timed(n) for _ in range(block)]
            blocks[n] += ts
            per_round[n].append(statistics.median(ts))
        for _ in range(block // 2):
            for n in order:
                mixed[n].append(timed(n))
    steal = steal_share(cpu0, cpu_times())
    rows = []
    for n in names:
        mix = _percentiles(mixed[n])
        rows.append({"planner": n, **_percentiles(blocks[n]), "ms_interleaved": mix["ms"],
                     "ms_p99_interleaved": mix["ms_p99"], "ms_per_round": [t * 1e3 for t in per_round[n]]})
    two.close()
    bare.close()
    ours, ours_mix = rows[0]["ms"], rows[0]["ms_interleaved"]
    rows[1]["note"] = "mppi.Planner(workers=2): the samples' rollouts in two blocks on two host threads"
    rows[2]["note"] = ("the same with MPPIConfig(trajectories=False): no rollouts, nominal or chosen in PlanInfo, "
                       "as the peers return none")
    rows[3]["note"] = "taljax's plan with the fold given and the simple cost: what the peers compute"
    for r in rows:
        r["ratio_to_taljax"] = r["ms"] / ours
        r["ratio_to_taljax_interleaved"] = r["ms_interleaved"] / ours_mix
        print(f"{r['planner']:<26}{r['ms']:>9.2f} ms  p90 {r['ms_p90']:>7.2f}  p99 {r['ms_p99']:>7.2f}  "
              f"{r['ratio_to_taljax']:>5.2f}x taljax's time   interleaved {r['ms_interleaved']:>7.2f} ms "
              f"({r['ratio_to_taljax_interleaved']:.2f}x)", flush=True)
    if steal is not None:
        print(f"CPU time stolen by the host during these rounds: {steal:.1%}")
    paired = paired_ratios(per_round)
    for r in paired:
        r["steal_share"] = steal
        print(f"{r['peer']:<21} / {r['planner']:<36} per round: median {r['median']:.2f}x "
              f"(quartiles {r['p25']:.2f}-{r['p75']:.2f}), at least {r['target']:g}x in {r['share_at_target']:.0%} "
              f"of {r['rounds']} rounds", flush=True)
    return rows, paired


# What issue 17 asks of taljax's plan against each peer: at least the peer's rate (jax_mppi),
# at least 3x it (pytorch_mppi).
PEER_TARGETS = {"jax_mppi command": 1.0, "pytorch_mppi command": 3.0}
OURS = ("taljax plan", "taljax Planner, 2 workers", "taljax Planner(2), no trajectories")


def paired_ratios(per_round: dict) -> list[dict]:
    """Each peer's time over each of taljax's planners', round by round (``per_round``:
    planner -> its block median in every round): > 1 where taljax was faster. The rounds
    pair planners measured within a second of each other, so the machine's drift over a
    run (up to 2x here) cancels, where the ratio of whole-run medians mixes phases."""
    rows = []
    for peer, target in PEER_TARGETS.items():
        for ours in OURS:
            if peer not in per_round or ours not in per_round:
                continue
            q = np.asarray(per_round[peer]) / np.asarray(per_round[ours])
            rows.append({"peer": peer, "planner": ours, "rounds": int(q.size),
                         "median": float(np.median(q)), "p25": float(np.percentile(q, 25)),
                         "p75": float(np.percentile(q, 75)), "target": target,
                         "share_at_target": float(np.mean(q >= target))})
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="only the 400 x 20 rows")
    ap.add_argument("--json", default=default_out("planning_frequency.json"))
    ap.add_argument("--reference", help="TAL reference checkpoint (default: freshly initialised)")
    ap.add_argument("--models", help="comma-separated subset of the models")
    ap.add_argument("--no-peers", action="store_true", help="skip the comparison with other MPPI libraries")
    ap.add_argument("--jax-mppi-src", help="a jax_mppi source checkout's src folder (its PyPI release builds CUDA)")
    args = ap.parse_args(argv)
    try:
        model_set = load_models(args.reference)
    except ckpt.CheckpointError as e:
        print(f"planning_frequency: error: {e}", file=sys.stderr)
        return 2
    if args.models:
        want = args.models.split(",")
        bad = [m for m in want if m not in model_set]
        if bad:
            print(f"planning_frequency: error: unknown model {bad[0]!r}; choose from {', '.join(model_set)}",
                  file=sys.stderr)
            return 2
        model_set = {k: model_set[k] for k in want}
    rng = np.random.default_rng(0)
    mm_before = matmul_gflops()
    points = [(400, 20)]
    if not args.quick:
        points += [(k, 20) for k in SAMPLES if k != 400] + [(400, h) for h in HORIZONS if h != 20]
    rows = []
    print(f"{'model':<14}{'K':>6}{'H':>5}{'Hz':>9}{'ms':>9}{'p90':>8}{'p99':>8}{'embed':>7}{'compile s':>11}"
          f"{'GFLOP/plan':>12}{'GFLOP/s':>9}{'XLA temp MiB':>14}")
    for name, (model, variables) in model_set.items():
        for k, h in points:
            if name == "tal_reference" and (k > REFERENCE_LIMIT[0] or h > REFERENCE_LIMIT[1]):
                continue
            r = measure(name, model, variables, k, h, rng)
            rows.append(r)
            temp = f"{r['xla_temp_mib']:.1f}" if r["xla_temp_mib"] is not None else "-"
            print(f"{name:<14}{k:>6}{h:>5}{r['hz']:>9.1f}{r['ms']:>9.2f}{r['ms_p90']:>8.2f}{r['ms_p99']:>8.2f}"
                  f"{r['embed_share']:>7.0%}{r['compile_s']:>11.2f}"
                  f"{r['gflop_per_plan']:>12.3f}{r['achieved_gflops']:>9.1f}{temp:>14}", flush=True)
    batch_rows = peer_rows = paired_rows = gap_rows = worker_rows = []
    if "tal_fast" in model_set:
        print("\nBatched planning, TAL fast, 400 x 20 per observation:")
        batch_rows = batched(*model_set["tal_fast"], sizes=(1, 4) if args.quick else (1, 4, 16, 64))
        print("\nTAL fast, 400 x 20, mppi.Planner with 1 and 2 workers, in rotating blocks:")
        worker_rows = workers(*model_set["tal_fast"])
        print("\nTAL fast, 400 x 20, after the machine sat idle (or busy) between plans:")
        gap_rows = idle_gaps(*model_set["tal_fast"])
        if not args.no_peers:
            print("\nThe same network in other MPPI libraries (no map, simple cost), 400 x 20, in rotating blocks:")
            peer_rows, paired_rows = peers(*model_set["tal_fast"], args.jax_mppi_src)
    mm_after = matmul_gflops()
    base = {r["model"]: r for r in rows if r["samples"] == 400 and r["horizon"] == 20}
    summary = {"matmul_gflops": [mm_before, mm_after]}
    if "tal_fast" in base and "tal_reference" in base:
        summary["fast_over_reference"] = base["tal_fast"]["hz"] / base["tal_reference"]["hz"]
    fast_embed = [r["embed_gflops"] for r in rows if r["model"] == "tal_fast"]
    if fast_embed:
        # The same program in every TAL fast row (one map, whatever the samples and horizon):
        # the median of its measurements in this run.
        summary["fast_embed_gflops"] = statistics.median(fast_embed)
        summary["fast_embed_over_matmul"] = summary["fast_embed_gflops"] / max(mm_before, mm_after)
    by_name = {r["planner"]: r["ms"] for r in peer_rows}
    for peer in PEER_TARGETS:
        for ours in OURS:
            if peer in by_name and ours in by_name:
                # > 1: taljax (the map embedded in every plan) is that many times as fast as the peer
                summary[f"{peer.split()[0]} over {ours}"] = by_name[peer] / by_name[ours]
    for r in paired_rows:
        summary[f"{r['peer'].split()[0]} over {r['planner']}, per round"] = r["median"]
    print(f"\n2048^3 float32 matmul: {mm_before:.1f} / {mm_after:.1f} GFLOP/s (start / end of the run)")
    if "fast_embed_over_matmul" in summary:
        print(f"TAL fast's map embedding (CNN and fold): {summary['fast_embed_gflops']:.1f} GFLOP/s "
              f"(median of its {len(fast_embed)} rows), {summary['fast_embed_over_matmul']:.0%} of the faster matmul")
    for key, val in summary.items():
        if " over taljax" in key and not key.endswith("per round"):
            print(f"{key.replace(' over ', ' time / ')} time: {val:.2f}")
    if "fast_over_reference" in summary:
        print(f"TAL fast plans {summary['fast_over_reference']:.1f}x as often as TAL reference at 400 x 20 "
              f"({base['tal_fast']['hz']:.1f} Hz vs {base['tal_reference']['hz']:.2f} Hz)")
    out = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "cpu": cpu_info(),
                       "devices": [str(d) for d in jax.devices()], "jax": jax.__version__},
           "command": "python benchmarks/planning_frequency.py " + " ".join(argv if argv is not None else sys.argv[1:]),
           "summary": summary, "rows": rows, "batched": batch_rows, "workers": worker_rows,
           "idle_gaps": gap_rows, "peers": peer_rows, "peers_paired": paired_rows}
    write_json(args.json, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
