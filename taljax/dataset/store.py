"""Loading a built data set: arrays memory-mapped, train / test views, batches."""

from __future__ import annotations

import json
import os
import re
from typing import Iterator

import numpy as np

from taljax._fs import within
from taljax.dataset.config import FORMAT_VERSION, GUARD, SPLITS, DatasetConfig, DatasetError


# ---------------------------------------------------------------------------------------
# Loading

# The arrays of a data set, by group (every array of a group has one row per tick,
# transition, map or patch), as the builder writes them.
GROUPS = {"tick": ("time", "pose", "quat", "twist", "control", "map", "segment", "pose_map", "bag", "split", "block"),
          "trans": ("tick", "split", "has_prev"),
          "map": ("heights", "known", "center", "time", "split"),
          "patch": ("pose", "map", "patch", "known", "from_path", "split")}
ARRAYS = tuple(f"{g}_{k}" for g, names in GROUPS.items() for k in names)
# Index arrays: (what they index, how many of it may be indexed less than its count). A
# transition at tick i goes to tick i + 1, so the last tick starts none.
INDEX_RANGES = {"trans_tick": ("tick", 1), "tick_map": ("map", 0), "patch_map": ("map", 0), "tick_bag": ("sources", 0)}
_COUNTED = {"tick": "ticks", "map": "maps", "sources": "source bag(s)"}
# Split labels: GUARD (-1), train (0), test (1).
SPLIT_ARRAYS = ("tick_split", "trans_split", "map_split", "patch_split")
_NAME = re.compile(r"[a-z][a-z0-9_]*\Z")


def _array_file(path: str, name) -> str:
    """The ``.npy`` file of array ``name``: a plain name, and a file inside the data set
    (a manifest naming ``../x`` or a link out of the data set is refused, not followed)."""
    if not isinstance(name, str) or not _NAME.match(name):
        raise DatasetError(f"{path}: manifest.json names an array {name!r}, not a file of the data set; "
                           f"the data set is damaged or tampered with")
    file = os.path.join(path, name + ".npy")
    if os.path.lexists(file) and not within(file, path):
        raise DatasetError(f"{file} leads outside the data set (to {os.path.realpath(file)}); "
                           f"the data set is damaged or tampered with")
    return file


def _check_arrays(path: str, a: dict[str, np.ndarray], n_sources: int) -> None:
    """One length per group; every index within what it indexes; split labels known."""
    n = {}
    for g, names in GROUPS.items():
        lengths = {k: len(a[f"{g}_{k}"]) if a[f"{g}_{k}"].ndim else None for k in names}
        first = lengths[names[0]]
        odd = next((k for k in names if lengths[k] != first), None)
        if odd is not None:
            raise DatasetError(f"{os.path.join(path, f'{g}_{odd}.npy')}: {lengths[odd]} rows, {g}_{names[0]}.npy "
                               f"has {first}; the data set is damaged")
        n[g] = first
    n["sources"] = n_sources
    for name, (target, spare) in INDEX_RANGES.items():
        _check_range(path, name, a[name], 0, n[target] - spare, f"the data set has {n[target]} {_COUNTED[target]}")
    for name in SPLIT_ARRAYS:
        _check_range(path, name, a[name], GUARD, 2, "labels -1 guard, 0 train, 1 test")


def _check_range(path: str, name: str, x: np.ndarray, lo: int, hi: int, what: str) -> None:
    """``x`` (an integer array) within ``[lo, hi)``, by its min and max."""
    file = os.path.join(path, name + ".npy")
    if x.dtype.kind not in "iu":
        raise DatasetError(f"{file}: dtype {x.dtype}, not an integer index; the data set is damaged")
    if x.size == 0:
        return
    x_min, x_max = int(x.min()), int(x.max())
    bad = x_min if x_min < lo else x_max if x_max >= hi else None
    if bad is not None:
        raise DatasetError(f"{file} holds {bad}, outside [{lo}, {hi}) ({what}); the data set is damaged: "
                           f"rebuild it")


class Dataset:
    """A built data set, arrays memory-mapped. ``ds.train`` / ``ds.test`` are views."""

    def __init__(self, path: str, arrays: dict[str, np.ndarray], manifest: dict, stats: dict):
        self.path = path
        self.arrays = arrays
        self.manifest = manifest
        self.stats = stats

    @classmethod
    def load(cls, path: str | os.PathLike, mmap: bool = True) -> "Dataset":
        """The data set at ``path``, its arrays memory-mapped (or read, ``mmap=False``).

        Checked before anything uses it (:class:`DatasetError`, one line naming the file):
        the manifest's format, that every array it lists is a file of the data set (a plain
        name, not a link out of it: never read outside), of the listed shape and dtype, the
        arrays of each group (ticks, transitions, maps, patches) of one length, and every
        index array within what it indexes (:data:`INDEX_RANGES`: min / max, cheap on the
        memory maps), so that a damaged or tampered data set is refused here, not halfway
        through training (an index past the end) or silently (negative ones wrap)."""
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
        if not isinstance(manifest, dict) or manifest.get("format") != "taljax-dataset" \
                or manifest.get("format_version") != FORMAT_VERSION:
            version = manifest.get("format_version") if isinstance(manifest, dict) else None
            raise DatasetError(f"{path}: data set format {version}, this taljax reads {FORMAT_VERSION}")
        specs = manifest.get("arrays")
        if not isinstance(specs, dict) or not isinstance(manifest.get("sources"), list):
            raise DatasetError(f"{path}: manifest.json lists no arrays or sources; the data set is damaged")
        missing = sorted(set(ARRAYS) - set(specs))
        if missing:
            raise DatasetError(f"{path}: manifest.json lists no array {missing[0]}; the data set is damaged")
        arrays = {}
        for name, spec in specs.items():
            file = _array_file(path, name)
            try:
                a = np.load(file, mmap_mode="r" if mmap else None)
            except (OSError, ValueError) as e:
                raise DatasetError(f"{path}: array {name} missing or unreadable ({e})") from None
            shape, dtype = (spec.get("shape"), spec.get("dtype")) if isinstance(spec, dict) else (None, None)
            if list(a.shape) != shape:
                raise DatasetError(f"{path}: array {name} has shape {list(a.shape)}, manifest says {shape}")
            if str(a.dtype) != dtype:
                raise DatasetError(f"{file}: dtype {a.dtype}, manifest.json says {dtype}; the data set is damaged")
            arrays[name] = a
        _check_arrays(path, arrays, len(manifest["sources"]))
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
    """Summary of a built data set (its manifest plus split sizes), after every check of
    :meth:`Dataset.load`."""
    return Dataset.load(path).manifest
