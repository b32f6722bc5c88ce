"""``taljax tune``: an MPPI planner's cost weights found by search, scored by navigation
trials on validation layouts, every planner with the same budget.

The search space is a table of :class:`Param` (:data:`SPACE`: the cost weights and
thresholds, the throttle floor, the temperature, the noise sigmas, the smoothing width;
ranges and log scales), overridable from a JSON file (:func:`load_space`). A candidate is
the base config (:data:`taljax.planners.NAV_MPPI`, or a ``--mppi-config``) with the
space's fields replaced; it is scored by an :class:`Objective`: for a planner,
:class:`NavigationObjective` drives it across the validation layouts
(:func:`taljax.navigate.run_trials`: a local process pool or Ray tasks) and
:func:`score` ranks success rate first, then the mean time of the successes.

The search is Optuna's TPE sampler (multivariate: the weights act together), a
maintained implementation of a sampler that works from a few dozen evaluations, with
SQLite storage that keeps every finished evaluation and can be read with Optuna's own
tools (``optuna-dashboard``, ``optuna.load_study``). The first evaluation is the base
config itself, when it lies in the space, so the study's best is never worse on
validation than where it started and the baseline's score is measured the same way.

Determinism: one candidate at a time (its layouts in parallel), each proposed by a
sampler seeded from ``(seed, number of finished evaluations)``: the candidates depend on
the seed and the finished evaluations only, so the same seed and budget give the same
study on a local pool or on Ray (lockstep trials are exact), and a study resumed after
an interrupt proposes what the uninterrupted one would have. An interrupt keeps every
finished evaluation in the study and the finished layouts of the one under way in a
journal beside it; the same call resumes without repeating either.

Modules: :mod:`.space` (the space), :mod:`.objectives` (what scores a candidate),
:mod:`.study` (the search and its files).

Outputs in ``out``: ``study.db`` (the Optuna study), ``tune.json`` (settings, every
evaluation with its layouts, the best, timings), ``best_config.json`` (the best config's
fields: what ``taljax navigate --mppi-config`` reads), ``tune.md`` and ``tune.png``
(score against evaluations).
"""

from taljax.tune.objectives import (TEST_SEEDS, NavigationObjective, Objective, SyntheticObjective,  # noqa: F401
                                    check_seeds, parse_seeds, score, synthetic_trial)
from taljax.tune.space import (FIXED, KINDS, SPACE, Param, TuneError, _unit, apply, base_params,  # noqa: F401
                               check_space, config_dict, load_space)
from taljax.tune.study import STARTUP, STUDY_FILE, STUDY_NAME, tune  # noqa: F401
