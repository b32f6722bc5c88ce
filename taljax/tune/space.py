"""The search space of ``taljax tune``: :class:`Param` (one dimension: a field of
:class:`taljax.mppi.MPPIConfig` or one of a pair's values, its range, scale and kind),
the default :data:`SPACE`, a space from JSON (:func:`load_space`), its checks
(:func:`check_space`), and a candidate's config (:func:`apply`). No JAX: the CLI checks a
space before any work."""

from __future__ import annotations

import dataclasses
import json
import math
import re
from typing import TYPE_CHECKING, Any, Sequence

from taljax import _fs

if TYPE_CHECKING:
    from taljax.mppi.config import MPPIConfig


def config_dict(config: MPPIConfig) -> dict:
    # Imported when used: taljax.mppi loads JAX (3 s), which a unit of the synthetic
    # objective, in a freshly spawned process, does not need.
    from taljax.mppi.config import config_dict

    return config_dict(config)


KINDS = ("float", "int", "odd")
# Not weights of the planner but facts: the models' tick, the map's size, the robot's
# wheel contacts. A search would fit them to the validation layouts, not find them.
FIXED = {"dt": "the models' tick (0.1 s)", "map_length": "the robot-centric map's size",
         "wheelbase": "the robot's geometry", "track": "the robot's geometry"}
_PAIRS = ("noise_sigma", "u_min", "u_max")
_INT_FIELDS = ("samples", "horizon", "iterations", "smoothing")


class TuneError(ValueError):
    """Bad tuning input (space, seeds, budget, planner, output), with the reason."""


@dataclasses.dataclass(frozen=True)
class Param:
    """One dimension of the search: an :class:`MPPIConfig` field, or one of a pair's two
    values as ``FIELD[0]`` / ``FIELD[1]`` (throttle, steering: ``u_min[0]`` is the
    throttle floor), searched in ``[low, high]``, on a log scale where ``log``; ``kind``
    ``"int"`` for an integer field, ``"odd"`` for odd integers only (smoothing widths)."""

    name: str
    low: float
    high: float
    log: bool = False
    kind: str = "float"

    @property
    def field(self) -> tuple[str, int | None]:
        m = re.fullmatch(r"([a-z_]+)(?:\[([01])\])?", self.name)
        if m is None:
            raise TuneError(f"search space: {self.name!r} is not a field name (FIELD, or FIELD[0] / FIELD[1] for "
                            f"one of a pair)")
        return m.group(1), None if m.group(2) is None else int(m.group(2))


# The default search space. Ranges hold NAV_MPPI's values well inside, span what the
# hand tuning tried (docs/results.md, taljax.planners.NAV_MPPI's notes) and a factor of
# a few beyond; weights on a log scale (what matters is their ratios), thresholds in
# their units (rad, m) on a linear one.
SPACE: tuple[Param, ...] = (
    Param("goal_weight", 1.0, 40.0, log=True),
    Param("terminal_weight", 1.0, 40.0, log=True),
    Param("roll_weight", 2.0, 200.0, log=True),
    Param("pitch_weight", 1.0, 100.0, log=True),
    Param("tilt_threshold", 0.0, 0.2),                 # rad
    Param("obstacle_weight", 2.0, 200.0, log=True),
    Param("obstacle_rise", 0.05, 0.2),                 # m
    Param("belly_weight", 1.0, 100.0, log=True),
    Param("belly_clearance", 0.02, 0.08),              # m
    Param("u_min[0]", 0.2, 0.6),                       # throttle floor
    Param("temperature", 0.02, 1.0, log=True),
    Param("noise_sigma[0]", 0.05, 0.5, log=True),      # throttle
    Param("noise_sigma[1]", 0.1, 1.0, log=True),       # steering
    Param("smoothing", 1, 9, kind="odd"),
)


def check_space(space: Sequence[Param], base: MPPIConfig) -> None:
    """Raise :class:`TuneError` (one line) for an empty space, a repeated or unknown name,
    a field that is not a number or is a fact (:data:`FIXED`), a kind that does not fit
    the field, an empty or inverted range, a log range reaching 0, or ends that make an
    invalid config (a negative weight, a throttle floor above its ceiling)."""
    from taljax.mppi.config import MPPIConfig

    if not space:
        raise TuneError("search space: empty (name at least one field)")
    names = {f.name: f for f in dataclasses.fields(MPPIConfig)}
    seen = set()
    for p in space:
        field, index = p.field
        if p.name in seen:
            raise TuneError(f"search space: {p.name} appears twice")
        seen.add(p.name)
        if field not in names:
            raise TuneError(f"search space: unknown field {field!r} (an MPPIConfig field, e.g. goal_weight, "
                            f"u_min[0])")
        if field in FIXED:
            raise TuneError(f"search space: {field} is {FIXED[field]}, not a weight to tune")
        value = getattr(base, field)
        if field in _PAIRS and index is None:
            raise TuneError(f"search space: {field} is a pair (throttle, steering): name {field}[0] or {field}[1]")
        if field not in _PAIRS and index is not None:
            raise TuneError(f"search space: {field} is one number, not a pair: name it {field}")
        if field not in _PAIRS and not (isinstance(value, (int, float)) and not isinstance(value, bool)):
            raise TuneError(f"search space: {field} is not a number ({type(value).__name__}), nothing to search")
        if p.kind not in KINDS:
            raise TuneError(f"search space: {p.name}: kind {p.kind!r}, not one of {', '.join(KINDS)}")
        if (field in _INT_FIELDS) != (p.kind != "float"):
            want = "'int' or 'odd'" if field in _INT_FIELDS else "'float'"
            raise TuneError(f"search space: {p.name} is {'an integer' if field in _INT_FIELDS else 'a real'} field: "
                            f"kind {want}, not {p.kind!r}")
        lo, hi = p.low, p.high
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in (lo, hi)):
            raise TuneError(f"search space: {p.name}: low and high must be finite numbers, got {lo!r}, {hi!r}")
        if not lo < hi:
            raise TuneError(f"search space: {p.name}: {'empty' if lo == hi else 'inverted'} range [{lo:g}, {hi:g}] "
                            f"(low must be below high)")
        if p.log and lo <= 0:
            raise TuneError(f"search space: {p.name}: a log range must start above 0, got low {lo:g}")
        if p.kind != "float" and not (float(lo).is_integer() and float(hi).is_integer()):
            raise TuneError(f"search space: {p.name}: an integer range needs integer ends, got [{lo:g}, {hi:g}]")
        if p.kind == "odd" and not (int(lo) % 2 and int(hi) % 2):
            raise TuneError(f"search space: {p.name}: an odd range needs odd ends, got [{lo:g}, {hi:g}]")
    for end in ("low", "high"):
        try:
            apply(base, {p.name: getattr(p, end) for p in space}, space).validate()
        except ValueError as e:
            raise TuneError(f"search space: every {end} end together is no valid config: {e}") from None


def load_space(path: str) -> tuple[Param, ...]:
    """A search space from JSON: ``{"NAME": {"low": L, "high": H, "log": false, "kind":
    "float"}, ...}`` or ``{"NAME": [L, H], ...}`` (linear, the field's kind). It replaces
    :data:`SPACE` (fields it leaves out keep the base config's values). Raises
    :class:`TuneError` in one line; :func:`check_space` checks the values."""
    raw = _fs.read_json(path, f"--space {path}: cannot read it", f"--space {path}: not JSON", TuneError)
    if not isinstance(raw, dict):
        raise TuneError(f"--space {path}: a JSON object of NAME: [low, high] or NAME: {{low, high, log, kind}}")
    space = []
    for name, v in raw.items():
        field = name.split("[")[0]
        kind = ("odd" if field == "smoothing" else "int") if field in _INT_FIELDS else "float"
        if isinstance(v, list) and len(v) == 2:
            space.append(Param(name, v[0], v[1], kind=kind))
        elif isinstance(v, dict) and {"low", "high"} <= set(v) and set(v) <= {"low", "high", "log", "kind"}:
            if not isinstance(v.get("log", False), bool):
                raise TuneError(f"--space {path}: {name}: log must be true or false")
            space.append(Param(name, v["low"], v["high"], v.get("log", False), v.get("kind", kind)))
        else:
            raise TuneError(f"--space {path}: {name}: give [low, high] or {{\"low\", \"high\"[, \"log\", \"kind\"]}}, "
                            f"got {json.dumps(v)}")
    return tuple(space)


def apply(base: MPPIConfig, params: dict[str, float], space: Sequence[Param]) -> MPPIConfig:
    """``base`` with the space's values ``params`` (name -> value) in place."""
    kinds = {p.name: p.kind for p in space}
    fields: dict[str, Any] = {}
    for name, v in params.items():
        field, index = Param(name, 0, 1).field
        v = int(round(v)) if kinds.get(name, "float") != "float" else float(v)
        if index is None:
            fields[field] = v
        else:
            pair = list(fields.get(field, getattr(base, field)))
            pair[index] = v
            fields[field] = tuple(pair)
    return dataclasses.replace(base, **fields)


def base_params(base: MPPIConfig, space: Sequence[Param]) -> dict[str, float] | None:
    """The base config's values of the space's fields, or None if one lies outside its range."""
    out = {}
    for p in space:
        field, index = p.field
        v = getattr(base, field)
        v = v[index] if index is not None else v
        if not p.low <= v <= p.high or (p.kind == "odd" and int(v) % 2 == 0):
            return None
        out[p.name] = v
    return out


def _unit(p: Param, v: float) -> float:
    """``v`` in ``p``'s range as a fraction of it, on the scale the search uses."""
    if p.log:
        return (math.log(v) - math.log(p.low)) / (math.log(p.high) - math.log(p.low))
    return (v - p.low) / (p.high - p.low)
