"""Renamed keyword arguments that keep working for a while, with a ``DeprecationWarning``.

Convention:
    ``@renamed_keyword("body", "collider")`` on a function whose parameter is now ``collider``:
    a call with ``body=x`` warns once per call site (Python's default warning filter) and runs as
    ``collider=x``; a call with both is a ``TypeError`` (as Python's own "got multiple values").
    The signature users see (``help``, ``inspect.signature``) is the new one.

This module imports only the standard library, so that any module can use it.
"""
from __future__ import annotations

import functools
import warnings
from typing import Callable, TypeVar

__all__ = ["renamed_keyword"]

F = TypeVar("F", bound=Callable)


def renamed_keyword(old: str, new: str, since: str = "0.1", hint: str = "") -> Callable[[F], F]:
    """Accept the keyword ``old`` as a deprecated spelling of the parameter ``new`` (``hint``: added
    to the warning, e.g. what the parameter means)."""

    def wrap(fn: F) -> F:
        where = getattr(fn, "__qualname__", getattr(fn, "__name__", "function"))

        @functools.wraps(fn)
        def inner(*args, **kwargs):
            if old in kwargs:
                if new in kwargs:
                    raise TypeError(f"{where}() got both {new}= and its deprecated name {old}=; pass {new}= only")
                # stacklevel 2: the warning names the caller's line, not this wrapper
                warnings.warn(f"{where}(): the keyword {old}= is deprecated since {since}; use {new}={hint}",
                              DeprecationWarning, stacklevel=2)
                kwargs[new] = kwargs.pop(old)
            return fn(*args, **kwargs)

        return inner  # type: ignore[return-value]

    return wrap
