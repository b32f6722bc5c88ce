"""Versioned checkpoints: variables + frozen config + normalisation + provenance, one file.

A checkpoint is one msgpack file (flax serialisation) holding::

    {"format": "taljax-checkpoint", "format_version": 1, "model": "tal" | "wmvct" | "explicit" | ...,
     "config": {...the model's config...}, "variables": {params, batch_stats, norm},
     "meta": "<JSON: stage, data provenance, metrics>", "train_state": {...} (optional)}

Writes are atomic (temporary name, then rename). Loading checks the format, version,
model kind and (TAL) preset, and that every array has the shape the config implies and
only finite values.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import json
import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from taljax._fs import atomic_file
from taljax import models
from taljax.models import tal

FORMAT = "taljax-checkpoint"
FORMAT_VERSION = 1
DEFAULT_NAME = "tal_fast.msgpack"
# The shipped checkpoints, by name (files in taljax/checkpoints/, each with a JSON of the
# commands that made it and its test metrics).
SHIPPED = {"tal_fast": "tal_fast.msgpack", "wmvct": "wmvct.msgpack", "explicit": "explicit.msgpack",
           "bc": "bc.msgpack"}


class CheckpointError(ValueError):
    """A checkpoint that cannot be used here, with the reason."""


@dataclasses.dataclass
class Checkpoint:
    config: Any                      # TALConfig, WMVCTConfig or ExplicitConfig
    variables: dict[str, Any]        # jax arrays, on the default device
    meta: dict[str, Any]
    train_state: dict[str, Any] | None = None

    @property
    def model(self):
        """The model object (:func:`taljax.models.from_config`)."""
        return models.from_config(self.config)

    @property
    def kind(self) -> str:
        return self.model.name


def _np(tree):
    return jax.tree_util.tree_map(lambda x: np.asarray(x), tree)


def save(path: str | os.PathLike, config, variables: dict, meta: dict,
         train_state: dict | None = None) -> None:
    """Write a checkpoint atomically (the model kind follows from ``config``)."""
    path = os.fspath(path)
    blob = {"format": FORMAT, "format_version": FORMAT_VERSION, "model": models.from_config(config).name,
            "config": json.dumps(dataclasses.asdict(config)), "variables": _np(variables),
            "meta": json.dumps(meta)}
    if train_state is not None:
        blob["train_state"] = _np(train_state)
    data = serialization.msgpack_serialize(blob)
    with atomic_file(path) as f:
        f.write(data)


def _config_from(cls, d: dict):
    fields = {f.name for f in dataclasses.fields(cls)}
    d = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items() if k in fields}
    return cls(**d)


def _read(path: str | os.PathLike) -> tuple[str, dict]:
    """``(file path, raw blob)`` of a checkpoint file or a run directory's checkpoint, its
    format and version checked."""
    path = os.fspath(path)
    if os.path.isdir(path):
        path = os.path.join(path, "checkpoint.msgpack")
    try:
        with open(path, "rb") as f:
            blob = serialization.msgpack_restore(f.read())
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no such checkpoint") from None
    except Exception as e:
        raise CheckpointError(f"{path}: not a taljax checkpoint ({type(e).__name__})") from None
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a taljax checkpoint")
    if blob.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"{path}: checkpoint format version {blob.get('format_version')}, "
                              f"this taljax reads {FORMAT_VERSION}")
    return path, blob


def read_meta(path: str | os.PathLike) -> dict[str, Any]:
    """A checkpoint's metadata (stage, steps, provenance, train_config, ...) without building
    and checking its variables (:func:`load` does): enough to describe or compare a run."""
    path, blob = _read(path)
    try:
        meta = json.loads(blob["meta"])
    except (KeyError, TypeError, ValueError):
        raise CheckpointError(f"{path}: not a taljax checkpoint (no metadata)") from None
    if not isinstance(meta, dict):
        raise CheckpointError(f"{path}: not a taljax checkpoint (no metadata)")
    return meta


def load(path: str | os.PathLike, preset: str | None = None, model: str | None = None) -> Checkpoint:
    """Read and validate a checkpoint; ``model`` (kind) and ``preset`` (TAL), if given, must match.

    ``path`` is a checkpoint file or a training run's directory (its ``checkpoint.msgpack``).
    The variables come back as float32 jax arrays on the default device, ready to pass to
    jitted functions (:func:`taljax.mppi.plan`) call after call.
    """
    path, blob = _read(path)
    kind = blob.get("model")
    spec = models.REGISTRY.get(kind) if isinstance(kind, str) else None
    if spec is None:
        raise CheckpointError(f"{path}: unknown model kind {kind!r}")
    if model is not None and kind != model:
        raise CheckpointError(f"{path}: a {kind!r} checkpoint, expected {model!r}")
    if preset is not None and kind != "tal":
        raise CheckpointError(f"{path}: a {kind!r} checkpoint, expected 'tal' (preset {preset!r})")
    try:
        config = _config_from(spec.config, json.loads(blob["config"]))
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: bad model config ({e})") from None
    if preset is not None and config.preset != preset:
        raise CheckpointError(f"{path}: a checkpoint of preset {config.preset!r}, expected {preset!r}")
    try:
        config.validate()
    except ValueError as e:
        raise CheckpointError(f"{path}: {e}") from None
    # Every array must have the shape this config implies.
    expected = jax.eval_shape(models.from_config(config).init, jax.random.PRNGKey(0))
    got = blob["variables"]
    exp_flat = {jax.tree_util.keystr(k): v.shape for k, v in jax.tree_util.tree_leaves_with_path(expected)}
    got_flat = {jax.tree_util.keystr(k): np.shape(v) for k, v in jax.tree_util.tree_leaves_with_path(got)}
    if exp_flat.keys() != got_flat.keys():
        missing = sorted(set(exp_flat) - set(got_flat))[:3]
        raise CheckpointError(f"{path}: variables do not match {_what(config)} (missing {missing})")
    bad = [k for k in exp_flat if tuple(exp_flat[k]) != tuple(got_flat[k])]
    if bad:
        raise CheckpointError(f"{path}: variable {bad[0]} has shape {got_flat[bad[0]]}, "
                              f"{_what(config)} needs {exp_flat[bad[0]]}")
    _check_finite(path, got)
    # On the device once, here: numpy arrays would be copied to it again on every call of a
    # jitted function (0.7-1.3 ms of a 6-15 ms plan on a 2-core CPU).
    variables = jax.tree_util.tree_map(lambda x: jnp.asarray(np.asarray(x, np.float32)), got)
    return Checkpoint(config, variables, json.loads(blob["meta"]), blob.get("train_state"))


def _check_finite(path: str, variables) -> None:
    """Raise :class:`CheckpointError` naming the first variable (in tree order) that holds
    a NaN or infinite value, with how many it holds and how many variables do: such a
    model returns NaN for every input (a planner then has no finite sample), and nothing
    downstream can tell a diverged training run from a bad map."""
    bad = []
    for k, v in jax.tree_util.tree_leaves_with_path(variables):
        a = np.asarray(v)
        if np.issubdtype(a.dtype, np.number):
            n = int(np.size(a) - np.count_nonzero(np.isfinite(a)))
            if n:
                bad.append((jax.tree_util.keystr(k), n, a.size))
    if bad:
        name, n, size = bad[0]
        more = f" (and {len(bad) - 1} more variables)" if len(bad) > 1 else ""
        values = "value" if n == 1 else "values"
        raise CheckpointError(f"{path}: variable {name} has {n} non-finite {values} of {size}{more}: a diverged "
                              f"or corrupted model")


def _what(config) -> str:
    return f"preset {config.preset!r}" if isinstance(config, tal.TALConfig) else f"the {models.from_config(config).name} model"


def _checkpoint_path(path: str | os.PathLike) -> str:
    """``path`` as :func:`load` reads it: a run directory's ``checkpoint.msgpack``."""
    path = os.fspath(path)
    return os.path.join(path, "checkpoint.msgpack") if os.path.isdir(path) else path


def _same_file(a: str, b: str) -> bool:
    """Whether paths ``a`` and ``b`` name one file: the same inode where both exist (hard
    links too), else the same path once symlinks are resolved."""
    if os.path.exists(a) and os.path.exists(b):
        return os.path.samefile(a, b)
    return os.path.realpath(a) == os.path.realpath(b)


def export(src: str | os.PathLike, dst: str | os.PathLike) -> Checkpoint:
    """Copy a run's checkpoint without its resume state (optimiser moments): the file to ship.
    A ``dst`` that is the source's file (itself, through a symlink or a hard link, or the
    run directory ``src`` names) is refused: writing it would drop the run's resume state."""
    if _same_file(_checkpoint_path(src), _checkpoint_path(dst)):
        raise CheckpointError(f"{os.fspath(dst)} is the input checkpoint {_checkpoint_path(src)}: export to "
                              f"another file")
    c = load(src)
    save(dst, c.config, c.variables, c.meta)
    return load(dst)


def check_dataset(config, manifest: dict) -> None:
    """Raise if a data set's map or patch geometry does not match the model's."""
    g = manifest["map_geometry"]
    p = tuple(manifest["patch_geometry"]["shape"])
    if g["cells"] != config.map_cells or abs(g["length"] - config.map_length) > 1e-9:
        raise CheckpointError(f"data set maps are {g['cells']} cells over {g['length']} m; the model expects "
                              f"{config.map_cells} cells over {config.map_length} m")
    if p != tuple(config.patch_shape):
        raise CheckpointError(f"data set patches are {p}; the model decodes {tuple(config.patch_shape)}")


def default_path(name: str = "tal_fast") -> str:
    """A checkpoint shipped inside the package (default: the pretrained TAL ``fast``)."""
    if name not in SHIPPED:
        raise CheckpointError(f"no shipped checkpoint {name!r}; shipped: {', '.join(SHIPPED)}")
    return str(importlib.resources.files("taljax") / "checkpoints" / SHIPPED[name])


def load_default() -> Checkpoint:
    return load(default_path(), preset="fast")
