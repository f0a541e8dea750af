"""Say, before a command writes, how much it will write and about how long it will take here.

Every writing ``dgh`` command prints one line of this shape to stderr before its output is written::

    dgh simulate: will write out.npz: 2.3 MB (exact; 100 frames x 1,000 strands x 24 vertices, float32);
    one frame took 0.36 s here (measured), so about 1 min 48 s for up to 299 frames on this machine

Conventions:
    * sizes come from the inputs before anything is written: exact where the layout is fixed
      (:func:`npz_bytes` computes an uncompressed npz byte for byte from the shapes), otherwise
      extrapolated from a sample that was really encoded (:func:`sample_cost`: a few strands written
      to a temporary file, the first image encoded as PNG), and the line says which;
    * times are the number of work units (frames, sequences, images, steps) times the seconds one
      unit took on this machine, measured by the command itself just before (or, for loops inside the
      library, after the first unit, through the loop's callback: :class:`AfterFirst`);
    * stderr only (stdout keeps the results), through ``tqdm.write`` when tqdm is loaded so that a
      progress bar stays below the text; a warning line follows when the disk has less room.

Standard library only at import time (numpy is imported inside the functions that need it), so the
command line can use it before torch is loaded.
"""
from __future__ import annotations

import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable, NamedTuple

from .progress import format_seconds, is_rank_zero
from .run_folder import format_bytes

__all__ = ["announce", "npz_bytes", "sample_cost", "SampleCost", "AfterFirst", "plan_line", "say"]


def say(text: str) -> None:
    """One line to stderr, above a tqdm bar when one is running; nothing in a torchrun worker of rank > 0."""
    if not is_rank_zero():
        return
    tq = sys.modules.get("tqdm")
    if tq is not None:
        tq.tqdm.write(text, file=sys.stderr)
    else:
        sys.stderr.write(text + "\n")
        sys.stderr.flush()


def plan_line(command: str, out, nbytes: int | None, *, exact: bool = False, detail: str = "",
              units: int = 0, unit: str = "frame", unit_seconds: float | None = None, extra_seconds: float = 0.0,
              measured: str = "", parallel: int = 1, at_most: bool = False, unit_word: str = "") -> str:
    """The announcement text (see the module docstring). ``units`` x ``unit_seconds`` (seconds of one
    unit, measured) / ``parallel`` + ``extra_seconds`` is the time; ``measured`` says how the unit was
    timed; ``at_most``: ``units`` is an upper bound (e.g. settling stops early); ``unit_word``: a word
    before the unit in the total ("more": units left after those measured)."""
    size = "size unknown" if nbytes is None else ("" if exact else "about ") + format_bytes(nbytes)
    exact_text = f"exactly {nbytes:,} bytes" if exact and nbytes is not None else ""
    extra = f" ({'; '.join(t for t in (exact_text, detail) if t)})" if exact_text or detail else ""
    text = f"{command}: will write {out}: {size}{extra}"
    how = f" ({measured})" if measured else ""
    if unit_seconds is not None and units == 1 and not unit_word:
        text += f"; about {format_seconds(unit_seconds)} on this machine{how}"
    elif unit_seconds is not None and units > 0:
        total = units * unit_seconds / max(parallel, 1) + extra_seconds
        par = f" on {parallel} workers" if parallel > 1 else ""
        word = f"{unit_word} " if unit_word else ""
        text += (f"; one {unit} took {format_seconds(unit_seconds)} here{how}, so about {format_seconds(total)} for "
                 f"{'up to ' if at_most else ''}{units:,} {word}{unit}{'s' if units != 1 else ''}{par} on this machine")
    elif unit_seconds is not None:
        text += f"; the {unit} took {format_seconds(unit_seconds)}{how}"
    return text


def announce(command: str, out, nbytes: int | None, **kw) -> str:
    """Print :func:`plan_line` (stderr) and a warning when ``out``'s disk has less free space than
    ``nbytes``; returns the line."""
    text = plan_line(command, out, nbytes, **kw)
    say(text)
    if nbytes:
        free = _free_bytes(Path(out))
        if free is not None and nbytes > free:
            say(f"{command}: warning: {out}: only {format_bytes(free)} free on its disk, less than the "
                f"{format_bytes(nbytes)} this run writes")
    return text


def _free_bytes(p: Path) -> int | None:
    for q in (p, *p.resolve().parents):
        if q.exists():
            try:
                return shutil.disk_usage(q).free
            except OSError:
                return None
    return None


def npz_bytes(arrays: dict) -> int:
    """Exact size in bytes of ``np.savez(file, **arrays)`` (uncompressed, as numpy 2 writes it: a
    zip64 local header, the .npy v1 header padded to 64 bytes, the data, a central-directory entry
    each, the end record). Values: arrays, or ``(shape, dtype)`` pairs for arrays not made yet."""
    import io

    import numpy as np

    total = 22  # end of central directory
    for name, v in arrays.items():
        if isinstance(v, tuple) and len(v) == 2 and not isinstance(v[0], (int, float)):
            shape, dtype = tuple(int(s) for s in v[0]), np.dtype(v[1])
        else:
            a = np.asarray(v)
            shape, dtype = a.shape, a.dtype
        b = io.BytesIO()
        np.lib.format.write_array_header_1_0(
            b, {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False, "shape": shape})
        n = len(name) + 4  # NAME.npy
        count = 1
        for s in shape:
            count *= s
        total += (30 + n + 20) + len(b.getvalue()) + count * dtype.itemsize + (46 + n)
    return total


class SampleCost(NamedTuple):
    """What writing ``units`` units will cost, extrapolated from two sample writes of ``small`` and
    ``large`` units: ``bytes = fixed_bytes + units * bytes_per_unit`` (both fitted from the two files),
    seconds likewise (the larger sample's time per unit, so fixed costs such as imports count once)."""

    nbytes: int
    seconds: float
    bytes_per_unit: float
    seconds_per_unit: float


def sample_cost(write: Callable[[Path, int], None], suffix: str, units: int, small: int, large: int) -> SampleCost:
    """Time and size of ``write(path, n)`` (writes the first ``n`` units to ``path``, a file or a
    folder) for ``n`` = ``small`` and ``large`` in a temporary folder, extrapolated linearly to ``units``."""
    small, large = max(1, min(small, units)), max(1, min(large, units))
    sizes, secs = {}, {}
    with tempfile.TemporaryDirectory(prefix="dgh-estimate-") as tmp:
        write(Path(tmp) / f"warm-up{suffix}", small)  # first call: imports, compiled kernels (not timed)
        for n in dict.fromkeys((small, large)):
            p = Path(tmp) / f"sample_{n}{suffix}"
            t0 = time.perf_counter()
            write(p, n)
            secs[n] = time.perf_counter() - t0
            sizes[n] = _tree_bytes(Path(tmp), f"sample_{n}")
    if large > small:
        per = (sizes[large] - sizes[small]) / (large - small)
        fixed = sizes[small] - per * small
        sper = max(secs[large] - secs[small], 0.0) / (large - small) or secs[large] / large
    else:
        per, fixed, sper = sizes[large] / large, 0.0, secs[large] / large
    return SampleCost(int(round(fixed + per * units)), sper * units + secs[small], per, sper)


def _tree_bytes(folder: Path, prefix: str) -> int:
    """Bytes of the files (and of everything inside the folders) in ``folder`` whose names start with ``prefix``."""
    total = 0
    for p in folder.iterdir():
        if p.name.startswith(prefix):
            total += p.stat().st_size if p.is_file() else sum(f.stat().st_size for f in p.rglob("*") if f.is_file())
    return total


class AfterFirst:
    """A loop callback that announces once, after its ``at``-th call: for loops inside library
    functions (``train_stage1(on_step=...)``; ``at=2``: the second step times the others, the first also
    warms up). ``size(*context)`` -> (bytes, exact, detail) is called then, so it can use what the loop
    built (the model). ``units``: calls in all this run, or with ``end=True`` the loop's last step
    number (a resumed run starts later: the units left are ``units - step``); later calls do nothing."""

    def __init__(self, command: str, out, units: int, unit: str, size: Callable[..., tuple[int | None, bool, str]],
                 at: int = 2, measured: str = "", end: bool = False):
        self.command, self.out, self.units, self.unit, self.size, self.end = command, out, units, unit, size, end
        self.at, self.measured, self.calls = max(1, min(at, units)), measured, 0
        self.line: str | None = None

    def __call__(self, step: int, seconds: float, *context) -> None:
        self.calls += 1
        if self.calls != self.at:
            return
        nbytes, exact, detail = self.size(*context)
        left = self.units - (step if self.end else self.calls)
        self.line = announce(self.command, self.out, nbytes, exact=exact, detail=detail, units=left,
                             unit=self.unit, unit_seconds=seconds, unit_word="more",
                             measured=self.measured or f"{self.unit} {self.calls}, measured")


def env_workers() -> int:
    """CPU cores this process may use (the parallelism a ``--workers N`` run can get at most)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1
