"""Kept for older imports: the loss-curve plotter lives in :mod:`dgh_avatar.plotting` (evaluation uses it too)."""
from ..plotting import line_plot

__all__ = ["line_plot"]
