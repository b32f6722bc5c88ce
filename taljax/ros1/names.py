"""ROS 1 names and command-line arguments, checked as rospy will read them, without ROS.

A node's topics, remappings (``name:=value``), special keys (``__ns:=``, ``__name:=``) and
private parameters (``_param:=value``, YAML as rospy parses it) are checked here before any
node starts: a name that is not a legal ROS graph resource name
(http://wiki.ros.org/Names), an argument rospy would skip or refuse, a parameter of the
wrong type, or two of a node's topics that are one (a command published onto the
odometry it reads) are one line naming the argument, instead of a node that warns and
runs on the wrong topics.

Resolution follows rospy (``rospy.names.resolve_name``): the node's namespace is
``__ns:=`` or ``ROS_NAMESPACE`` (default ``/``), its name that plus ``__name:=`` or its
own; ``/a`` is global, ``~a`` is ``NODE/a``, ``a`` is ``NAMESPACE/a``; then a remapping
whose source resolves to the same name replaces it with its (resolved) target.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import shlex
from typing import Any, Callable, Mapping

NAMES_URL = "http://wiki.ros.org/Names"
REMAP = ":="
# rospy's special keys (__name:=, __ns:= change the node's name; the rest its connection and log).
SPECIAL_KEYS = ("name", "ns", "log", "ip", "hostname", "master")
_NAME_CHARS = re.compile(r"[A-Za-z0-9_/]*")
_BASE_NAME = re.compile(r"[A-Za-z][A-Za-z0-9_]*")


class ArgumentError(ValueError):
    """A ROS argument or parameter the node cannot run with (one line, naming it)."""


def shown(arg: str) -> str:
    """An argument as it would be typed in a shell (quoted if it must be)."""
    return shlex.quote(arg)


def name_problem(name: Any) -> str | None:
    """Why ``name`` is not a legal ROS 1 graph resource name for a topic (None: it is):
    a letter, ``/`` or ``~`` first, then letters, digits, ``_`` and ``/``; no empty
    segment (``//``, a trailing ``/``); ``~`` only first and not alone."""
    if not isinstance(name, str):
        return f"not a name but {type(name).__name__} {name!r}"
    if not name:
        return "empty"
    if not (name[0].isascii() and name[0].isalpha()) and name[0] not in "/~":
        return f"starts with {name[0]!r}, not a letter, / or ~"
    rest = name[1:]
    bad = next((c for c in rest if not _NAME_CHARS.fullmatch(c)), None)
    if bad is not None:
        return f"{bad!r} is not allowed (after the first character: letters, digits, _ and / only)"
    if name in ("/", "~"):
        return "names a namespace, not a topic"
    if name.startswith("~/"):
        return "~ must be followed by a name, not /"
    if "//" in name:
        return "has an empty segment (//)"
    if name.endswith("/"):
        return "ends with /"
    return None


def check_name(name: Any, what: str) -> str:
    why = name_problem(name)
    if why is not None:
        raise ArgumentError(f"{what}: not a legal ROS topic name: {why} (see {NAMES_URL})")
    return name


def _global_namespace(ns: str, what: str) -> str:
    """``ns`` as rospy's ``make_global_ns``: ``/a/b/`` (``a/b``, ``/a/b`` or ``/a/b/`` given)."""
    if ns in ("", "/"):
        return "/"
    ns = ns[:-1] if ns.endswith("/") else ns
    if name_problem(ns) is not None or ns.startswith("~"):
        raise ArgumentError(f"{what}: not a legal ROS namespace ({name_problem(ns) or 'a private ~name'}; "
                            f"see {NAMES_URL})")
    return ("" if ns.startswith("/") else "/") + ns + "/"


@dataclasses.dataclass(frozen=True)
class Arguments:
    """A node's command-line ROS arguments, parsed as rospy parses them."""

    node: str                                    # the node's global name, /ns/name
    remaps: dict[str, tuple[str, str]]           # resolved source -> (resolved target, the argument)
    params: dict[str, tuple[Any, str]]           # private parameter (no ~) -> (YAML value, the argument)

    @property
    def namespace(self) -> str:
        return self.node.rsplit("/", 1)[0] + "/"

    def resolve(self, name: str) -> str:
        """``name``'s global form in this node, before remapping (rospy's rules)."""
        if name.startswith("/"):
            return name
        if name.startswith("~"):
            return f"{self.node}/{name[1:]}"
        return self.namespace + name

    def remapped(self, name: str) -> tuple[str, str | None]:
        """``name`` resolved and remapped -> (global name, the remapping argument or None)."""
        r = self.resolve(name)
        if r in self.remaps:
            return self.remaps[r]
        return r, None


def parse(args, node_name: str, params: Mapping[str, Callable[[Any], Any]],
          env: Mapping[str, str] | None = None) -> Arguments:
    """Check and parse a node's ROS arguments (``name:=value`` each; others are not
    rospy's and are ignored, as rospy does). ``params``: the private parameters the node
    reads, each with a check that returns the value as used or raises ``ValueError`` with
    what it must be. Raises :class:`ArgumentError` naming the argument."""
    import yaml

    env = os.environ if env is None else env
    special: dict[str, tuple[str, str]] = {}
    names: list[tuple[str, str, str]] = []
    values: dict[str, tuple[Any, str]] = {}
    for arg in args:
        if REMAP not in arg:
            continue
        src, _, dst = arg.partition(REMAP)
        src, dst = src.strip(), dst.strip()
        if REMAP in dst:
            raise ArgumentError(f"{shown(arg)}: more than one {REMAP} (rospy would skip it)")
        if not src or not dst:
            raise ArgumentError(f"{shown(arg)}: a name and a value are needed, name{REMAP}value (rospy would skip it)")
        if src.startswith("__"):
            key = src[2:]
            if key not in SPECIAL_KEYS:
                raise ArgumentError(f"{shown(arg)}: no special key __{key} (rospy's: "
                                    + ", ".join("__" + k for k in SPECIAL_KEYS) + ")")
            special[key] = (dst, shown(arg))
        elif src.startswith("_"):
            param = src[1:]
            if param not in params:
                known = ", ".join("~" + p for p in params)
                raise ArgumentError(f"{shown(arg)}: ~{param} is not a parameter of this node"
                                    + (f" (it reads {known})" if known else " (it reads none)"))
            try:
                value = yaml.safe_load(dst)
            except yaml.YAMLError as e:
                first = " ".join(str(e).split())[:120]
                raise ArgumentError(f"{shown(arg)}: not a YAML value, as rospy reads parameters ({first})") from None
            try:
                values[param] = (params[param](value), shown(arg))
            except ValueError as e:
                raise ArgumentError(f"{shown(arg)}: ~{param} {e}") from None
        else:
            for n in (src, dst):
                why = name_problem(n)
                if why is not None:
                    raise ArgumentError(f"{shown(arg)}: {n!r} is not a legal ROS name: {why} (see {NAMES_URL})")
            names.append((src, dst, shown(arg)))
    if "ns" in special:
        ns = _global_namespace(special["ns"][0], special["ns"][1])
    else:
        ns = _global_namespace(env.get("ROS_NAMESPACE", "/"), f"ROS_NAMESPACE={env.get('ROS_NAMESPACE')}")
    base = node_name
    if "name" in special:
        base, what = special["name"]
        if not _BASE_NAME.fullmatch(base):
            raise ArgumentError(f"{what}: not a legal ROS node name (a letter, then letters, digits and _; "
                                f"see {NAMES_URL})")
    plain = Arguments(ns + base, {}, values)
    remaps = {plain.resolve(src): (plain.resolve(dst), arg) for src, dst, arg in names}
    return Arguments(plain.node, remaps, values)


# -- the checks a node's parameters get (the reason completes "~param ...") -----------------

def topic_param(value: Any) -> str:
    why = name_problem(value)
    if why is not None:
        raise ValueError(f"must be a legal ROS topic name, got {value!r}: {why} (see {NAMES_URL})")
    return value


def rate_param(low: float, high: float) -> Callable[[Any], float]:
    def check(value: Any) -> float:
        try:
            if isinstance(value, bool):
                raise ValueError
            x = float(value)
        except (TypeError, ValueError):
            raise ValueError(f"must be a number (Hz), got {value!r}") from None
        if not (math.isfinite(x) and low < x <= high):
            raise ValueError(f"must be a number in ({low:g}, {high:g}] Hz, got {value!r}")
        return x
    return check


def xy_param(value: Any) -> tuple[float, float]:
    ok = isinstance(value, (list, tuple)) and len(value) == 2 and not any(isinstance(v, bool) for v in value)
    try:
        xy = tuple(float(v) for v in value) if ok else None
    except (TypeError, ValueError):
        xy = None
    if xy is None or not all(math.isfinite(v) for v in xy):
        raise ValueError(f"must be [x, y] (finite metres), got {value!r}")
    return xy


@dataclasses.dataclass(frozen=True)
class Topic:
    """One of a node's topics: its role, message type, the name given and where it came from."""

    role: str          # "command", "odometry", ...
    type: str          # "geometry_msgs/Twist"
    name: str
    source: str        # "--cmd-topic /odom", "_cmd_topic:=/odom", "the default /cmd_vel", ...


def check_topics(topics: list[Topic], resolve: Callable[[str], tuple[str, str | None]]) -> dict[str, str]:
    """Each topic's name legal, and no two the same topic once resolved (each role has
    its own message type: one topic for two would mix them, e.g. a command published
    onto the odometry the node reads). ``resolve``: name -> (global name, the remapping
    that made it, or None). Returns role -> global name; raises :class:`ArgumentError`."""
    seen: dict[str, tuple[Topic, str | None]] = {}
    out = {}
    for t in topics:
        check_name(t.name, t.source)
        g, remap = resolve(t.name)
        if g in seen:
            (u, remap_u) = seen[g]

            def told(x, r):
                return x.source + (f" (remapped by {r})" if r else "")

            raise ArgumentError(f"{told(u, remap_u)} and {told(t, remap)} are the same topic, {g}: the {u.role} "
                                f"({u.type}) and the {t.role} ({t.type}) need a topic each")
        seen[g] = (t, remap)
        out[t.role] = g
    return out
