"""Kept for older imports: ``dgh render`` lives in :mod:`dgh_avatar.commands.render`."""
from ..commands.render import register, run_render

__all__ = ["register", "run_render"]
