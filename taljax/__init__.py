"""taljax: Terrain-Attentive Learning (TAL) of 6-DoF kinodynamics for wheeled robots on
vertically challenging terrain, and real-time planning with it, in JAX/Flax.

Pipeline (one module per stage, data flows one way):
``terrain -> sim -> bag -> dataset -> train -> models -> mppi -> planners -> navigate``.
"""

__version__ = "0.1.0"
