"""Model Predictive Path Integral control (MPPI) with any taljax model, one XLA program per plan.

``plan(config, model, variables, state, obs) -> (control, new_state, info)`` checks its
inputs on the host, then calls the jit boundary ``core._plan``: ``config`` and ``model`` are
static (frozen, hashable), everything that changes per call (map, robot state, goal,
nominal sequence, key, even the model's variables) is traced, so new maps, states and
goals never recompile. Inside: unknown cells filled (below), the map embedding once
(``model.embed_map``, for TAL ``fast`` the exact fold of :mod:`taljax.models.tal`), then
``iterations`` rounds of sample -> rollout (one ``lax.scan`` over steps of all samples at
once: the model's batched step, :class:`taljax.interfaces.BatchedRollout`, where it has one,
else ``vmap`` of its ``step``; for TAL ``fast`` the samples are the last axis and the
control branch runs for every step before the loop) -> cost -> weights -> update.

Nothing fails silently:

* **Unknown cells.** A robot-centric elevation map is NaN (any non-finite value) where
  nothing was seen. Inside the program, before the model and every cost term read it, each
  unknown cell takes the height of the nearest known cell (:func:`fill_unknown`: exact
  Euclidean distance in cells, ties to the smallest (row, col)), the same for every model;
  a fully known map costs one reduction. :func:`taljax.planners.filled_map`, what
  navigation passes in, fills with OpenCV's 5 x 5 distance transform (within 2% of
  Euclidean), so the two fills agree except where two known cells are nearly equally near.
* **Bad input** raises ``ValueError`` naming the argument, before anything is traced:
  an invalid config (:meth:`MPPIConfig.validate`, once per distinct config, in
  :func:`init_state`, :func:`plan`, :func:`plan_batch` and :class:`Planner`: integer
  sizes, finite numbers, ranges), one too large to plan (its size budget: the estimated
  memory :func:`plan_bytes` within :data:`PLAN_MEMORY_LIMIT`, half the machine's, and
  ``samples * horizon * iterations`` within :data:`MAX_SAMPLE_STEPS`), a map that is
  not square or not the model's ``map_cells``, a state, centre, goal or nominal of the wrong
  shape, a guide field (``Observation.guide``) not ``[G, G]`` or given with the guide off, a
  map with no known cell, a non-finite state, centre, goal, nominal or guide field. Shapes are
  checked on tracers too (``plan`` inside a user's ``jit`` / ``vmap``); values only on
  concrete arrays. (Traced, a map with no known cell stays unknown, and a non-finite
  state or goal gives non-finite costs: every sample then fails, the nominal is kept and
  ``PlanInfo.finite`` is 0.)
* **A model that returns NaN** for some samples gives them weight 0 (below);
  ``PlanInfo.finite`` counts the samples that stayed finite.

Choices where implementations disagree (``../shared/REFERENCE.md``), made once here:

* **Sampling.** ``v = clip(base + eps)``, ``eps ~ N(0, diag(sigma^2))``, ``base`` the nominal
  sequence; sample 0 is the nominal itself (no noise), and a fraction ``pure_noise`` of the
  samples uses ``base = 0`` (exploration away from a bad warm start). Controls are clipped to
  the bounds *before* rollout, so every rollout is of a feasible sequence and the update (a
  convex combination of clipped sequences) is feasible too.
* **Cost on the state after each step**: ``sum_t c(x_{t+1}, v_t) + phi(x_H)``; the start state
  is the same for every sample and carries no information.
* **Control cost**: the information-theoretic term ``gamma * lambda * sum_t u_t^T Sigma^-1
  (v_t - u_t)`` with the *clipped* perturbation; ``gamma = control_cost`` defaults to 0 (the
  reference TAL planner has none; smoothness comes from ``smoothing``).
* **Weights**: ``w = softmax(-(S - min S) / lambda)`` over finite costs; a non-finite cost
  (a model that returned NaN) gets weight 0; if no cost is finite the nominal is kept
  (``PlanInfo.finite == 0`` tells the caller).
* **Update**: ``u <- sum_k w_k v_k``, then optionally a moving average of width
  ``smoothing`` over time (edges padded with the end values).
* **Shift after the update**: the first control of the updated sequence is returned; the
  warm start for the next call is that sequence shifted one step, the tail filled with its
  last control (``tail="repeat"``) or with zeros (``"zero"``).

Default cost (``running_cost=None``), per step after it, as the reference TAL planner:
``goal_weight * (d / d0)^2`` with ``d`` the distance to the goal and ``d0`` the start
distance (at least ``goal_scale`` m), ``roll_weight * |roll|`` and ``pitch_weight * |pitch|``
each counted only above ``tilt_threshold`` rad, ``map_weight`` while outside the map (less
a margin), ``obstacle_weight`` while the map rises more than ``obstacle_rise`` m from under
the robot to its bumper (the reference planner's obstacle term: a wall no model is asked
to drive through; tilt on what *can* be climbed is the model's to predict), and
``belly_weight`` (0 by default, as the reference planner) while the terrain under the
chassis middle rises more than ``belly_clearance`` above the ground under the wheels
(:func:`belly_rise`: a rock the robot would sit on, which no model here predicts: its
data hold few such stalls). With ``map_tilt`` (off by default) the tilt terms count the
larger of the model's |roll|, |pitch| and the ground's under the wheels (:func:`map_tilt`);
terminal ``terminal_weight * (d_H / d0)^2``, where with ``guide_cells`` (0 by default) ``d``
is the guide's cost-to-go over the map instead of the straight line (:mod:`taljax.mppi.guide`:
probes of the model from a coarse grid of cells decide where the robot can drive;
:func:`goal_distance`); and ``stall_weight`` (0 by default) once a
sample whose model predicts less than ``stall_progress`` m of planar progress over the
horizon under a forward mean throttle (:func:`predicted_stall`: a stall only a model that
sees stalls predicts); and ``failure_weight`` (0 by default) times, at every step, the
model's own chance of a stall or rollover soon after that state (TAL's failure head,
:class:`taljax.models.tal.FailureHead`; a model without one is refused; the guide's probes
do not pay it). User costs replace these (the failure term stays: it is the model's):
``running_cost(config, x_next [12], u [2], obs) -> []`` and ``terminal_cost(config, x_H, obs)``.

The programs compile with the model's own XLA options where it has them
(:func:`compiler_options`: TAL ``fast`` without XLA:CPU's YNNPACK library fusions).

If several devices are visible, the samples are sharded across them (``K`` must divide).
:class:`Planner` holds one config, model and variables and, with ``workers > 1``, runs the
rollouts of blocks of the samples from that many host threads at once (several cores).

Modules: :mod:`taljax.mppi.core` (:func:`plan`, :func:`plan_batch`: one program each, and
their stages), :mod:`taljax.mppi.guide` (the cost-to-go), :mod:`taljax.mppi.workers`
(:class:`Planner`: those stages as programs on host threads). Everything public is here.
"""

from taljax.costs import (belly_rise, default_running_cost, default_terminal_cost, fill_unknown,  # noqa: F401
                          goal_distance, map_tilt, obstacle_rise, predicted_stall)
from taljax.models.base import initial_state  # noqa: F401
from taljax.mppi.config import (MAX_SAMPLE_STEPS, PLAN_MEMORY_LIMIT, V4W, MPPIConfig, check_budget,  # noqa: F401
                                config_dict, config_from_dict, load_config, plan_bytes)
from taljax.mppi.core import (MPPIState, Observation, PlanInfo, compiler_options, guide_field,  # noqa: F401
                              init_state, observation, plan, plan_batch)
from taljax.mppi.workers import Planner, check_workers  # noqa: F401

__all__ = ["MAX_SAMPLE_STEPS", "MPPIConfig", "MPPIState", "Observation", "PLAN_MEMORY_LIMIT", "PlanInfo", "Planner",
           "V4W", "belly_rise", "check_budget", "check_workers", "compiler_options", "config_dict", "config_from_dict",
           "default_running_cost", "default_terminal_cost", "fill_unknown", "goal_distance", "guide_field",
           "init_state", "initial_state", "load_config", "map_tilt", "obstacle_rise", "observation", "plan",
           "plan_batch", "plan_bytes", "predicted_stall"]
