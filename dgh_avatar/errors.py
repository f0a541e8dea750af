"""The one base type of the errors dgh-avatar raises on purpose.

Every error class of the SDK (``GroomError``, ``MotionError``, ``CheckpointError``, ``PlyError``,
the dataset, simulator, layer and adapter errors, ...) subclasses :class:`DGHError` as well as the
built-in type it subclassed before (mostly ``ValueError``), so ``except ValueError`` keeps working
and ``except DGHError`` catches what the SDK reports about bad input, files and settings, but not
programming errors (``TypeError``, ``AttributeError``) or interrupts.

This module imports nothing, so that any module (also the light command-line ones) can use it.
"""

__all__ = ["DGHError"]


class DGHError(Exception):
    """Base of every error dgh-avatar raises on purpose (bad input, damaged files, refused settings)."""
