"""The output folder of one ``dgh animate`` / ``dgh demo`` run: replacing a previous run, the
interrupted-run marker, and what a run will write.

Convention (the rule for reruns):
    * A folder that holds a previous dgh run (a sequence ``manifest.json`` written by
      ``export_sequence`` / ``export_layered_sequence``, or the :data:`MARKER` of an interrupted run)
      is replaced: the marker is written first, then every file of the previous run
      (:data:`RUN_PATTERNS`) is moved into the hidden :data:`PREVIOUS` subfolder, then the new run
      writes, and at the end the previous files are deleted and the marker removed. So at no moment
      can a reader see new frames beside old ones: either the folder is one whole run, or it carries
      the marker and the readers refuse it. A run that fails with an error (e.g. a full disk) puts
      the previous run back (:func:`abort_run`).
    * A folder that holds files of those names but no dgh run (e.g. somebody's own ``frame_*.ply``)
      is refused unless ``force=True`` (``--force``); other files in the folder are never touched.
    * A run that stops early (Ctrl-C, kill, full disk, crash) leaves the marker, ``INCOMPLETE``: one
      JSON line naming the command, its start time and process id. The sequence readers
      (``dgh view``, ``dgh render``, ``LayeredSequence``, ``viewer.sources``) refuse such a folder
      with :class:`IncompleteRunError`; rerun the command, or delete the marker to read what is there.

This module imports only the standard library (the command line uses it before torch is loaded).
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import NamedTuple

from .errors import DGHError

__all__ = ["MARKER", "RUN_PATTERNS", "RunFolderError", "IncompleteRunError", "check_run_folder", "start_run", "finish_run", "abort_run",
           "incomplete_marker", "check_complete", "SizeEstimate", "estimate_sequence_size", "ply_bytes_per_gaussian",
           "format_bytes"]

MARKER = "INCOMPLETE"
"""Name of the interrupted-run marker (written first, removed last)."""

PREVIOUS = ".dgh-previous-run"
"""Hidden subfolder that holds the previous run's files while a new run is under way (removed at the end)."""

RUN_PATTERNS = ("frame_*.ply", "hair_*.ply", "body.ply", "body.compressed.ply", "body_skin.npz", "manifest.json",
                "strands_*.npz", "hair.usda", "hair.abc", "video.mp4", "preview.png", "report.json", "motion.npz",
                "groom.npz", ".*.tmp*")
"""Files a run writes (``.*.tmp*``: atomic-write temporaries a killed run left); a rerun deletes these only."""


class RunFolderError(DGHError, FileExistsError):
    """The output folder holds files of a run's names that no dgh run wrote (refused without ``force``)."""


class IncompleteRunError(DGHError, ValueError):
    """A sequence folder carries the :data:`MARKER` of a run that did not finish."""


def _run_files(folder: Path) -> list[Path]:
    seen: dict[Path, None] = {}
    for pat in RUN_PATTERNS:
        for p in folder.glob(pat):
            if p.is_file():
                seen[p] = None
    return sorted(seen)


def _is_dgh_run(folder: Path) -> bool:
    if (folder / MARKER).is_file():
        return True
    try:
        info = json.loads((folder / "manifest.json").read_text())
    except (OSError, ValueError):
        return False
    return isinstance(info, dict) and (str(info.get("format", "")).startswith("3DGS PLY") or "layout" in info)


def check_run_folder(folder: str | os.PathLike, force: bool = False) -> list[Path]:
    """The files a new run in ``folder`` would replace (nothing is changed). Raises
    :class:`RunFolderError` for files of a run's names that no dgh run wrote, unless ``force``, and for
    a path that is not a folder: commands call it before their slow set-up, to refuse at once."""
    out = Path(folder)
    if out.exists() and not out.is_dir():
        raise RunFolderError(f"{out}: exists and is not a folder; choose another --out")
    if not out.is_dir():
        return []
    old = [p for p in _run_files(out) if p.name != MARKER]
    if old and not force and not _is_dgh_run(out):
        names = ", ".join(p.name for p in old[:3]) + (f" and {len(old) - 3} more" if len(old) > 3 else "")
        raise RunFolderError(f"{out}: holds {names} but no dgh run (no sequence manifest.json); pass --force to "
                             f"replace them, or choose another --out")
    return old


def start_run(folder: str | os.PathLike, command: str, force: bool = False) -> list[Path]:
    """Make ``folder`` ready for a new run of ``command`` (see the module docstring): write the
    marker, then delete the previous run's files -> the paths deleted. Raises :class:`RunFolderError`
    as :func:`check_run_folder`."""
    out = Path(folder)
    old = check_run_folder(out, force)
    out.mkdir(parents=True, exist_ok=True)
    from .io_utils import atomic_write

    with atomic_write(out / MARKER) as tmp:  # first: from here on readers refuse the folder
        tmp.write_text(json.dumps({"command": command, "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                                   "pid": os.getpid(), "note": "this run has not finished; its files are partial"})
                       + "\n")
    import shutil

    keep = out / PREVIOUS
    if keep.is_dir():  # an older run kept by a run that was killed: the folder's last whole run is gone by now
        shutil.rmtree(keep)
    keep.mkdir()
    for p in old:  # renames: cheap, and undone by abort_run if the new run fails
        if p.name.startswith("."):
            p.unlink(missing_ok=True)  # atomic-write temporaries of a killed run
        else:
            os.replace(p, keep / p.name)
    return old


def finish_run(folder: str | os.PathLike) -> None:
    """The run in ``folder`` is whole: drop the previous run's files and remove the marker (the last thing a run does)."""
    import shutil

    shutil.rmtree(Path(folder) / PREVIOUS, ignore_errors=True)
    (Path(folder) / MARKER).unlink(missing_ok=True)


def abort_run(folder: str | os.PathLike) -> None:
    """A run in ``folder`` failed with an error (full disk, bad data): delete what it wrote and put the
    previous run's files back, so that the folder is the previous run again (not for Ctrl-C or a kill:
    those leave the marker)."""
    import shutil

    out = Path(folder)
    keep = out / PREVIOUS
    if not keep.is_dir():
        return
    for p in _run_files(out):
        if p.name != MARKER:
            p.unlink(missing_ok=True)
    for p in keep.iterdir():
        os.replace(p, out / p.name)
    shutil.rmtree(keep, ignore_errors=True)
    (out / MARKER).unlink(missing_ok=True)


def incomplete_marker(folder: str | os.PathLike) -> dict | None:
    """The marker's content (``command``, ``started``, ``pid``) when ``folder`` holds an unfinished run, else None."""
    m = Path(folder) / MARKER
    if not m.is_file():
        return None
    try:
        info = json.loads(m.read_text())
    except (OSError, ValueError):
        info = None
    return info if isinstance(info, dict) else {}


def check_complete(folder: str | os.PathLike) -> None:
    """Raise :class:`IncompleteRunError` (one line: what, when, what to do) if ``folder`` holds an
    unfinished run; for a file (one PLY of a sequence), if the folder it lies in does."""
    path = Path(folder)
    where = path.parent if path.is_file() else path
    info = incomplete_marker(where)
    if info is None:
        return
    by = f" by `{info['command']}`" if info.get("command") else ""
    when = f" started {info['started']}" if info.get("started") else ""
    what = f"{folder}: a file of an interrupted run in {where}" if where is not path else f"{folder}: an interrupted run"
    raise IncompleteRunError(f"{what} ({MARKER} marker{by}{when}): its frames are partial; "
                             f"rerun the command, or delete {where / MARKER} to read what is there")


# ---------------------------------------------------------------- what a run writes
def ply_bytes_per_gaussian(sh_degree: int, extras: int = 1, normals: bool = True) -> int:
    """Bytes of one Gaussian in an Inria-layout PLY: float32 x y z (nx ny nz) f_dc_0..2 f_rest
    (3 ((d+1)^2 - 1)) opacity scale_0..2 rot_0..3, plus ``extras`` 4-byte properties (the layer id)."""
    k = (sh_degree + 1) ** 2
    return 4 * (3 + (3 if normals else 0) + 3 * k + 1 + 3 + 4 + extras)


class SizeEstimate(NamedTuple):
    """What a run will write, in bytes (``parts``: file kind -> bytes)."""

    total: int
    parts: dict


def estimate_sequence_size(frames: int, gaussians: int, sh_degree: int, strand_points: int = 0, *,
                           usd: bool = False, compress: bool = False, body_gaussians: int = 0,
                           video: bool = True, video_size: int = 384) -> SizeEstimate:
    """Bytes a run writes: PLY frames (exact but for the headers), the strands npz (float32 points, exact
    but for the zip headers), hair.usda (~39 bytes of text per point and frame: 112.8 MB for the demo's
    60 x 2000 x 24 points) and video.mp4 (~0.005 byte per pixel and frame: 39 kB for the 60-frame 384^2
    demo; it depends on the picture). ``compress``: the SuperSplat layout, 16 bytes + one byte per SH
    coefficient per hair Gaussian per frame and the body once (chunk headers ignored)."""
    k = (sh_degree + 1) ** 2
    if compress:
        per = 16 + 3 * (k - 1)
        ply = body_gaussians * per + frames * (gaussians - body_gaussians) * per
    else:
        ply = frames * gaussians * ply_bytes_per_gaussian(sh_degree)
    parts = {"ply": ply, "strands_npz": frames * strand_points * 12}
    if usd:
        parts["usd"] = frames * strand_points * 39
    if video:
        parts["video"] = int(frames * video_size * video_size * 0.005)
    return SizeEstimate(int(sum(parts.values())), parts)


def format_bytes(n: float) -> str:
    """``1234567`` -> ``'1.2 MB'`` (decimal units, as file managers show)."""
    for unit in ("B", "kB", "MB", "GB", "TB"):
        if abs(n) < 1000 or unit == "TB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000.0
    return f"{n:.1f} TB"
