"""What TAL's failure term (``MPPIConfig.failure_weight``, :class:`taljax.models.tal.FailureHead`)
costs a plan.

TAL fast with ``taljax.planners.NAV_MPPI`` (400 samples x 20 steps): the shipped model
without the term, and the same model with a failure head (``--checkpoint``, else the
shipped one given a freshly drawn head: a plan's cost does not depend on the values) and
the term on. The median wall time of a plan after compilation (``block_until_ready``), in
rotating blocks so that both variants see the same phases of a noisy machine (the median
over blocks of each block's median), and the compile time (the first call) on its own. The
map: what the robot sees 40% of the way across hard layout ``--seed``
(``benchmarks/guide_cost.py``'s observation).

    python benchmarks/failure_cost.py [--checkpoint CK] [--calls 20] [--blocks 5] [--json FILE]

Prints a table; writes ``{"rows": [{"variant", "plan_ms", "hz", "compile_s", "block_ms"}],
"cpu"}`` to ``--json`` (default ``benchmarks/out/failure_cost.json``; the committed one:
``--json benchmarks/results/failure_cost.json``).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(__file__))
from _util import cpu_info, default_out, rotated_medians, write_json  # noqa: E402
from guide_cost import _observation  # noqa: E402

WEIGHT = 10.0   # any weight above 0 costs the same; this is the rule's first


def _headed(checkpoint):
    """(model, variables) of TAL fast with a failure head."""
    import jax

    from taljax import checkpoint as ckpt
    from taljax.models import tal

    if checkpoint:
        c = ckpt.load(checkpoint, model="tal", preset="fast")
        if not c.config.failure_hidden:
            raise ValueError(f"{checkpoint}: this TAL has no failure head (taljax train failure makes one)")
        return c.model, c.variables
    c = ckpt.load_default()
    model = tal.TAL(dataclasses.replace(c.config, failure_hidden=32))
    head = model.init(jax.random.PRNGKey(0), only=tal.FAILURE)["params"]
    return model, {**c.variables, "params": {**c.variables["params"], **head}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", help="a TAL fast checkpoint with a failure head (default: the shipped model "
                                         "with a freshly drawn head)")
    ap.add_argument("--calls", type=int, default=20, help="plans a block")
    ap.add_argument("--blocks", type=int, default=5)
    ap.add_argument("--seed", type=int, default=41, help="hard layout whose start the plans see")
    ap.add_argument("--json", default=default_out("failure_cost.json"))
    args = ap.parse_args(argv)
    if args.calls < 1 or args.blocks < 1:
        print("failure_cost: error: --calls and --blocks must be at least 1", file=sys.stderr)
        return 2
    import jax

    from taljax import checkpoint as ckpt
    from taljax import mppi, planners

    try:
        model, variables = _headed(args.checkpoint)
    except (ckpt.CheckpointError, ValueError) as e:
        print(f"failure_cost: error: {e}", file=sys.stderr)
        return 2
    obs = _observation(args.seed)
    base = ckpt.load_default()
    on = dataclasses.replace(planners.NAV_MPPI, failure_weight=WEIGHT)
    variants = []
    for name, cfg, m, v in (("off (shipped model)", planners.NAV_MPPI, base.model, base.variables),
                            (f"on (failure_weight {WEIGHT:g})", on, model, variables)):
        state = mppi.init_state(cfg, jax.random.PRNGKey(0))

        def call(c=cfg, m=m, v=v, s=state):
            return mppi.plan(c, m, v, s, obs)

        t0 = time.perf_counter()
        jax.block_until_ready(call())
        variants.append({"variant": name, "call": call, "compile_s": time.perf_counter() - t0})
    for var, blocks in zip(variants, rotated_medians([v["call"] for v in variants], args.calls, args.blocks)):
        var["blocks"] = blocks
    rows = []
    print(f"{'failure term':28} {'ms':>7} {'Hz':>6} {'compile s':>9}")
    for var in variants:
        ms = statistics.median(var["blocks"]) * 1e3
        rows.append({"variant": var["variant"], "plan_ms": ms, "hz": 1e3 / ms, "compile_s": var["compile_s"],
                     "block_ms": [b * 1e3 for b in var["blocks"]]})
        print(f"{var['variant']:28} {ms:7.2f} {1e3 / ms:6.1f} {var['compile_s']:9.2f}")
    write_json(args.json, {"command": "python benchmarks/failure_cost.py " + " ".join(argv or sys.argv[1:]),
                           "samples": planners.NAV_MPPI.samples, "horizon": planners.NAV_MPPI.horizon,
                           "calls": args.calls, "blocks": args.blocks, "seed": args.seed, "rows": rows,
                           "cpu": cpu_info()})
    return 0


if __name__ == "__main__":
    sys.exit(main())
