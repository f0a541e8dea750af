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
    """Base of every error dgh-avatar raises on purpose (bad input, damaged files, refused settings).

    Errors that tell the caller which parameter to change are made with :meth:`naming`: the message
    is ``problem; fix`` where ``fix`` names each parameter through a ``{name}`` field, filled with
    its Python spelling (``pivot=(x, y, z)``) in ``str(error)`` and with the command line's
    (``--pivot=X,Y,Z``) by :meth:`message_for`, so a command never rewrites the text."""

    problem: "str | None" = None  # the message before the fix (None: a plain error)
    fix: "str | None" = None  # what to change, with {name} fields
    params: "dict[str, str]" = {}  # field -> the Python spelling of that parameter

    @classmethod
    def naming(cls, problem: str, fix: str, **params: str) -> "DGHError":
        """``cls(problem + "; " + fix)`` with every ``{name}`` of ``fix`` filled from ``params`` (the
        Python spelling, e.g. ``pivot="pivot=(x, y, z)"``); the parts are kept for :meth:`message_for`."""
        err = cls(f"{problem}; {fix.format(**params)}")
        err.problem, err.fix, err.params = problem, fix, dict(params)
        return err

    def message_for(self, spelling: "dict[str, str]") -> str:
        """The message with each named parameter spelled as ``spelling`` gives (a command line's
        options); parameters it does not list keep their Python spelling."""
        if self.fix is None or self.problem is None:
            return str(self)
        return f"{self.problem}; {self.fix.format(**{k: spelling.get(k, v) for k, v in self.params.items()})}"
