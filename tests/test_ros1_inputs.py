"""The ROS 1 nodes' arguments, checked before any node starts (no ROS master, no rospy
needed): topic names by ROS's naming rules, no two of a node's topics the same once
resolved as rospy resolves them (a command published onto the odometry it reads), and
private parameters (``_param:=value``) of the right type, each refused in one line that
names the argument, with exit 2. Where ROS 1 is installed, the resolution is compared
with rospy's own (rosgraph) in a child process."""

import json
import subprocess
import sys

import pytest

from taljax.ros1 import drive, names

import test_ros1   # noqa: E402  (its ROS probe and environment: the same skip rules)

ODOM_CMD = "the odometry (nav_msgs/Odometry) and the command (geometry_msgs/Twist) need a topic each"
RULES = "(see http://wiki.ros.org/Names)"

REFUSED = [
    (["drive", "--cmd-topic", "/odom", "--odom-topic", "/odom"],
     f"--odom-topic /odom and --cmd-topic /odom are the same topic, /odom: {ODOM_CMD}"),
    # Relative and global in the root namespace: one topic.
    (["drive", "--topics", "sim", "--cmd-topic", "odom"],
     f"the sim robot's odometry topic /odom and --cmd-topic odom are the same topic, /odom: {ODOM_CMD}"),
    (["drive", "--topics", "sim", "--goal-topic", "/elevation_map"],
     "the sim robot's map topic /elevation_map and --goal-topic /elevation_map are the same topic, /elevation_map: "
     "the elevation map (grid_map_msgs/GridMap) and the goal (geometry_msgs/PoseStamped) need a topic each"),
    (["drive", "--odom-topic", "bad topic name!"],
     f"--odom-topic 'bad topic name!': not a legal ROS topic name: ' ' is not allowed (after the first character: "
     f"letters, digits, _ and / only) {RULES}"),
    (["drive", "--map-topic", "/map//raw"], f"--map-topic /map//raw: not a legal ROS topic name: has an empty segment "
                                            f"(//) {RULES}"),
    (["drive", "--cmd-topic", "/cmd_vel/"], f"--cmd-topic /cmd_vel/: not a legal ROS topic name: ends with / {RULES}"),
    (["drive", "--cmd-topic", "2cmd"], f"--cmd-topic 2cmd: not a legal ROS topic name: starts with '2', not a "
                                       f"letter, / or ~ {RULES}"),
    (["drive", "_rate:=abc"], "_rate:=abc: ~rate must be a number (Hz), got 'abc'"),
    (["drive", "_rate:=0"], "_rate:=0: ~rate must be a number in (0, 1000] Hz, got 0"),
    (["drive", "_rate:=true"], "_rate:=true: ~rate must be a number (Hz), got True"),
    (["drive", "_goal:=[1.0, .nan]"], "'_goal:=[1.0, .nan]': ~goal must be [x, y] (finite metres), got [1.0, nan]"),
    (["drive", "_goal:=3"], "_goal:=3: ~goal must be [x, y] (finite metres), got 3"),
    (["drive", "_cmd_topic:=12"], f"_cmd_topic:=12: ~cmd_topic must be a legal ROS topic name, got 12: not a name "
                                  f"but int 12 {RULES}"),
    (["drive", "_rat:=5"], "_rat:=5: ~rat is not a parameter of this node (it reads ~odom_topic, ~map_topic, "
                           "~cmd_topic, ~goal_topic, ~goal, ~rate)"),
    (["drive", "--topics", "sim", "_cmd_topic:=/odom"],
     f"the sim robot's odometry topic /odom and _cmd_topic:=/odom are the same topic, /odom: {ODOM_CMD}"),
    # A remapping that folds two topics into one, relative source and target.
    (["drive", "--topics", "sim", "cmd_vel:=odom"],
     f"the sim robot's odometry topic /odom and the default command topic /cmd_vel (remapped by cmd_vel:=odom) are "
     f"the same topic, /odom: {ODOM_CMD}"),
    (["drive", "--publish-plan", "~plan:=/cmd_vel"],
     "the default command topic /cmd_vel and --publish-plan's ~plan (remapped by '~plan:=/cmd_vel') are the same "
     "topic, /cmd_vel: the command (geometry_msgs/Twist) and the plan (nav_msgs/Path) need a topic each"),
    (["drive", "odom:=a b"], f"'odom:=a b': 'a b' is not a legal ROS name: ' ' is not allowed (after the first "
                             f"character: letters, digits, _ and / only) {RULES}"),
    (["drive", "odom:="], "odom:=: a name and a value are needed, name:=value (rospy would skip it)"),
    (["drive", "a:=b:=c"], "a:=b:=c: more than one := (rospy would skip it)"),
    (["drive", "__nss:=/r"], "__nss:=/r: no special key __nss (rospy's: __name, __ns, __log, __ip, __hostname, "
                             "__master)"),
    (["drive", "__name:=my-node"], "__name:=my-node: not a legal ROS node name (a letter, then letters, digits and "
                                   "_; see http://wiki.ros.org/Names)"),
    (["sim", "/cmd_vel:=/odom"],
     f"the sim robot's odometry topic /odom and the sim robot's command topic /cmd_vel (remapped by /cmd_vel:=/odom) "
     f"are the same topic, /odom: {ODOM_CMD}"),
    (["sim", "_rate:=5"], "_rate:=5: ~rate is not a parameter of this node (it reads none)"),
]

ACCEPTED = [
    ["drive"],
    ["drive", "--topics", "sim", "_goal:=[3.0, 0.0]", "_rate:=20"],
    # In a namespace a relative name is the namespace's: /robot/odom is not /odom.
    ["drive", "--topics", "sim", "--cmd-topic", "odom", "__ns:=/robot"],
    ["drive", "--topics", "sim", "--cmd-topic", "~cmd_vel", "--publish-plan"],
    ["drive", "/cmd_vel:=/robot/cmd_vel", "__name:=planner", "__log:=/tmp/x.log"],
    ["sim", "/cmd_vel:=/planner/cmd_vel"],
]


@pytest.fixture
def no_node(monkeypatch):
    """Whatever would start a node (the master check first) fails the test."""
    from taljax.cli import ros1 as cli_ros1

    calls = []
    monkeypatch.setattr(cli_ros1, "_master_missing", lambda wait_s: calls.append(wait_s) or "no master here (the test's)")
    monkeypatch.delenv("ROS_NAMESPACE", raising=False)
    return calls


@pytest.mark.parametrize("argv, message", REFUSED, ids=[" ".join(a) for a, _ in REFUSED])
def test_bad_ros_arguments_are_one_line_before_any_node_starts(capsys, no_node, argv, message):
    from taljax.cli import main

    assert main(["ros1", *argv]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [f"taljax: error: {message}"]
    assert no_node == [], "the master was looked for before the arguments were checked"


@pytest.mark.parametrize("argv", ACCEPTED, ids=[" ".join(a) for a in ACCEPTED])
def test_good_ros_arguments_go_on_to_the_master(capsys, no_node, argv):
    from taljax.cli import main

    assert main(["ros1", *argv]) == 1
    assert capsys.readouterr().err.strip().splitlines() == ["taljax: error: no master here (the test's)"]


def test_settings_take_the_command_line_then_parameters_then_the_server_then_defaults():
    cfg = drive.DriveConfig(topics="sim", map_topic="/grid")
    s = drive.settings(cfg, ["_map_topic:=/ignored", "_odom_topic:=/state", "_rate:=20"],
                       server={"odom_topic": "/server_odom", "cmd_topic": "/robot/cmd", "goal": [1, 2], "rate": 5},
                       env={})
    assert (s["elevation_map"], s["odometry"], s["command"], s["goal"]) == ("/grid", "/state", "/robot/cmd",
                                                                         drive.GOAL_TOPIC)
    assert s["rate_hz"] == 20.0 and s["goal_xy"] == (1.0, 2.0) and s["node"] == "/taljax_drive"
    with pytest.raises(names.ArgumentError, match=r"^~rate on the parameter server \(/ns/taljax_drive/rate\) must be "
                                                  r"a number \(Hz\), got 'fast'$"):
        drive.settings(cfg, [], server={"rate": "fast"}, env={"ROS_NAMESPACE": "ns"})
    with pytest.raises(names.ArgumentError, match=r"^the sim robot's odometry topic /odom and ~cmd_topic \(the "
                                                  r"parameter server's 'odom'\) are the same topic, /odom: "):
        drive.settings(cfg, [], server={"cmd_topic": "odom"}, env={})


# Resolution cases: (ROS_NAMESPACE, remapping arguments, name) -> rospy's global name.
RESOLVE = [
    ("", [], "odom"), ("", [], "/odom"), ("", [], "~odom"), ("robot", [], "odom"), ("/robot/", [], "a/b"),
    ("", ["__ns:=r1"], "odom"), ("robot", ["__ns:=/r2"], "~plan"), ("", ["__name:=p", "__ns:=r"], "~x"),
    ("", ["odom:=/state"], "odom"), ("", ["odom:=/state"], "/odom"), ("robot", ["odom:=state"], "odom"),
    ("robot", ["/robot/odom:=/x"], "odom"), ("", ["~plan:=/p"], "~plan"), ("", ["~plan:=p"], "~plan"),
    ("a", ["__ns:=b", "c:=d"], "c"),
]


def _ours(ns, args, name):
    return names.parse(args, "taljax_drive", {}, env={"ROS_NAMESPACE": ns}).remapped(name)[0]


def test_names_resolve_as_rospy_resolves_them():
    """Global, relative, private, in a namespace (ROS_NAMESPACE or __ns:=), a renamed node
    (__name:=) and remapped (relative sources and targets): as rospy would resolve each
    (the expected values are rosgraph's, checked against it below where ROS 1 is here)."""
    want = ["/odom", "/odom", "/taljax_drive/odom", "/robot/odom", "/robot/a/b", "/r1/odom", "/r2/taljax_drive/plan",
            "/r/p/x", "/state", "/state", "/robot/state", "/x", "/p", "/p", "/b/d"]
    assert [_ours(*c) for c in RESOLVE] == want


LEGAL = ["odom", "/odom", "~odom", "/a/b_c/D9", "a/_b", "/2d", "~a/b"]
ILLEGAL = ["", "2odom", "_odom", "bad name", "/a//b", "/a/", "/", "~", "~/a", "a~b", "/odom!", "/odöm", "a-b"]


def test_topic_names_follow_ros_naming_rules():
    assert [n for n in LEGAL if names.name_problem(n) is not None] == []
    assert [n for n in ILLEGAL if names.name_problem(n) is None] == []


@test_ros1.needs_ros
def test_resolution_and_naming_rules_agree_with_rospys_own():
    """rosgraph (rospy's name functions) in a child process, on every RESOLVE case and
    name above: the same global names; every name legal here legal there, and every
    illegal one refused there too, except what rospy lets through and cleans up (a
    trailing or doubled slash) or resolves oddly (``~/a`` to ``/a``), refused here."""
    code = r"""
import json, sys
from taljax.ros1 import import_rospy; import_rospy()
import rosgraph.names as N
cases, legal, illegal = json.loads(sys.argv[1])
out = []
for ns, args, name in cases:
    m = N.load_mappings(args)
    env = {"ROS_NAMESPACE": ns}
    node = N.ns_join(N.get_ros_namespace(env=env, argv=args), m.get("__name", "taljax_drive"))
    remaps = {N.resolve_name(k, node): N.resolve_name(v, node) for k, v in m.items() if not k.startswith("__")}
    out.append(N.resolve_name(name, node, remaps))
print(json.dumps([out, [N.is_legal_name(n) for n in legal], [N.is_legal_name(n) for n in illegal]]))
"""
    r = subprocess.run([sys.executable, "-c", code, json.dumps([RESOLVE, LEGAL, ILLEGAL])], capture_output=True,
                       text=True, timeout=120, env=test_ros1._env())
    assert r.returncode == 0, r.stderr[-2000:]
    resolved, legal, illegal = json.loads(r.stdout)
    assert resolved == [_ours(*c) for c in RESOLVE]
    assert all(legal), [n for n, ok in zip(LEGAL, legal) if not ok]
    # rosgraph's rule takes the empty name (the namespace itself), "/" and "~", a trailing
    # slash and "~/a" (cleaned up or resolved later: a topic needs a name of its own here),
    # and non-ASCII letters (its regular expression's \w; roscpp's isalnum and the naming
    # rules' [a-z|A-Z] do not).
    lenient = {"", "/", "~", "/a/", "~/a", "/odöm"}
    assert [n for n, ok in zip(ILLEGAL, illegal) if ok and n not in lenient] == []
