"""Building: inputs found and checked, bags aligned in a pool, split, statistics, written atomically."""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import json
import multiprocessing as mp
import os
import shutil
import signal
import tempfile
import threading

import numpy as np

from taljax import _fs, _interrupt, executor, geometry
from taljax._fs import publish, within
from taljax.bag import SIM_TOPICS, BagError, Topics
from taljax.bag.common import parent_problem
from taljax.bag.sources import find_bags, open_source
from taljax.dataset.align import BagPart, process_bag, redraw_patches
from taljax.dataset.config import FORMAT_VERSION, GUARD, SPLITS, DatasetConfig, DatasetError
from taljax.dataset.split import assign_split, split_warnings

# ---------------------------------------------------------------------------------------
# Statistics

def _stats(x: np.ndarray) -> dict[str, list[float]]:
    x = np.asarray(x, np.float64)
    return {"mean": x.mean(axis=0).tolist(), "std": np.maximum(x.std(axis=0), 1e-8).tolist(), "count": int(len(x))}


# ---------------------------------------------------------------------------------------
# Building

def _ignore_sigint() -> None:
    # Pool initializer: a terminal's Ctrl-C reaches the whole process group; only the
    # parent handles it (terminates the pool, removes the temporary directory). Started
    # with SIGINT blocked (executor.starting_children): ignoring it discards one that came
    # while this process bootstrapped, then it need not be blocked any more.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


def _work(args):
    path, topics, cfg, index, kind, digest = args
    try:
        return process_bag(path, topics, cfg, index, kind, digest)
    except (BagError, OSError) as e:
        return str(e)


def expand_inputs(inputs: list[str]) -> list[str]:
    """Bag files, ROS 2 bag folders and folders holding bags at any depth -> bag paths
    (:func:`taljax.bag.sources.find_bags`: sorted, a bag named twice listed once)."""
    if not inputs:
        raise DatasetError("no input bags")
    try:
        return find_bags(inputs, unique=False)
    except BagError as e:
        raise DatasetError(str(e)) from None


def is_dataset(path: str) -> bool:
    """Whether directory ``path`` holds a data set of this project (any format version)."""
    try:
        with open(os.path.join(path, "manifest.json")) as f:
            return json.load(f).get("format") == "taljax-dataset"
    except (OSError, ValueError, AttributeError):
        return False


def _check_out(out: str, paths: list[str], overwrite: bool) -> None:
    """Before any bag is read: ``out`` may receive the data set built from bag files ``paths``.

    Refused (:class:`DatasetError` naming it): an ``out`` that is or contains one of the
    bags (real paths, so links and ``..`` do not hide it; even with ``overwrite``); an
    existing ``out`` without ``overwrite``; with ``overwrite``, anything but a data set
    (a file, a link, a directory without a data-set manifest), so that nothing else is
    ever deleted.
    """
    for p in paths:
        if within(p, out):
            how = "is" if os.path.realpath(p) == os.path.realpath(out) else "contains"
            raise DatasetError(f"--out {out} {how} the input {p}; write the data set elsewhere")
    if not os.path.lexists(out):
        return
    if not overwrite:
        raise DatasetError(f"--out {out} already exists (use --overwrite to replace it)")
    if os.path.islink(out):
        raise DatasetError(f"--out {out} is a symbolic link; --overwrite replaces only a data set: "
                           f"give its real path")
    if not os.path.isdir(out):
        raise DatasetError(f"--out {out} is a file, not a data set; --overwrite replaces only a data set")
    if not is_dataset(out):
        raise DatasetError(f"--out {out} is not a taljax data set (no data-set manifest.json); "
                           f"--overwrite replaces only a data set")


def _unique_bags(paths: list[str]) -> tuple[list[tuple[str, str | None]], list[dict]]:
    """Drop repeated bags: ``(kept [(path, sha256)], duplicates [{path, same_as, reason}])``,
    ``reason`` "same file" or "same content" (sha256), ``same_as`` the kept bag's absolute path.

    A bag given twice (a directory and a file in it, two paths to one file, a link) or a
    copy with the same content would be read twice, and a copy's ticks could land on both
    sides of the split. The first of each is kept; each file is hashed once. The same
    recording in other bytes (a ROS 1 bag and its MCAP conversion) is found once read:
    :func:`_unique_recordings`.
    """
    kept, dups, by_real, by_digest = [], [], {}, {}
    for p in paths:
        rp = os.path.realpath(p)
        if rp in by_real:
            dups.append({"path": os.path.abspath(p), "same_as": by_real[rp], "reason": "same file"})
            continue
        try:
            digest = open_source(p).sha256()
        except (OSError, BagError):  # unreadable: reading it fails with the reason (or skips it, with skip_bad)
            kept.append((p, None))
            continue
        if digest in by_digest:
            dups.append({"path": os.path.abspath(p), "same_as": by_digest[digest], "reason": "same content"})
            by_real[rp] = by_digest[digest]
            continue
        by_real[rp] = by_digest[digest] = os.path.abspath(p)
        kept.append((p, digest))
    return kept, dups


def _unique_recordings(results: list[tuple[int, BagPart]], cfg: DatasetConfig) -> tuple[list[BagPart], list[dict]]:
    """Drop bags whose content repeats an earlier bag's (``info["content_sha256"]``: the
    decoded messages as the data set takes them; the same recording in another format or
    encoding, e.g. a ROS 1 bag and its ``bag convert``ed MCAP, whose bytes differ):
    ``(kept parts, duplicates [{path, same_as, reason "same recording"}])``. ``results``:
    ``(index, part)`` in input order. The bags after a dropped one have their patches drawn
    again for the index they would have had without it, so a duplicate changes nothing in
    the data set."""
    kept, dups, first = [], [], {}
    dropped = 0
    for index, part in results:
        d = part.info["content_sha256"]
        if d in first:
            dups.append({"path": part.info["path"], "same_as": first[d], "reason": "same recording"})
            dropped += 1
            continue
        first[d] = part.info["path"]
        if dropped:
            redraw_patches(part, cfg, index - dropped)
        kept.append(part)
    return kept, dups


@contextlib.contextmanager
def _signals_held():
    """Hold SIGINT / SIGTERM back over a few renames that belong together: yields the list of
    those that arrived; the first is delivered again (to the handler in force before) at the
    end. A signal the process ignores stays ignored. Only the main thread can change
    handlers: elsewhere this holds nothing."""
    got: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield got
        return
    previous = {s: signal.signal(s, lambda signum, _frame: got.append(signum))
                for s in (signal.SIGINT, signal.SIGTERM) if signal.getsignal(s) not in (signal.SIG_IGN, None)}
    try:
        yield got
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        for s in got[:1]:
            signal.raise_signal(s)


def _move_into_place(tmp: str, out: str) -> None:
    """Rename the finished directory ``tmp`` to ``out``, replacing the data set there if any.

    The old data set stays whole until the new one is renamed into place, and is put back
    if that rename fails or an interrupt (SIGINT, SIGTERM: held back meanwhile) arrives
    during the renames; an interrupt while the old one is then deleted ends the command
    with the new one complete. No ``.old-*`` directory is left either way.
    """
    _interrupt.check()  # an interrupt a callback swallowed earlier must not commit the build
    old = out + ".old-" + os.path.basename(tmp) if os.path.lexists(out) else None
    try:
        with _signals_held() as interrupted:
            if old is not None:
                os.replace(out, old)
            try:
                os.replace(tmp, out)
                if interrupted:  # undo: an interrupt before the commit keeps what was there
                    os.replace(out, tmp)
                    raise KeyboardInterrupt
            except BaseException:
                if old is not None:
                    os.replace(old, out)
                raise
            if old is not None:
                shutil.rmtree(old, ignore_errors=True)
    except OSError as e:
        kept = "the data set there before is unchanged" if old is not None else "nothing written"
        raise DatasetError(f"cannot move the data set into {out} ({e.strerror}); {kept}, no partial data set left") \
            from None


def build(inputs: list[str], out: str, topics: Topics = SIM_TOPICS, cfg: DatasetConfig = DatasetConfig(),
          jobs: int | None = None, skip_bad: bool = False, kind: str | None = None, overwrite: bool = False,
          show_progress: bool = True) -> dict:
    """Build a data set from bags into directory ``out``; returns the manifest.

    One build at a time writes ``out``: its lock (:func:`taljax._fs.exclusive`) is held from
    before ``out`` is checked until the data set is in place, and a second build of the same
    ``out`` is refused at once. ``out`` is checked before any bag is read (:func:`_check_out`:
    never one of the inputs or a folder holding one; with ``overwrite`` only a data set is
    replaced). The directory appears only when complete (built under a temporary name, then
    renamed); until then an old data set there is untouched, and an error (a full disk, a
    read-only or vanished folder: :class:`DatasetError`, one line) or interrupt leaves it as it
    was and no temporary directory behind. A bag given twice, a copy of one, or the same
    recording in another format is read once and listed in the manifest's ``duplicates``
    (:func:`_unique_bags`, :func:`_unique_recordings`). A bad bag stops the build with its
    reason, or with ``skip_bad`` is listed in the manifest's ``skipped`` and left out.
    """
    cfg.validate()
    all_paths = expand_inputs(inputs)
    out = os.path.abspath(out)
    existed = os.path.lexists(out)
    problem = None if existed else parent_problem(out, "--out")
    if problem:
        raise DatasetError(problem)
    try:
        with _fs.exclusive(out, "--out"):
            return _build(all_paths, out, topics, cfg, jobs, skip_bad, kind, overwrite, show_progress)
    except _fs.OutputBusy as e:
        raise DatasetError(str(e)) from None
    except OSError as e:     # the lock file or --out's missing parent folders
        raise DatasetError(_write_error(out, e, existed)) from None


def _write_error(out: str, e: OSError, existed: bool, tmp: str | None = None) -> str:
    """One line for a write the file system refused: where, why, and what was kept."""
    name = os.fspath(e.filename) if e.filename else None
    if name and tmp and within(name, tmp):
        name = os.path.relpath(name, tmp)      # a file of the data set being built
    elif name and os.path.basename(name).startswith("." + os.path.basename(out) + ".partial-"):
        name = os.path.dirname(name)           # its temporary folder, not made: where it would be
    where = f" ({name})" if name and os.path.abspath(name) != out else ""
    kept = "the data set there before is unchanged" if existed else "nothing written"
    return f"cannot write the data set {out}: {e.strerror or e}{where}; {kept}, no partial data set left"


def _build(all_paths, out, topics, cfg, jobs, skip_bad, kind, overwrite, show_progress) -> dict:
    from tqdm import tqdm

    _check_out(out, all_paths, overwrite)
    existed = os.path.lexists(out)
    parent = os.path.dirname(out)
    tmp = None
    try:
        try:
            os.makedirs(parent, exist_ok=True)
            # An interrupt between the folder's making and its name's binding would leave it behind.
            with _signals_held():
                tmp = tempfile.mkdtemp(prefix="." + os.path.basename(out) + ".partial-", dir=parent)
        except OSError as e:
            raise DatasetError(_write_error(out, e, existed)) from None
        bags, duplicates = _unique_bags(all_paths)
        results, skipped = [], []
        jobs = max(1, min(jobs or os.cpu_count() or 1, len(bags)))
        # The index (the seed of the bag's patch draw) counts unique bags: a duplicate
        # changes nothing in the data set.
        args = [(p, topics, cfg, i, kind, digest) for i, (p, digest) in enumerate(bags)]
        bar = tqdm(total=len(bags), unit="bag", desc="building data set", disable=not show_progress)
        if jobs == 1:
            parts_in = map(_work, args)
            pool = None
        else:
            try:
                with executor.starting_children():   # no worker prints a Ctrl-C's traceback
                    pool = mp.get_context("spawn").Pool(jobs, initializer=_ignore_sigint)
            except OSError as e:
                raise DatasetError(f"cannot start {jobs} worker processes ({e.strerror or e}); try --jobs 1") \
                    from None
            parts_in = pool.imap(_work, args)
        try:
            for i, ((p, _), r) in enumerate(zip(bags, parts_in)):
                bar.update()
                if isinstance(r, str):
                    if not skip_bad:
                        raise DatasetError(r)
                    skipped.append({"path": os.path.abspath(p), "reason": r})
                else:
                    results.append((i, r))
        finally:
            bar.close()
            if pool is not None:
                pool.terminate()
                pool.join()
        parts, same = _unique_recordings(results, cfg)
        duplicates = duplicates + same
        if not parts:
            raise DatasetError("no usable bags" + (f" ({len(skipped)} skipped)" if skipped else ""))
        try:
            manifest = _assemble(parts, skipped, tmp, topics, cfg, duplicates)
            publish(tmp, directory=True)
        except OSError as e:
            raise DatasetError(_write_error(out, e, existed, tmp)) from None
        _move_into_place(tmp, out)
        return manifest
    except BaseException:
        if tmp is not None:
            with _signals_held():   # the removal is not cut short by a signal meanwhile
                shutil.rmtree(tmp, ignore_errors=True)
        raise


def _assemble(parts: list[BagPart], skipped: list, d: str, topics: Topics, cfg: DatasetConfig,
              duplicates: list | tuple = ()) -> dict:
    """Concatenate the bags' arrays with global indices, split, compute stats, write ``d``."""
    T, M, P, tr, kinds = _concatenate(parts, cfg)
    stats = _statistics(T, M, P, tr, cfg)
    return _write(d, T, M, P, tr, kinds, stats, parts, skipped, topics, cfg, duplicates)


def _concatenate(parts: list[BagPart], cfg: DatasetConfig):
    """The bags' ticks, maps and patches with global indices, split; the transitions."""
    tick_off = map_off = seg_off = 0
    T = {k: [] for k in parts[0].ticks}
    M = {k: [] for k in parts[0].maps}
    P = {k: [] for k in parts[0].patches}
    tick_bag, tick_kind = [], []
    for b, part in enumerate(parts):
        n = len(part.ticks["time"])
        for k, v in part.ticks.items():
            T[k].append(v + map_off if k == "map" else v + seg_off if k == "segment" else v)
        for k, v in part.maps.items():
            M[k].append(v)
        for k, v in part.patches.items():
            P[k].append(v + map_off if k == "map" else v)
        tick_bag.append(np.full(n, b, np.int16))
        tick_kind.append(np.full(n, part.info["kind"]))
        tick_off += n
        map_off += len(part.maps["center"])
        seg_off += int(part.ticks["segment"].max()) + 1
    T = {k: np.concatenate(v) for k, v in T.items()}
    M = {k: np.concatenate(v) for k, v in M.items()}
    P = {k: np.concatenate(v) for k, v in P.items()}
    T["bag"] = np.concatenate(tick_bag)
    kinds = np.concatenate(tick_kind)
    T["split"], T["block"] = assign_split(T["segment"], kinds, T["map"], cfg)

    # Transitions: x_t at tick i, x_t+1 at tick i + 1, both in one block.
    blk = T["block"]
    i = np.nonzero((blk[:-1] >= 0) & (blk[:-1] == blk[1:]))[0]
    has_prev = (i > 0) & (blk[np.maximum(i - 1, 0)] == blk[i])
    tr = {"tick": i.astype(np.int32), "split": T["split"][i], "has_prev": has_prev}
    # Maps and their patches take the split of the ticks that use them.
    map_split = np.full(len(M["center"]), GUARD, np.int8)
    for s in (0, 1):
        map_split[np.unique(T["map"][T["split"] == s])] = s
    M["split"] = map_split
    P["split"] = map_split[P["map"]]
    return T, M, P, tr, kinds


def _statistics(T, M, P, tr, cfg: DatasetConfig) -> dict:
    """Normalisation statistics from the train split."""
    map_split = M["split"]
    train = tr["split"] == 0
    ti = tr["tick"][train]
    delta = geometry.heading_delta(T["pose"][ti], T["pose"][ti + 1])
    tp = tr["tick"][train & tr["has_prev"]]
    prev = geometry.heading_delta(T["pose"][tp - 1], T["pose"][tp])
    train_maps = np.nonzero(map_split == 0)[0]
    rng = np.random.default_rng(cfg.seed)
    sample_ticks = rng.choice(np.nonzero(T["split"] == 0)[0], min(2000, int((T["split"] == 0).sum())), replace=False)
    rel = (M["heights"][T["map"][sample_ticks]] - T["pose"][sample_ticks, 2][:, None, None])[
        M["known"][T["map"][sample_ticks]]]
    pt = P["split"] == 0
    change = delta.copy()  # roll and pitch as changes, not absolute values
    change[:, 3:5] = geometry.wrap_angle(T["pose"][ti + 1, 3:5] - T["pose"][ti, 3:5])
    stats = {"delta": _stats(delta), "change": _stats(change), "state": _stats(prev),
             "control": _stats(T["control"][ti]),
             "pose_map": _stats(T["pose_map"][ti]), "map_height_rel_robot": _stats(rel.reshape(-1, 1)),
             "map_height": _stats(M["heights"][train_maps][M["known"][train_maps]].reshape(-1, 1)),
             "patch": _stats(P["patch"][pt].reshape(-1, 1)) if pt.any() else None,
             "note": ("delta/state: [dx, dy (heading frame), dz, roll, pitch, dyaw] per transition "
                      "(geometry.heading_delta); change: the same with roll and pitch as changes; "
                      "from the train split only")}
    return stats


@contextlib.contextmanager
def _writing(path: str):
    """Writes to ``path`` in the block: their OSError names ``path`` (a write's names no file;
    numpy's own error of a short write carries no errno either: a full disk is then said so)."""
    try:
        yield
    except OSError as e:
        if e.errno is None:
            code = errno.ENOSPC if _no_space(os.path.dirname(path)) else errno.EIO
            raise OSError(code, os.strerror(code), path) from None
        if e.filename is None:
            raise OSError(e.errno, e.strerror, path) from None
        raise


# A short write with less than this left free on the disk: the disk is full (a file system
# hands out whole blocks and may keep some back, so "full" is not always exactly 0 bytes).
FULL_DISK_BYTES = 1 << 20


def _no_space(d: str) -> bool:
    try:
        st = os.statvfs(d)
    except OSError:
        return False
    return st.f_bavail * st.f_frsize < FULL_DISK_BYTES


def _write(d, T, M, P, tr, kinds, stats, parts, skipped, topics, cfg, duplicates) -> dict:
    """Every array as ``.npy``, ``stats.json`` and ``manifest.json`` into ``d``; the manifest."""
    map_split = M["split"]
    arrays = {**{f"tick_{k}": v for k, v in T.items()}, **{f"trans_{k}": v for k, v in tr.items()},
              **{f"map_{k}": v for k, v in M.items()}, **{f"patch_{k}": v for k, v in P.items()}}
    arrays["map_known"] = arrays["map_known"].astype(np.uint8)
    for name, a in arrays.items():
        with _writing(os.path.join(d, name + ".npy")):
            np.save(os.path.join(d, name + ".npy"), np.ascontiguousarray(a))
    kinds_list = sorted(set(kinds.tolist()))
    split_counts = {}
    for name, s in SPLITS.items():
        split_counts[name] = {"transitions": int((tr["split"] == s).sum()), "ticks": int((T["split"] == s).sum()),
                              "maps": int((map_split == s).sum()), "patches": int((P["split"] == s).sum()),
                              "by_kind": {k: int(((tr["split"] == s) & (kinds[tr["tick"]] == k)).sum())
                                          for k in kinds_list}}
    manifest = {"format": "taljax-dataset", "format_version": FORMAT_VERSION, "config": dataclasses.asdict(cfg),
                "topics": dataclasses.asdict(topics), "sources": [p.info for p in parts], "skipped": skipped,
                "duplicates": list(duplicates), "kinds": kinds_list,
                "map_geometry": {"cells": cfg.map_cells, "length": cfg.map_length,
                                 "resolution": cfg.map_resolution, "frame": "map centre, axes of odom"},
                "patch_geometry": {"shape": list(cfg.patch_geometry.shape), "footprint": list(cfg.footprint)},
                "split": split_counts,
                "arrays": {name: {"shape": list(a.shape), "dtype": str(a.dtype)} for name, a in arrays.items()}}
    manifest["warnings"] = split_warnings(split_counts, kinds_list, cfg)
    for name, obj in (("stats.json", stats), ("manifest.json", manifest)):
        with _writing(os.path.join(d, name)), open(os.path.join(d, name), "w") as f:
            json.dump(obj, f, indent=1)
    return manifest


# ---------------------------------------------------------------------------------------
# Loading
