"""``taljax train``, ``taljax model``: training TAL and the baselines, inspecting checkpoints."""

from __future__ import annotations

import json
import os

from taljax.cli import _common as c
from taljax.train import config as tc      # the defaults shown are the configs' (no JAX import)

_B, _T = tc.BaselineConfig, tc.TrainConfig


def add_parsers(sub) -> None:
    _add_train(sub)
    _add_model(sub)


def _add_train(sub) -> None:
    tr = sub.add_parser("train", help="train TAL (stage 1 tal, then stage 2 kd), a baseline (wmvct, explicit) or "
                                      "the behaviour-cloning policy (bc)")
    tsub = tr.add_subparsers(dest="train_command", required=True, parser_class=c.Parser)
    for name, hlp in (("wmvct", "the WMVCT baseline: fitted Ackermann gains and ride height, attitude MLP"),
                      ("explicit", "the explicit-patch model: TAL's heads on the real footprint patch"),
                      ("bc", "the behaviour-cloning navigation policy (a recording's hindsight goals, or trial "
                             "bags to their goals)")):
        t = tsub.add_parser(name, help=hlp)
        t.add_argument("--data", required=True, help="data set directory (taljax dataset build)")
        t.add_argument("--out", required=True, help="run directory (checkpoint.msgpack, metrics.json)")
        t.add_argument("--epochs", type=c.count, default=tc.DEFAULT_EPOCHS[name],
                       help=f"epochs (default: {tc.DEFAULT_EPOCHS[name]})")
        t.add_argument("--lr", type=c.positive, default=_B.lr, help=f"peak learning rate (default: {_B.lr:g})")
        t.add_argument("--batch", type=c.count, default=_B.batch_size,
                       help=f"transitions per batch (default: {_B.batch_size})")
        t.add_argument("--seed", type=c.seed, default=_B.seed, help=f"initialisation and batch order seed "
                                                                   f"(default: {_B.seed})")
        if name == "bc":
            t.add_argument("--head", choices=tc.BC_HEADS, default=_B.bc_head,
                           help="mean: regression of the command (MSE, the paper's); bins: a categorical "
                                "distribution over each command's values, the most likely one driven "
                                f"(default: {_B.bc_head})")
            t.add_argument("--demos", choices=tc.BC_DEMOS, default=_B.bc_demos,
                           help="hindsight: every recorded tick, the pose 3 s later its goal (the paper's); "
                                "trials: navigation-trial bags (taljax navigate --bags) to their goals, the "
                                "teacher's labels where the bags carry them, else the trials that reached "
                                f"the goal (default: {_B.bc_demos})")
        t.add_argument("--overwrite", action="store_true",
                       help="replace a run in --out (kept until the new checkpoint is written)")
        t.add_argument("--no-progress", action="store_true", help="no progress bar")
        t.set_defaults(func=_train)
    _F = tc.FailureConfig
    t = tsub.add_parser("failure", help="TAL's failure head: the chance of a stall or rollover soon, from the "
                                        "terrain at a pose, learned from trial bags (taljax navigate --bags)")
    t.add_argument("--data", required=True, help="data set of navigation-trial bags (taljax dataset build)")
    t.add_argument("--tal", required=True, help="the TAL checkpoint or run to give the head (every other part kept)")
    t.add_argument("--out", required=True, help="run directory (checkpoint.msgpack: that TAL with the head)")
    t.add_argument("--within", type=c.number(float, 0, inclusive=True, high=60.0), default=_F.within_s,
                   metavar="S", help=f"a failure within S seconds of a pose counts (default: {_F.within_s:g})")
    t.add_argument("--stuck-window", type=c.number(float, 0, inclusive=True, high=600.0), default=_F.stuck_window_s,
                   metavar="S", help="the stuck monitor's window for bags that do not record their trial's: a stuck "
                                     f"robot stalled S seconds before the event (default: {_F.stuck_window_s:g}, "
                                     "navigate's)")
    t.add_argument("--approach-only", action="store_true",
                   help="leave out the ticks from each failure's start on (a robot already stalled), so that the "
                        "head learns the failures still ahead")
    t.add_argument("--motion", action="store_true",
                   help="the head also reads the state's last increment (speed, yaw rate, roll, pitch), so that in a "
                        "rollout it sees the motion the model predicts as well as the terrain")
    t.add_argument("--hidden", type=c.number(int, 1, inclusive=True, high=1024), default=_F.hidden,
                   help=f"the head's width (default: {_F.hidden})")
    t.add_argument("--epochs", type=c.count, default=_F.epochs, help=f"epochs (default: {_F.epochs})")
    t.add_argument("--lr", type=c.positive, default=_F.lr, help=f"peak learning rate (default: {_F.lr:g})")
    t.add_argument("--batch", type=c.count, default=_F.batch_size,
                   help=f"examples per batch (default: {_F.batch_size})")
    t.add_argument("--seed", type=c.seed, default=_F.seed,
                   help=f"initialisation and batch order seed (default: {_F.seed})")
    t.add_argument("--overwrite", action="store_true", help="replace a run in --out (kept until the new checkpoint)")
    t.add_argument("--no-progress", action="store_true", help="no progress bar")
    t.set_defaults(func=_train)
    for name, hlp in (("tal", "stage 1: map and terrain-attentive encoders, fusion, patch decoder"),
                      ("kd", "stage 2: kinodynamics heads on a frozen stage-1 model")):
        t = tsub.add_parser(name, help=hlp)
        t.add_argument("--data", required=True, help="data set directory (taljax dataset build)")
        t.add_argument("--out", required=True, help="run directory (checkpoint.msgpack, metrics.json)")
        if name == "tal":
            t.add_argument("--preset", choices=("fast", "reference"), default=None, help="model preset (default: fast)")
            t.add_argument("--init", default=None,
                           help="start from this TAL run or checkpoint (its preset; fresh optimiser and schedule)")
        else:
            t.add_argument("--tal", required=True,
                           help="stage-1 run directory or checkpoint (a stage-2 one: fine-tune its heads)")
            t.add_argument("--approach-repeats", type=c.number(int, 1, inclusive=True, high=1000), default=None,
                           metavar="N", help=f"each transition of a trial bag's approach to a failure (the "
                                             f"{tc.APPROACH_S:g} s before a stall or rollover starts) N times an "
                                             "epoch (default 1: as any other)")
            t.add_argument("--rollout-steps", type=c.count, default=None,
                           help="loss on K-step open-loop rollouts (default 1: the paper's one-step loss)")
            t.add_argument("--map-branch", type=c.number(int, 1, inclusive=True, high=4096), default=None, metavar="N",
                           help="fresh stage-2 layers with an N-wide map branch (the presets' is 128; narrower "
                                "plans faster) instead of --tal's; not with --resume")
            t.add_argument("--prune", action="store_true",
                           help="with --map-branch: start from --tal's own stage-2 layers, its map branch cut to "
                                "its N most important units, instead of fresh layers")
        # Settings default to None ("not given"): a new run fills in the defaults below, a
        # --resume keeps the run's own and refuses one given that differs.
        t.add_argument("--epochs", type=c.count, default=None,
                       help=f"epochs (default: {tc.DEFAULT_EPOCHS['tal']} for tal, {tc.DEFAULT_EPOCHS['kd']} for kd)")
        t.add_argument("--max-steps", type=c.count, default=None, help="stop after this many steps")
        t.add_argument("--lr", type=c.positive, default=None, help=f"peak learning rate (default: {_T.lr:g})")
        t.add_argument("--batch", type=c.count, default=None,
                       help=f"batch: maps per batch (tal, default {_T.maps_per_batch}) or transitions "
                            f"(kd, default {_T.batch_size})")
        t.add_argument("--seed", type=c.seed, default=None,
                       help=f"initialisation and batch order seed (default: {_T.seed})")
        t.add_argument("--checkpoint-every", type=c.count, default=None,
                       help="also checkpoint every N steps inside an epoch, so an interrupt loses at most N "
                            f"(default: {_T.checkpoint_every})")
        t.add_argument("--resume", action="store_true",
                       help="continue the run in --out exactly (settings given must match the run's)")
        t.add_argument("--overwrite", action="store_true",
                       help="replace a run in --out (kept until the new run's first checkpoint)")
        t.add_argument("--devices", type=c.jobs, default=None,
                       help="train on the first N visible devices, batch split over them (default: all)")
        t.add_argument("--coordinator", metavar="HOST:PORT", default=None,
                       help="train over several processes / hosts (jax.distributed): process 0's address, the same "
                            "for every process; each feeds its share of every batch, process 0 writes --out")
        t.add_argument("--num-processes", type=c.jobs, default=None, help="with --coordinator: how many processes")
        t.add_argument("--process-id", type=c.number(int, 0, inclusive=True, high=1023), default=None,
                       help="with --coordinator: this process's number, 0 .. N-1 (0 serves the coordinator)")
        t.add_argument("--no-progress", action="store_true", help="no progress bar")
        t.set_defaults(func=_train)


def _add_model(sub) -> None:
    mo = sub.add_parser("model", help="inspect models")
    msub = mo.add_subparsers(dest="model_command", required=True, parser_class=c.Parser)
    mi = msub.add_parser("info", help="parameter counts of a TAL preset or of any checkpoint (with its data and losses)")
    mi.add_argument("preset", metavar="PRESET|CHECKPOINT", help="reference, fast, or a checkpoint file / run directory")
    mi.add_argument("--map-cells", type=c.cells, default=64, help="map size in cells (default: 64)")
    me = msub.add_parser("export", help="copy a run's checkpoint without its resume state (the file to ship)")
    me.add_argument("run", help="run directory or checkpoint")
    me.add_argument("out", help="output checkpoint file (must not exist, see --overwrite)")
    me.add_argument("--overwrite", action="store_true", help="replace an existing output file")
    mi.add_argument("--json", action="store_true", help="machine-readable output")
    mi.set_defaults(func=_model_info)
    me.set_defaults(func=_model_export)


INTERRUPTED = {
    # Called with the parsed arguments, or None when the interrupt came before parsing ended.
    "train": lambda a: "nothing written" if a is None else (f"the last complete checkpoint in {a.out} is kept" +
                        (" (an --overwrite keeps the old run's until the new one's first)" if a.overwrite else
                         " (--resume continues from it)")
                        if os.path.exists(os.path.join(a.out, "checkpoint.msgpack")) else
                        f"no checkpoint written to {a.out}"),
    "model": "nothing written",
}


def _model_info(args) -> int:
    import jax

    from taljax import checkpoint
    from taljax.models import tal

    meta = None
    if args.preset in tal.PRESETS:
        try:
            cfg = tal.preset(args.preset, map_cells=args.map_cells)
        except ValueError as e:
            return c.fail(str(e))
        # Shapes are all a count needs: trace the initialiser, never run it (seconds, not 30).
        variables = jax.eval_shape(tal.TAL(cfg).init, jax.random.PRNGKey(0))
    else:
        path = os.path.join(args.preset, "checkpoint.msgpack") if os.path.isdir(args.preset) else args.preset
        if not os.path.exists(path):
            return c.fail(f"{args.preset}: not a preset ({', '.join(tal.PRESETS)}) nor a checkpoint")
        try:
            ck = checkpoint.load(path)
        except checkpoint.CheckpointError as e:
            return c.fail(str(e))
        cfg, variables, meta = ck.config, ck.variables, ck.meta
        if ck.kind != "tal":
            return _baseline_info(ck, args.json)
    counts = tal.param_counts(variables)
    info = {"preset": cfg.preset, "map_cells": cfg.map_cells, "params": counts}
    if meta is not None:
        info.update({k: meta.get(k) for k in ("stage", "provenance", "stage1", "stage2", "steps")})
    if args.json:
        print(json.dumps(info, indent=1))
        return 0
    print(f"TAL preset {cfg.preset} ({cfg.map_cells} x {cfg.map_cells} maps)")
    for k, v in counts.items():
        print(f"  {k:<10} {v:>12,d}")
    print(f"  float32    {counts['total'] * 4 / 2**20:>10.1f} MiB")
    if meta is not None:
        prov = meta.get("provenance", {})
        print(f"  trained:   stage {meta.get('stage')}, {meta.get('steps')} steps on {prov.get('data')} "
              f"({prov.get('transitions_train')} train transitions, {prov.get('patches_train')} patches)")
        if meta.get("stage1"):
            s1 = meta["stage1"]
            print(f"  stage 1:   test patch RMSE {s1['patch_rmse_m'] * 100:.2f} cm "
                  f"(mean patch {s1['mean_patch_rmse_m'] * 100:.2f} cm)")
        if meta.get("stage2"):
            s2 = meta["stage2"]
            print("  stage 2:   test one-step MAE " + ", ".join(
                f"{d} {s2['mae'][d]:.4f} (cv {s2['mae_constant_velocity'][d]:.4f})" for d in s2["mae"]))
    return 0


def _baseline_info(ck, as_json: bool) -> int:
    import jax
    import numpy as np

    n = sum(int(np.prod(np.shape(x))) for x in jax.tree_util.tree_leaves(ck.variables.get("params", {})))
    info = {"model": ck.kind, "map_cells": ck.config.map_cells, "params": {"total": n},
            **{k: ck.meta.get(k) for k in ("stage", "provenance", "gains", "steps", "test")}}
    if as_json:
        print(json.dumps(info, indent=1))
        return 0
    head = f", {ck.config.head} head, demonstrations {ck.meta.get('train_config', {}).get('bc_demos', 'hindsight')}" \
        if ck.kind == "bc" else ""
    print(f"{ck.kind} model ({ck.config.map_cells} x {ck.config.map_cells} maps{head}), {n:,d} trained parameters")
    if ck.meta.get("gains"):
        print("  gains:     " + ", ".join(f"{k} {v:.4f}" for k, v in ck.meta["gains"].items()))
    if ck.meta.get("test"):
        what = "command MAE" if ck.kind == "bc" else "one-step MAE"
        print(f"  test {what} " + ", ".join(f"{d} {v:.4f}" for d, v in ck.meta["test"]["mae"].items()))
    return 0


def _model_export(args) -> int:
    from taljax import _fs, checkpoint
    from taljax.journal import checkpoint_file

    def is_checkpoint(path):
        try:
            checkpoint.read_meta(path)
        except checkpoint.CheckpointError:
            return False
        return True

    try:
        _fs.check_distinct({"output": args.out}, {"RUN": checkpoint_file(args.run)})
        with _fs.exclusive(args.out, "output"):
            _fs.check_output_file(args.out, args.overwrite, "output", "a taljax checkpoint", is_checkpoint)
            ck = checkpoint.export(args.run, args.out)
    except (checkpoint.CheckpointError, ValueError) as e:
        return c.fail(str(e))
    what = f"preset {ck.config.preset}" if ck.kind == "tal" else f"model {ck.kind}"
    print(f"{args.out}: {os.path.getsize(args.out) / 2**20:.2f} MiB, {what}, stage {ck.meta.get('stage')}")
    return 0


def _join(args) -> int:
    """``--coordinator``: join the other processes before JAX sees a device; non-zero on failure."""
    from taljax import distributed

    if args.coordinator is None:
        if args.num_processes is not None or args.process_id is not None:
            return c.fail("--num-processes and --process-id need --coordinator HOST:PORT (process 0's address)")
        return 0
    if args.num_processes is None or args.process_id is None:
        return c.fail("--coordinator needs --num-processes and --process-id")
    if args.devices is not None:
        return c.fail("--devices with --coordinator: the mesh spans every device of every process")
    try:
        distributed.initialize(args.coordinator, args.num_processes, args.process_id)
    except distributed.DistributedError as e:
        return c.fail(str(e))
    return 0


def _train(args) -> int:
    import dataclasses

    failed = _join(args) if args.train_command in ("tal", "kd") else 0
    if failed:    # before JAX and the stages load: an absent coordinator is told in seconds
        return failed
    from taljax import train

    if args.train_command == "failure":
        cfg = train.FailureConfig(epochs=args.epochs, batch_size=args.batch, lr=args.lr, seed=args.seed,
                                  within_s=args.within, stuck_window_s=args.stuck_window,
                                  stalled=not args.approach_only, motion=args.motion, hidden=args.hidden)
        try:
            r = train.train_failure(args.data, args.out, args.tal, cfg, show_progress=not args.no_progress,
                                    overwrite=args.overwrite)
        except (train.TrainError, ValueError) as e:
            return c.fail(str(e), 1 if isinstance(e, train.NonFiniteLoss) else 2)
        print(f"checkpoint: {r['checkpoint']} ({r['steps']} steps)")
        for split in ("train", "test"):
            m = r["test"]["failure"][split]
            if m.get("examples"):   # AUC None: the split holds one class only
                auc = "-" if m["auc"] is None else f"{m['auc']:.3f}"
                print(f"{split} examples {m['examples']}, failures {m['failure_rate']:.1%}, AUC {auc}")
        return 0
    if args.train_command in train.BASELINES:
        bc_kw = {"bc_head": args.head, "bc_demos": args.demos} if args.train_command == "bc" else {}
        cfg = train.BaselineConfig(epochs=args.epochs, batch_size=args.batch, lr=args.lr, seed=args.seed, **bc_kw)
        try:
            r = train.train_baseline(args.train_command, args.data, args.out, cfg, show_progress=not args.no_progress,
                                     overwrite=args.overwrite)
        except (train.TrainError, ValueError) as e:
            return c.fail(str(e), 1 if isinstance(e, train.NonFiniteLoss) else 2)
        print(f"checkpoint: {r['checkpoint']} ({r['steps']} steps)")
        what = "command MAE" if args.train_command == "bc" else "one-step MAE"
        for d, v in r["test"]["mae"].items():
            print(f"test {what} {d:<8} {v:.5f}")
        return 0

    stage = args.train_command
    given = {k: v for k, v in (("epochs", args.epochs), ("lr", args.lr), ("seed", args.seed),
                               ("rollout_steps", getattr(args, "rollout_steps", None)),
                               ("approach_repeats", getattr(args, "approach_repeats", None)),
                               ("checkpoint_every", args.checkpoint_every),
                               ("maps_per_batch" if stage == "tal" else "batch_size", args.batch)) if v is not None}
    try:
        if args.resume:   # the run's settings, with what this call gives (train refuses a differing one)
            cfg = dataclasses.replace(train.recorded_config(args.out), max_steps=args.max_steps, **given)
        else:
            cfg = train.TrainConfig(stage=stage, max_steps=args.max_steps, **given)   # the rest: its defaults
        r = train.train(args.data, args.out, stage=stage, preset=getattr(args, "preset", None),
                        tal_run=getattr(args, "tal", None), cfg=cfg, resume=args.resume,
                        show_progress=not args.no_progress, devices=args.devices, init=getattr(args, "init", None),
                        overwrite=args.overwrite, map_branch=getattr(args, "map_branch", None),
                        prune=getattr(args, "prune", False))
    except (train.TrainError, ValueError) as e:
        return c.fail(str(e), 1 if isinstance(e, train.NonFiniteLoss) else 2)
    from taljax import distributed

    if not distributed.is_writer():   # process 0 reports, as it alone wrote
        return 0
    if r.get("already_complete"):
        print(f"{args.out}: already complete ({r['steps']} steps); nothing to do")
        return 0
    print(f"checkpoint: {r['checkpoint']} ({r['steps']} steps on {r['devices']} device(s))")
    t = r["test"]
    if "stage1" in t:
        print(f"test patch RMSE {t['stage1']['patch_rmse_m'] * 100:.2f} cm "
              f"(predicting the mean patch: {t['stage1']['mean_patch_rmse_m'] * 100:.2f} cm)")
    if "stage2" in t:
        for d, v in t["stage2"]["mae"].items():
            print(f"test one-step MAE {d:<6} {v:.5f}   constant velocity {t['stage2']['mae_constant_velocity'][d]:.5f}")
        r_ev = t["stage2"].get("rollout")
        if r_ev and r_ev["rollouts"]:
            print(f"test {r_ev['steps']}-step open-loop MAE after the last step: "
                  + ", ".join(f"{d} {v:.4f}" for d, v in r_ev["mae_last"].items()))
    return 0
