"""Small file helpers shared by every writer."""
from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Iterator


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success rename it over ``path``.

    Readers never see a half-written file, and a crash leaves the previous version intact.
    The temporary keeps the target's suffix so that libraries choosing a format by extension work.
    The result gets the permissions of a normally created file (``0666 & ~umask``), not the 0600 of
    ``mkstemp``: frames, scenes and reports are meant to be read by other users and tools.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp" + path.suffix, dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        make_shareable(tmp_path)
        os.replace(tmp_path, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        raise


def make_shareable(path: str | os.PathLike) -> None:
    """Give a file the permissions of a normally created one (``0666 & ~umask``): ``mkstemp``
    makes 0600 files (:func:`atomic_write` applies this to everything it writes)."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(path, 0o666 & ~umask)


def json_default(o):
    """``json.dumps(default=...)`` for the numpy scalars/arrays and paths our reports contain."""
    import numpy as np

    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def write_json(path: str | os.PathLike | None, data, indent: int = 2) -> None:
    """Atomic JSON write (nothing when ``path`` is None or empty: the CLIs' optional ``--json``)."""
    if not path:
        return
    import json

    with atomic_write(path) as tmp:
        tmp.write_text(json.dumps(data, indent=indent, default=json_default))
