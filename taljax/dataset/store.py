"""Loading a built data set: arrays memory-mapped, train / test views, batches."""

from __future__ import annotations

import json
import os
from typing import Iterator

import numpy as np

from taljax.dataset.config import FORMAT_VERSION, SPLITS, DatasetConfig, DatasetError


# ---------------------------------------------------------------------------------------
# Loading

class Dataset:
    """A built data set, arrays memory-mapped. ``ds.train`` / ``ds.test`` are views."""

    def __init__(self, path: str, arrays: dict[str, np.ndarray], manifest: dict, stats: dict):
        self.path = path
        self.arrays = arrays
        self.manifest = manifest
        self.stats = stats

    @classmethod
    def load(cls, path: str | os.PathLike, mmap: bool = True) -> "Dataset":
        path = os.fspath(path)
        try:
            with open(os.path.join(path, "manifest.json")) as f:
                manifest = json.load(f)
            with open(os.path.join(path, "stats.json")) as f:
                stats = json.load(f)
        except FileNotFoundError:
            raise DatasetError(f"{path}: not a taljax data set (no manifest.json / stats.json)") from None
        except ValueError as e:
            raise DatasetError(f"{path}: unreadable manifest ({e})") from None
        if manifest.get("format") != "taljax-dataset" or manifest.get("format_version") != FORMAT_VERSION:
            raise DatasetError(f"{path}: data set format {manifest.get('format_version')}, "
                               f"this taljax reads {FORMAT_VERSION}")
        arrays = {}
        for name, spec in manifest["arrays"].items():
            try:
                a = np.load(os.path.join(path, name + ".npy"), mmap_mode="r" if mmap else None)
            except (OSError, ValueError) as e:
                raise DatasetError(f"{path}: array {name} missing or unreadable ({e})") from None
            if list(a.shape) != spec["shape"]:
                raise DatasetError(f"{path}: array {name} has shape {list(a.shape)}, manifest says {spec['shape']}")
            arrays[name] = a
        return cls(path, arrays, manifest, stats)

    @property
    def config(self) -> DatasetConfig:
        c = dict(self.manifest["config"])
        c["footprint"] = tuple(c["footprint"])
        return DatasetConfig(**c)

    def view(self, split: str, kind: str | None = None) -> "DatasetView":
        if split not in SPLITS and split != "all":
            raise DatasetError(f"split must be one of train, test, all; got {split!r}")
        return DatasetView(self, split, kind)

    @property
    def train(self) -> "DatasetView":
        return self.view("train")

    @property
    def test(self) -> "DatasetView":
        return self.view("test")

    def tick_kind(self) -> np.ndarray:
        kinds = np.array([s["kind"] for s in self.manifest["sources"]])
        return kinds[np.asarray(self.arrays["tick_bag"])]

    def maps_at(self, idx) -> np.ndarray:
        """Heights ``[len(idx), n, n]`` (float32, metres) of maps ``idx``, in that order
        (read from the memory map in sorted order, which is much faster)."""
        idx = np.asarray(idx)
        h = np.asarray(self.arrays["map_heights"][np.sort(idx)], np.float32)
        return h[np.argsort(np.argsort(idx))]

    def previous_pose(self, ticks) -> np.ndarray:
        """Poses ``[len(ticks), 6]`` one tick before each of ``ticks``; a tick that starts a
        segment (no transition into it) is its own previous pose."""
        a = self.arrays
        if not hasattr(self, "_has_prev"):
            self._has_prev = np.zeros(len(a["tick_pose"]), bool)
            self._has_prev[np.asarray(a["trans_tick"])] = np.asarray(a["trans_has_prev"])
        ticks = np.asarray(ticks)
        pose = np.asarray(a["tick_pose"][ticks])
        return np.where(self._has_prev[ticks][:, None], np.asarray(a["tick_pose"][np.maximum(ticks - 1, 0)]), pose)

    def sequence_arrays(self, starts, horizon: int) -> dict[str, np.ndarray]:
        """``horizon`` steps from each tick of ``starts`` (:meth:`DatasetView.sequence_starts`):
        ``poses [S, horizon + 1, 6]`` (the start and after each step), ``pose_prev [S, 6]``
        (:meth:`previous_pose`), ``controls [S, horizon, 2]``, ``map_index [S]`` (the start's map)."""
        a = self.arrays
        starts = np.asarray(starts)
        n = len(starts)
        steps = starts[:, None] + np.arange(horizon + 1)[None, :]
        return {"poses": np.asarray(a["tick_pose"][steps.reshape(-1)]).reshape(n, horizon + 1, 6),
                "pose_prev": self.previous_pose(starts),
                "controls": np.asarray(a["tick_control"][steps[:, :-1].reshape(-1)]).reshape(n, horizon, 2),
                "map_index": np.asarray(a["tick_map"][starts])}


def pad_rows(x: np.ndarray, n: int) -> np.ndarray:
    """``x`` with its last row repeated up to ``n`` rows (fixed batch shapes for ``jit``)."""
    return np.concatenate([x, np.repeat(x[-1:], n - len(x), axis=0)]) if len(x) < n else x


class DatasetView:
    """One split (``train``, ``test`` or ``all``), optionally one terrain kind."""

    def __init__(self, ds: Dataset, split: str, kind: str | None):
        self.ds, self.split, self.kind = ds, split, kind
        a = ds.arrays
        tr_split = np.asarray(a["trans_split"])
        sel = tr_split >= 0 if split == "all" else tr_split == SPLITS[split]
        p_sel = np.asarray(a["patch_split"]) >= 0 if split == "all" else np.asarray(a["patch_split"]) == SPLITS[split]
        if kind is not None:
            tk = ds.tick_kind()
            sel &= tk[np.asarray(a["trans_tick"])] == kind
            map_kind = np.full(len(a["map_center"]), "", dtype=tk.dtype)
            map_kind[np.asarray(a["tick_map"])] = tk
            p_sel &= map_kind[np.asarray(a["patch_map"])] == kind
        self.transitions = np.nonzero(sel)[0]
        self.patches = np.nonzero(p_sel)[0]

    def __len__(self) -> int:
        return len(self.transitions)

    def transition_arrays(self, idx: np.ndarray) -> dict[str, np.ndarray]:
        """Transition fields for transition indices ``idx`` (into this data set's arrays)."""
        a = self.ds.arrays
        i = np.asarray(a["trans_tick"])[idx]
        has_prev = np.asarray(a["trans_has_prev"])[idx]
        pose = np.asarray(a["tick_pose"][i])
        prev = np.where(has_prev[:, None], np.asarray(a["tick_pose"][np.maximum(i - 1, 0)]), pose)
        return {"pose_prev": prev, "pose": pose, "pose_next": np.asarray(a["tick_pose"][i + 1]),
                "control": np.asarray(a["tick_control"][i]), "map_index": np.asarray(a["tick_map"][i]),
                "pose_map": np.asarray(a["tick_pose_map"][i]), "has_prev": has_prev, "tick": i}

    def transition_chunks(self, size: int) -> Iterator[tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]]:
        """Every transition in order, ``size`` at a time: ``(fields, heights [n, cells, cells],
        map centres [n, 2])`` (the fields as :meth:`transition_arrays`; the last chunk may be short)."""
        a = self.ds.arrays
        for k in range(0, len(self), size):
            t = self.transition_arrays(self.transitions[k:k + size])
            mi = t["map_index"]
            yield t, self.ds.maps_at(mi), np.asarray(a["map_center"][mi], np.float32)

    def patch_arrays(self, idx: np.ndarray) -> dict[str, np.ndarray]:
        a = self.ds.arrays
        return {"map_index": np.asarray(a["patch_map"][idx]), "pose": np.asarray(a["patch_pose"][idx]),
                "patch": np.asarray(a["patch_patch"][idx]), "known": np.asarray(a["patch_known"][idx])}

    @staticmethod
    def _batches(n: int, batch_size: int, seed: int, epochs: int) -> Iterator[np.ndarray]:
        if batch_size < 1:
            raise DatasetError(f"batch size must be >= 1, got {batch_size}")
        rng = np.random.default_rng(seed)
        for _ in range(epochs):
            perm = rng.permutation(n)
            for b in range(n // batch_size):  # drop the remainder: fixed shapes for jit
                yield np.sort(perm[b * batch_size:(b + 1) * batch_size])

    def transition_batches(self, batch_size: int, seed: int = 0, epochs: int = 1) -> Iterator[dict[str, np.ndarray]]:
        """Shuffled (seeded) fixed-size batches of transitions; the remainder is dropped."""
        for b in self._batches(len(self.transitions), batch_size, seed, epochs):
            yield self.transition_arrays(self.transitions[b])

    def patch_batches(self, batch_size: int, seed: int = 0, epochs: int = 1) -> Iterator[dict[str, np.ndarray]]:
        """Shuffled (seeded) fixed-size batches of (map index, query pose, patch)."""
        for b in self._batches(len(self.patches), batch_size, seed, epochs):
            yield self.patch_arrays(self.patches[b])

    def sequence_starts(self, horizon: int) -> np.ndarray:
        """Ticks i from which ``horizon`` consecutive transitions stay in one block of this view."""
        a = self.ds.arrays
        blk = np.asarray(a["tick_block"])
        ticks = np.asarray(a["trans_tick"])[self.transitions]
        ok = ticks + horizon < len(blk)
        ticks = ticks[ok]
        return ticks[blk[ticks + horizon] == blk[ticks]]


def info(path: str) -> dict:
    """Summary of a built data set (its manifest plus split sizes)."""
    return Dataset.load(path).manifest
