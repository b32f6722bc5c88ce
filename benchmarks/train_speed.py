"""Training throughput of both stages and both presets, on data of the real shapes.

Random maps, patches and transitions of the data set's shapes (64 x 64 maps, 13 x 9
patches): the cost of a step does not depend on the values. Compile time is reported
separately; step times are the median of repeats after block_until_ready.

    python benchmarks/train_speed.py [--repeats 10]

Writes benchmarks/out/train_speed.json (git-ignored; --out names another file).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from taljax import optim, train
from taljax.models import tal

sys.path.insert(0, os.path.dirname(__file__))
from _util import write_json, default_out  # noqa: E402


def _batch(stage, cfg, rng, n_maps=512):
    if stage == "tal":
        m, j = cfg.maps_per_batch, 16
        return {"heights": rng.normal(0, 0.2, (m, 64, 64)).astype(np.float32),
                "poses": rng.uniform(-1, 1, (m, j, 3)).astype(np.float32),
                "target": rng.normal(0, 0.1, (m, j, 13, 9)).astype(np.float32)}
    b = cfg.batch_size
    return {"map_index": rng.integers(0, n_maps, b).astype(np.int32),
            "pose_map": rng.uniform(-1, 1, (b, 3)).astype(np.float32),
            "prev": rng.normal(0, 0.05, (b, 6)).astype(np.float32),
            "control": rng.uniform(-1, 1, (b, 2)).astype(np.float32),
            "target": rng.normal(0, 1, (b, 6)).astype(np.float32)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--out", default=default_out("train_speed.json"))
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    rows = []
    for preset in ("fast", "reference"):
        model = tal.TAL(tal.preset(preset))
        v = model.init(jax.random.PRNGKey(0))
        for stage in ("tal", "kd"):
            cfg = train.TrainConfig(stage=stage)
            trained = tal.STAGE1 if stage == "tal" else tal.STAGE2
            tp = {k: v["params"][k] for k in trained}
            frozen = {"params": {k: x for k, x in v["params"].items() if k not in trained},
                      "batch_stats": v["batch_stats"], "norm": v["norm"]}
            state = train.TrainState(tp, optim.adam_init(tp), v["batch_stats"])
            z_all = (jnp.zeros((1,)) if stage == "tal"
                     else jnp.asarray(rng.normal(0, 1, (512, 6, 6, 160)).astype(np.float32)))
            batch = jax.tree_util.tree_map(jnp.asarray, _batch(stage, cfg, rng))
            t0 = time.perf_counter()
            state, m = train.train_step(state, frozen, batch, z_all, model, cfg, 10_000)
            jax.block_until_ready(m)
            compile_s = time.perf_counter() - t0
            times = []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                state, m = train.train_step(state, frozen, batch, z_all, model, cfg, 10_000)
                jax.block_until_ready(m)
                times.append(time.perf_counter() - t0)
            step = statistics.median(times)
            items = cfg.maps_per_batch * 16 if stage == "tal" else cfg.batch_size
            rows.append({"preset": preset, "stage": stage, "batch": items, "unit": "patches" if stage == "tal"
                         else "transitions", "compile_s": round(compile_s, 2), "step_ms": round(step * 1e3, 1),
                         "items_per_s": round(items / step, 1)})
    print(f"\n{'preset':<10}{'stage':<6}{'batch':>7}{'compile s':>11}{'step ms':>10}{'items/s':>11}")
    for r in rows:
        print(f"{r['preset']:<10}{r['stage']:<6}{r['batch']:>7}{r['compile_s']:>11.2f}{r['step_ms']:>10.1f}"
              f"{r['items_per_s']:>11.0f}  {r['unit']}")
    write_json(args.out, {"benchmark": "train_speed", "device": str(jax.devices()[0]), "cpus": os.cpu_count(),
                   "repeats": args.repeats, "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
