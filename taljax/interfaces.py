"""The interfaces the pipeline's parts meet at, as ``typing.Protocol`` s, and the model
state's layout. A leaf module: it imports nothing from taljax, so every stage can name
these types without loading another.

* :class:`Model`: a kinodynamic model (:mod:`taljax.models`), what MPPI, evaluation and the
  planners call;
* :class:`Policy`: a learned navigation policy (behaviour cloning), not a dynamics model;
* :class:`Planner`: what navigation trials and the view drive (:mod:`taljax.planners`);
* :class:`TrialLog`: what a navigation trial tells a recorder as it drives (a bag writer);
* the model state ``x [..., 12]``: pose ``[x, y, z, roll, pitch, yaw]`` (world frame,
  metres, radians) then the last increment (:func:`taljax.geometry.heading_delta` form),
  read through the index constants below, never by bare numbers.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

# The model state x [..., 12]: slices and indices.
STATE_DIM = 12
POSE = slice(0, 6)          # x [..., POSE]: the pose [x, y, z, roll, pitch, yaw]
PREV = slice(6, 12)         # x [..., PREV]: the last increment [dx, dy, dz, droll, dpitch, dyaw]
# Within a pose [..., 6] (or an increment):
XY = slice(0, 2)            # position in the plane (m)
XYZ = slice(0, 3)           # position (m)
X, Y, Z = 0, 1, 2
ROLL, PITCH, YAW = 3, 4, 5
ATTITUDE = slice(3, 5)      # roll, pitch (rad)
ANGLES = slice(3, 6)        # roll, pitch, yaw (rad)
PLANAR = [0, 1, 5]          # x, y, yaw: the pose in the plane (a fancy index: copies)


class Model(Protocol):
    """A taljax kinodynamic model: a frozen, hashable object (a ``jit`` static argument)
    whose functions are pure and never ``jit`` themselves (callers ``vmap`` over samples
    and ``lax.scan`` over steps)."""

    name: str               # the kind a checkpoint stores: "tal", "wmvct", "kinematic", "explicit", "cv"
    config: Any             # its frozen config (what a checkpoint stores beside the variables)

    def init(self, key) -> dict:
        """Fresh variables: a pytree of arrays (``params``, ``norm``, ...)."""

    def embed_map(self, variables: dict, heights, center) -> dict:
        """Once per plan: the context of one map ``heights [n, n]`` (metres, first index
        along +x) centred at the world point ``center [2]``; always holds ``"center"``."""

    def step(self, variables: dict, ctx: dict, x, u):
        """One 0.1 s step of one sample: state ``x [12]``, control ``u [2]`` (throttle,
        steering in [-1, 1]) -> the next state ``[12]``."""


@runtime_checkable
class BatchedRollout(Protocol):
    """Optional, for a model whose rollout of all samples is faster than ``vmap`` of its
    :meth:`Model.step` (:func:`taljax.models.base.batched_rollout` falls back to that):

    * ``rollout_inputs(variables, ctx, controls [K, H, 2]) -> (aux, inputs)``: once per
      plan, ``aux`` a pytree of arrays for every step (weights fused for this map) and
      ``inputs`` a pytree whose leaves lead with ``[H]`` (what each step needs of its
      control, computed for all steps at once);
    * ``step_batch(aux, x [12, K], inputs_t) -> [12, K]``: one step of all samples, the
      samples as the last axis (:func:`taljax.models.base.samples_axis`).

    The states must be those of :meth:`Model.step` (to float32 round-off)."""

    def rollout_inputs(self, variables: dict, ctx: dict, controls) -> tuple: ...

    def step_batch(self, aux, x, inputs_t): ...


class Policy(Protocol):
    """A learned navigation policy: features of (map, pose, goal) -> a command."""

    name: str
    config: Any

    def init(self, key) -> dict: ...

    def features(self, heights, center, pose, prev, goal): ...       # -> [F]

    def apply(self, variables: dict, features): ...                 # [..., F] -> control [..., 2]


class Planner(Protocol):
    """What every planner is: trials and the view use nothing else."""

    name: str
    last_plan: Any          # what the view draws (MPPI's PlanInfo, WMVCT's arcs) or None

    def reset(self, goal, seed: int = 0) -> None: ...

    def act(self, obs) -> Any: ...   # obs: taljax.planners.NavObservation -> control [2]: throttle, steering


class TrialLog(Protocol):
    """What :func:`taljax.navigate.run_trial` tells a recorder as it drives, stamped ``t``
    on the simulator's clock (s): :class:`taljax.bag.BagWriter` is one (a trial's bag,
    :mod:`taljax.trial_outputs`)."""

    def odometry(self, t: float, state) -> None: ...                   # state: sim.world.VehicleState

    def elevation_map(self, emap) -> None: ...                         # a terrain.ElevationMap, stamped emap.time

    def command(self, t: float, throttle: float, steering: float) -> None: ...

    def event(self, t: float, kind: str, **info) -> None: ...          # info: JSON values
