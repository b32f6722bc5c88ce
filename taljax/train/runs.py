"""Where a run is written: one rule for every training command, and what a resume checks.

A run directory holds a run's files only: ``checkpoint.msgpack``, ``metrics.json`` and
their temporary ``.<name>.*.partial`` files (:func:`taljax._fs.atomic_file`). Training
never replaces a run unless asked (``overwrite``), never replaces anything but a run,
and never writes where its own inputs are.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
from typing import Any

from taljax import _fs
from taljax import checkpoint as ckpt
from taljax._fs import atomic_file, within
from taljax.train.config import RESUME_MAY_CHANGE, TrainConfig, TrainError, config_of

CHECKPOINT = "checkpoint.msgpack"
METRICS = "metrics.json"
RUN_FILES = (CHECKPOINT, METRICS)


def _is_run_file(name: str) -> bool:
    return name in RUN_FILES or any(name.startswith(f".{f}.") and name.endswith(".partial") for f in RUN_FILES)


def real(path: str) -> str:
    return os.path.realpath(os.fspath(path))


def checkpoint_file(run: str) -> str:
    """The checkpoint a run argument names: a run directory's ``checkpoint.msgpack``, or the file."""
    return os.path.join(run, CHECKPOINT) if os.path.isdir(run) else run


def _run_summary(out: str) -> str:
    """"checkpoint.msgpack, 120 steps": which run files ``out`` holds and how far the run got."""
    held = [f for f in RUN_FILES if os.path.lexists(os.path.join(out, f))]
    steps = None
    try:
        steps = ckpt.read_meta(os.path.join(out, CHECKPOINT)).get("steps")
    except ckpt.CheckpointError:
        try:
            with open(os.path.join(out, METRICS)) as f:
                steps = json.load(f).get("steps")
        except (OSError, ValueError, AttributeError):
            pass
    return ", ".join(held) + (f", {steps} steps" if isinstance(steps, int) else "")


def check_output(out: str, inputs: tuple[tuple[str, str, str], ...] = (), data: str | None = None,
                 resume: bool = False, overwrite: bool = False, resumable: bool = True) -> None:
    """Refuse (:class:`TrainError`) an output directory that training must not write; writes nothing.

    ``inputs``: the runs a call starts from, ``(flag, path, noun)`` (a run directory or a
    checkpoint file, e.g. ``("--tal", "runs/tal1", "stage-1 run")``); ``data``: its data
    set. Refused, in this order and even with ``overwrite``: ``out`` that is such a run's
    directory or contains its checkpoint, or is or contains the data set; ``out`` that
    exists and is not a directory, or cannot be made (a file above it). Then, with
    ``resume``: ``out`` without a checkpoint; without: ``out`` that holds a run (a
    checkpoint or metrics), unless ``overwrite``; with ``overwrite``: ``out`` that holds
    anything but a run's files (only a run is replaced, so no ``--out ~ --overwrite`` can
    destroy anything). ``resumable``: whether the command can resume (the remedy named).
    """
    for flag, path, noun in inputs:
        if path is None:
            continue
        ck = checkpoint_file(path)
        if os.path.isdir(path) and real(path) == real(out):
            raise TrainError(f"--out {out} is the {noun} {flag} {path}; {_elsewhere(flag)}")
        if os.path.lexists(ck) and within(ck, out):
            how = "is" if real(ck) == real(out) else "contains"
            raise TrainError(f"--out {out} {how} the {noun} {flag} {path}; {_elsewhere(flag)}")
    if data is not None and os.path.exists(data) and not os.path.isdir(data):
        raise TrainError(f"--data {data} is a file, not a data set directory (taljax dataset build)")
    if data is not None and os.path.lexists(data) and within(data, out):
        how = "is" if real(data) == real(out) else "contains"
        raise TrainError(f"--out {out} {how} the data set --data {data}; write the run elsewhere")
    if os.path.lexists(out) and not os.path.isdir(out):
        raise TrainError(f"--out {out} exists and is not a directory")
    up = os.path.dirname(os.path.abspath(out))
    while not os.path.lexists(up):
        up = os.path.dirname(up)
    if not os.path.isdir(up):                        # fail now, not when the first checkpoint is due
        raise TrainError(f"cannot create --out {out}: {up} is not a directory")
    if resume:
        if not os.path.isfile(os.path.join(out, CHECKPOINT)):
            raise TrainError(f"--resume: no checkpoint in {out}")
        return
    if not os.path.isdir(out):
        return
    if any(os.path.lexists(os.path.join(out, f)) for f in RUN_FILES) and not overwrite:
        remedy = "use --resume to continue it or --overwrite to replace it" if resumable else \
            "use --overwrite to replace it"
        raise TrainError(f"{out} already holds a run ({_run_summary(out)}); {remedy}")
    if overwrite:
        others = sorted(n for n in os.listdir(out) if not _is_run_file(n))
        if others:
            listed = ", ".join(others[:3]) + (f" and {len(others) - 3} more" if len(others) > 3 else "")
            raise TrainError(f"--overwrite: {out} holds other files than a run's ({listed}); "
                             f"only a run directory is replaced")


@contextlib.contextmanager
def writing(out: str):
    """Training into ``out``: this process alone writes it (:func:`taljax._fs.exclusive`; a
    second training into the same ``out`` is refused with ``OutputBusy``, naming the
    holder), and a call that fails or is interrupted before its first checkpoint leaves no
    empty run folder of its own making. Over several processes only the writer (process
    0) takes the lock: the others write nothing."""
    from taljax import distributed

    if not distributed.is_writer():
        yield
        return
    existed = os.path.lexists(out)
    with _fs.exclusive(out, "--out"):
        try:
            yield
        except BaseException:
            if not existed and os.path.isdir(out) and not os.path.islink(out):
                for name in os.listdir(out):   # a killed writer's temporary files only
                    if _is_run_file(name) and name.endswith(".partial"):
                        with contextlib.suppress(OSError):
                            os.unlink(os.path.join(out, name))
                with contextlib.suppress(OSError):
                    os.rmdir(out)              # only if empty: a checkpoint written is kept
            raise


def _elsewhere(flag: str) -> str:
    return "write stage 2 elsewhere" if flag == "--tal" else "write the new run elsewhere"


def make_out(out: str) -> None:
    try:
        os.makedirs(out, exist_ok=True)
    except OSError as e:
        raise TrainError(f"cannot create --out {out}: {e.strerror or e}") from None


def file_id(path: str) -> tuple[int, int] | None:
    """``(device, inode)`` of a file, or None: a checkpoint renamed into place has a new one."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return None
    return st.st_dev, st.st_ino


def clear_stale(out: str) -> None:
    """Remove what is left of the run ``out`` held before this call's first checkpoint: its
    metrics (they describe other weights now) and temporary files of a killed writer."""
    for name in os.listdir(out):
        if name == METRICS or (_is_run_file(name) and name.endswith(".partial")):
            try:
                os.unlink(os.path.join(out, name))
            except FileNotFoundError:
                pass


def write_metrics(out: str, result: dict) -> None:
    with atomic_file(os.path.join(out, METRICS), "w") as f:
        json.dump(result, f, indent=1)


def recorded_config(out: str, cls=TrainConfig):
    """The settings (a ``cls``: :class:`TrainConfig` or :class:`BaselineConfig`) the run in
    ``out`` was trained with (its checkpoint's ``train_config``).

    For a resume that names only what it changes (where to stop, how often to save):
    ``dataclasses.replace(recorded_config(out), max_steps=...)``; a resume with other
    settings is refused by :func:`taljax.train.train`.
    """
    path = os.path.join(out, CHECKPOINT)
    if not os.path.isfile(path):
        raise TrainError(f"--resume: no checkpoint in {out}")
    try:
        saved = ckpt.read_meta(path).get("train_config")
    except ckpt.CheckpointError as e:
        raise TrainError(str(e)) from None
    if not isinstance(saved, dict):
        raise TrainError(f"{path}: not a resumable checkpoint (no training settings)")
    return config_of(cls, saved)


def short(key: str, v) -> str:
    if key.endswith("sources") and isinstance(v, list):  # sha256 digests: their first 8 hex digits
        return "[" + ", ".join(str(h)[:8] for h in v[:3]) + (f", +{len(v) - 3}" if len(v) > 3 else "") + "]"
    return repr(v) if isinstance(v, str) and key in ("stage", "kd_loss", "preset") else str(v)


def resume_differences(meta: dict, cfg: TrainConfig, provenance: dict, preset: str | None = None,
                       run_preset: str | None = None, tal_run: str | None = None) -> list[tuple[str, Any, Any]]:
    """``[(setting, recorded, asked)]`` where a resume asks other than the run had (its
    checkpoint's ``meta``, and ``run_preset`` its model's preset): every field of ``cfg``
    but :data:`RESUME_MAY_CHANGE`, the data (path, sources' sha256, split sizes),
    ``preset`` (stage 1) and the stage-1 checkpoint ``tal_run``, where given and recorded."""
    rec = config_of(type(cfg), meta.get("train_config") or {})
    diff = [(f.name, getattr(rec, f.name), getattr(cfg, f.name)) for f in dataclasses.fields(cfg)
            if f.name not in RESUME_MAY_CHANGE and getattr(rec, f.name) != getattr(cfg, f.name)]
    if preset is not None and run_preset is not None and preset != run_preset:
        diff.append(("preset", run_preset, preset))
    if tal_run is not None and meta.get("tal_run") is not None and \
            real(meta["tal_run"]) != real(checkpoint_file(tal_run)):
        diff.append(("tal", meta["tal_run"], real(checkpoint_file(tal_run))))
    rec_p = meta.get("provenance") or {}
    for k, v in provenance.items():
        if k not in rec_p:
            continue
        same = real(rec_p[k]) == real(v) if k == "data" else rec_p[k] == v
        if not same:
            diff.append(("data" if k == "data" else f"data {k}", rec_p[k], v))
    return diff


def stored_result(out: str, ck_path: str, meta: dict, key: str, preset: str, n_dev: int) -> dict:
    """The metrics of the finished run in ``out``: its ``metrics.json`` (left as it is), or,
    where that is missing or from another step (an interrupt between the last checkpoint and
    the metrics), the same rebuilt from the checkpoint and written."""
    try:
        with open(os.path.join(out, METRICS)) as f:
            r = json.load(f)
    except (OSError, ValueError):
        r = None
    if not isinstance(r, dict) or r.get("steps") != meta.get("steps"):
        r = {"checkpoint": ck_path, "stage": meta["stage"], "preset": preset, "steps": meta["steps"],
             "devices": meta.get("devices", n_dev), "test": result_test(key, meta[key]) if key in meta else {},
             "history": meta.get("history", [])}
        write_metrics(out, r)
    return {**r, "already_complete": True}



def result_test(key: str, ev: dict) -> dict:
    """A result's ``"test"`` entry: a TAL stage's metrics under their key (``stage1`` /
    ``stage2``), a baseline's (key ``"test"``) as they are."""
    return ev if key == "test" else {key: ev}
