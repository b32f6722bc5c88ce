"""Kinodynamic models behind one protocol: ``embed_map(variables, heights, center)`` once per
plan, ``step(variables, ctx, x, u)`` per sample and step (see :class:`taljax.models.tal.TAL`)."""

from taljax.models.tal import TAL, TALConfig, param_counts, preset

__all__ = ["TAL", "TALConfig", "param_counts", "preset"]
