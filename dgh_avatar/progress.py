"""Say what a long command is doing while it does it: a stage line (with a spinner and the seconds so
far on a terminal), and per-frame time estimates.

Convention: everything goes to stderr (stdout stays for results), one line per stage when stderr is
not a terminal (logs, pipes, tests), and nothing at all with ``enabled=False`` or in a worker other
than rank 0 of a torchrun launch (``RANK`` set and not 0: N workers would print every line N times).
Standard library only: the command line shows the first stage before torch is imported.
"""
from __future__ import annotations

import os
import sys
import threading
import time

__all__ = ["Stage", "stage", "format_seconds", "is_rank_zero"]


def is_rank_zero() -> bool:
    """Whether this process should print progress: not a torchrun worker, or its rank 0."""
    return os.environ.get("RANK", "0").strip() in ("", "0")

_SPIN = "|/-\\"


def format_seconds(s: float) -> str:
    """``75`` -> ``'1 min 15 s'``; ``4.2`` -> ``'4.2 s'``; ``0.012`` -> ``'12 ms'``."""
    if s <= 0:
        return "0 s"
    if s < 0.1:
        return f"{s * 1000:.0f} ms" if s >= 0.001 else f"{s * 1000:.2f} ms"
    if s < 10:
        return f"{s:.1f} s"
    if s < 60:
        return f"{s:.0f} s"
    m, sec = divmod(int(round(s)), 60)
    return f"{m} min {sec:02d} s" if m < 60 else f"{m // 60} h {m % 60:02d} min"


class Stage:
    """``with Stage("dgh demo", "loading the shipped checkpoints"):`` prints ``dgh demo: loading ... `` at
    once and ``done (12.3 s)`` at the end; on a terminal a spinner with the seconds so far turns meanwhile
    (a daemon thread redraws every 0.25 s)."""

    def __init__(self, prefix: str, name: str, enabled: bool = True, stream=None):
        self.prefix, self.name, self.enabled = prefix, name, enabled and is_rank_zero()
        self.stream = stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.seconds = 0.0

    def _line(self, text: str, end: str) -> None:
        self.stream.write(("\r\033[K" if self.tty else "") + text + end)
        self.stream.flush()

    def _spin(self) -> None:
        for i in range(10**9):
            if self._stop.wait(0.25):
                return
            self._line(f"{self.prefix}: {self.name} {_SPIN[i % 4]} {time.perf_counter() - self._t0:.0f} s", "")

    def __enter__(self) -> "Stage":
        self._t0 = time.perf_counter()
        if self.enabled:
            self._line(f"{self.prefix}: {self.name} ...", "" if self.tty else "\n")
            if self.tty:
                self._thread = threading.Thread(target=self._spin, daemon=True)
                self._thread.start()
        return self

    def __exit__(self, typ, exc, tb) -> None:
        self.seconds = time.perf_counter() - self._t0
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        if self.enabled:
            status = "done" if typ is None else ("interrupted" if issubclass(typ, KeyboardInterrupt) else "failed")
            if self.tty or typ is None:
                self._line(f"{self.prefix}: {self.name}: {status} ({format_seconds(self.seconds)})", "\n")


def stage(prefix: str, name: str, enabled: bool = True) -> Stage:
    """:class:`Stage` as a function, for ``with stage(...):``."""
    return Stage(prefix, name, enabled)
