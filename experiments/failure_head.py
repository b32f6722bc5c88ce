"""Does TAL's failure head see the failures coming, where the planner's map terms do not?

    python experiments/failure_head.py --data DATA --checkpoint CK [--out runs/failure_head]

``DATA``: a data set of navigation-trial bags (``taljax navigate --bags``) that the head
did not train on; ``CK``: a TAL checkpoint with a failure head (``taljax train failure``).
Every example of :func:`taljax.train.failure.examples` (each tick's map queried at the
poses 0-2 s ahead, labelled 1 where the robot stalled or rolled over within the head's
``within_s`` of that pose's tick), split off by nothing (all splits: the data set is held
out as a whole), scored four ways:

* the head's probability (:meth:`taljax.models.tal.TAL.failure`);
* the planner's own map probes at the same pose (:mod:`taljax.costs`, ``NAV_MPPI``'s
  geometry): the high-centring rise (``belly_rise``), the rise ahead (``obstacle_rise``)
  and the larger of the ground's roll and pitch (``map_tilt``).

Reports each score's ROC AUC over all examples and by offset (how far ahead of the map's
tick the pose lies), with the head's mean probability per class; and again on the
*approach* alone (the ticks from a failure's start on left out: a stalled robot's pose is
easy to score, and the planner already pays for it; what it lacks is the trap still ahead). Writes
``failure_head.json``, ``failure_head.md`` and ``failure_head.png`` (ROC curves) to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

SCORES = ("failure head", "belly_rise", "obstacle_rise", "map_tilt")


def map_scores(ds, ex: dict, chunk: int = 512) -> dict[str, np.ndarray]:
    """The planner's map probes at each example's pose on its map: ``{name: [E]}``."""
    import jax
    import jax.numpy as jnp

    from taljax import costs, mppi
    from taljax.planners import NAV_MPPI

    cfg = NAV_MPPI

    def one(h, x):
        obs = mppi.Observation(h, jnp.zeros(2), x, jnp.zeros(2))
        return jnp.stack([costs.belly_rise(cfg, x, obs), costs.obstacle_rise(cfg, x, obs),
                          jnp.max(costs.map_tilt(cfg, x, obs))])

    f = jax.jit(jax.vmap(one))
    out = []
    for k in range(0, len(ex["map"]), chunk):
        pm = ex["pose_map"][k:k + chunk]
        x = np.zeros((len(pm), 12), np.float32)
        x[:, :2], x[:, 5] = pm[:, :2], pm[:, 2]      # map frame: the map's centre at the origin
        out.append(np.asarray(f(jnp.asarray(ds.maps_at(ex["map"][k:k + chunk])), jnp.asarray(x))))
    s = np.concatenate(out) if out else np.zeros((0, 3))
    return {"belly_rise": s[:, 0], "obstacle_rise": s[:, 1], "map_tilt": s[:, 2]}


def run(args) -> dict:
    import jax
    import jax.numpy as jnp

    from taljax import checkpoint as ckpt
    from taljax.dataset import Dataset
    from taljax.dataset.trials import trial_events
    from taljax.models import tal
    from taljax.train import failure
    from taljax.train.config import FailureConfig, config_of

    c = ckpt.load(args.checkpoint, model="tal")
    if not c.config.failure_hidden:
        raise ValueError(f"{args.checkpoint}: this TAL has no failure head (taljax train failure makes one)")
    tc = c.meta.get("train_config") or {}
    cfg = config_of(FailureConfig, {**tc, "offsets": tuple(tc.get("offsets", FailureConfig.offsets))})
    ds = Dataset.load(args.data)
    events = trial_events(ds)
    model = tal.TAL(c.config)
    res_by = {}
    for what, stalled in (("all", True), ("approach", False)):
        labels = failure.tick_labels(ds, events, cfg.within_s, cfg.stuck_window_s, stalled=stalled)
        ex = failure.examples(ds, labels, cfg)
        feats = failure.features(model, c.variables, ds, ex, motion=c.config.failure_motion)
        p = np.asarray(jax.nn.sigmoid(model.failure_logit(c.variables, jnp.asarray(feats))))
        scores = {"failure head": p, **map_scores(ds, ex)}
        res_by[what] = (scores, ex)
    scores, ex = res_by["all"]
    p, y, offs = scores["failure head"], ex["label"], ex["offset"]
    res = {"command": "python experiments/failure_head.py " + " ".join(sys.argv[1:]), "data": args.data,
           "checkpoint": args.checkpoint, "within_s": cfg.within_s, "offsets": list(cfg.offsets),
           "trials": {o: sum(e is not None and e.outcome == o for e in trial_events(ds))
                      for o in ("success", "stuck", "rollover", "timeout", "non_finite")},
           "examples": int(len(y)), "failure_rate": float(y.mean()) if len(y) else None,
           "head": {"p_failure_mean": float(p[y > 0.5].mean()), "p_other_mean": float(p[y < 0.5].mean())},
           "auc": {name: failure.auc(s, y) for name, s in scores.items()},
           "auc_by_offset": {str(k): {name: failure.auc(s[offs == k], y[offs == k]) for name, s in scores.items()}
                             for k in cfg.offsets}}
    a_scores, a_ex = res_by["approach"]
    a_y, a_offs = a_ex["label"], a_ex["offset"]
    res["approach"] = {"examples": int(len(a_y)), "failure_rate": float(a_y.mean()) if len(a_y) else None,
                       "auc": {name: failure.auc(s, a_y) for name, s in a_scores.items()},
                       "auc_by_offset": {str(k): {name: failure.auc(s[a_offs == k], a_y[a_offs == k])
                                                  for name, s in a_scores.items()} for k in cfg.offsets}}
    os.makedirs(args.out, exist_ok=True)
    from taljax._fs import atomic_file

    with atomic_file(os.path.join(args.out, "failure_head.json"), "w") as f:
        json.dump(res, f, indent=1)
    with atomic_file(os.path.join(args.out, "failure_head.md"), "w") as f:
        f.write(markdown(res))
    _plot(scores, y, os.path.join(args.out, "failure_head.png"))
    print(markdown(res))
    return res


def markdown(res: dict) -> str:
    t, a = res["trials"], res["approach"]
    return "\n".join([
        f"Held-out trial bags: {t['success']} reached the goal, {t['stuck']} stuck, {t['rollover']} rolled over, "
        f"{t['timeout']} timed out, {t['non_finite']} ended on a non-finite plan; {res['examples']} examples (a "
        f"failure within {res['within_s']:g} s: {res['failure_rate']:.1%}). The head's mean probability: "
        f"{res['head']['p_failure_mean']:.3f} at failures, {res['head']['p_other_mean']:.3f} elsewhere.", "",
        *_table(res, res["offsets"]), "",
        f"Approach only (the ticks from a failure's start on left out, so that a failure soon is one still "
        f"ahead: {a['examples']} examples, {a['failure_rate']:.1%} failing):", "",
        *_table(a, res["offsets"])]) + "\n"


def _table(r: dict, offsets) -> list[str]:
    """Each score's AUC over all examples of ``r`` and by offset, as Markdown rows."""
    lines = ["| score | AUC, all | " + " | ".join(f"pose {k} ticks ahead" for k in offsets) + " |",
             "|---|---|" + "---|" * len(offsets)]
    for name in SCORES:
        row = [_f(r["auc"][name])] + [_f(r["auc_by_offset"][str(k)][name]) for k in offsets]
        lines.append(f"| {name} | " + " | ".join(row) + " |")
    return lines


def _f(x) -> str:
    return "-" if x is None else f"{x:.3f}"


def _plot(scores: dict, y: np.ndarray, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from taljax._fs import atomic_file

    fig, ax = plt.subplots(figsize=(5, 5))
    pos = y > 0.5
    for name, s in scores.items():
        order = np.argsort(-s, kind="mergesort")
        tpr = np.r_[0, np.cumsum(pos[order]) / max(pos.sum(), 1)]
        fpr = np.r_[0, np.cumsum(~pos[order]) / max((~pos).sum(), 1)]
        ax.plot(fpr, tpr, label=name)
    ax.plot([0, 1], [0, 1], "k:", lw=0.8)
    ax.set_xlabel("false positive rate")
    ax.set_ylabel("true positive rate")
    ax.set_title("a stall or rollover soon: held-out trial bags")
    ax.legend()
    fig.tight_layout()
    with atomic_file(path, "wb") as f:
        fig.savefig(f, format="png", dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="a data set of held-out trial bags (taljax navigate --bags)")
    ap.add_argument("--checkpoint", required=True, help="a TAL checkpoint with a failure head (taljax train failure)")
    ap.add_argument("--out", default="runs/failure_head")
    args = ap.parse_args(argv)
    from taljax.checkpoint import CheckpointError
    from taljax.dataset import DatasetError

    try:
        run(args)
    except (DatasetError, CheckpointError, ValueError) as e:
        print(f"failure_head: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
