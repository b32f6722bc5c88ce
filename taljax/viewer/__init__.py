"""Browser view (viser) of terrain, vehicle, MPPI rollouts and model predictions.

    v = Viewer(port=8080)             # prints the address; a busy port moves to the next
    v.show_terrain(terrain)           # a mesh coloured by height, sent once per terrain
    v.show_goal(goal_xy)
    v.show_vehicle(pose)              # chassis and wheels at a 6-DoF pose, and its trail
    v.show_rollouts(info)             # MPPI samples coloured by cost, the chosen plan
    v.show_predictions(true, {...})   # predicted vs true trajectories (replay)

Modules: :mod:`~taljax.viewer.scene` (the :class:`Viewer` drawing class and its chase
camera), :mod:`~taljax.viewer.panel` (GUI: controls, plots, timeline slider),
:mod:`~taljax.viewer.timeline` (an episode's ticks, NumPy only),
:mod:`~taljax.viewer.episode` (the trial callback and the one-file HTML recording),
:mod:`~taljax.viewer.app` (``taljax demo`` and ``taljax view``). None of them loads the
simulator, the planners or JAX at import; the functions that need them load them.
"""

from taljax.viewer.app import replay_bag, run_demo, view_terrain
from taljax.viewer.episode import EpisodeView, check_record_path, record_trial
from taljax.viewer.scene import (PORT_TRIES, Viewer, ViewerError, chase_transform, cost_colors, free_port,
                                 height_colors, path_segments, terrain_mesh)
from taljax.viewer.timeline import Frame, PlanFrame, Timeline, plan_frame

__all__ = ["PORT_TRIES", "EpisodeView", "Frame", "PlanFrame", "Timeline", "Viewer", "ViewerError", "chase_transform",
           "check_record_path", "cost_colors", "free_port", "height_colors", "path_segments", "plan_frame",
           "record_trial", "replay_bag", "run_demo", "terrain_mesh", "view_terrain"]
