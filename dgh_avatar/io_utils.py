"""Small file helpers shared by every writer."""
from __future__ import annotations

import contextlib
import errno
import math
import os
import tempfile
from pathlib import Path
from typing import Iterator


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, fsync: bool = True) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success rename it over ``path``.

    Readers never see a half-written file, and a crash leaves the previous version intact.
    The temporary keeps the target's suffix so that libraries choosing a format by extension work.
    The result gets the permissions of a normally created file (``0666 & ~umask``), not the 0600 of
    ``mkstemp``: frames, scenes and reports are meant to be read by other users and tools.

    With ``fsync`` (the default) the temporary's data reach the disk before the rename, and the
    folder's entry after it (where the OS can sync a folder: not on Windows), so that a power loss
    leaves the old file or the whole new one, never an empty or partial file under the final name
    (a rename alone orders nothing on ext4/XFS with delayed allocation). An error that only the
    sync reveals (a full disk on a network or delayed-allocation file system, EIO) is reported as a
    failed write, and the previous file is kept.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp" + path.suffix, dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        make_shareable(tmp_path)
        if fsync and tmp_path.is_file():
            _fsync_file(tmp_path)
        os.replace(tmp_path, path)
    except OSError as e:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        raise write_error(path, e) from e
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        raise
    if fsync:
        try:
            fsync_dir(path.parent)
        except OSError as e:  # the new file is in place, but its entry may not survive a power loss
            raise OSError(e.errno, f"{path}: written, but syncing its folder failed ({e.strerror or e}); "
                          "the new file may not survive a power loss") from e


_NO_SYNC_ERRNOS = {errno.EINVAL, errno.EBADF, errno.EACCES, errno.EPERM, errno.EISDIR,
                   getattr(errno, "ENOTSUP", errno.EINVAL), getattr(errno, "EOPNOTSUPP", errno.EINVAL)}
"""What opening or syncing a folder raises where the OS or file system cannot sync one (not a failure)."""


def remove_stale_temporaries(folder: str | os.PathLike) -> int:
    """Delete the temporaries :func:`atomic_write` leaves when its process is killed (``.NAME.XXXX.tmp.SUFFIX``,
    at any depth under ``folder``), so that a resumed run neither lists nor ships them; returns how many.
    Only for a folder one run owns: a concurrent writer's live temporary would go too."""
    n = 0
    root = Path(folder)
    if not root.is_dir():
        return 0
    for p in root.rglob(".*.tmp*"):
        if p.is_file() and ".tmp" in p.name[1:] and p.name.startswith("."):
            p.unlink()
            n += 1
    return n


MALFORMED = (KeyError, TypeError, ValueError, AttributeError, IndexError, RuntimeError, OverflowError)
"""What a damaged manifest, camera list or array raises while a reader interprets it (a JSON ``null`` where a
dict belongs, text where a number belongs, a wrong shape); every project error is a ``ValueError`` too."""


@contextlib.contextmanager
def reading(path: Path, what: str, error: type[Exception]) -> Iterator[None]:
    """Turn a failure while interpreting ``path`` into one ``error`` naming it (an ``error`` that already
    names the file passes through)."""
    try:
        yield
    except error as e:
        if str(path) in str(e):
            raise
        raise error(f"{path}: {e}") from None
    except MALFORMED as e:
        raise error(f"{path}: malformed {what} ({type(e).__name__}: {e})") from None


def _fsync_file(path: Path) -> None:
    # read-write: Windows' fsync (_commit) needs a handle with write access; POSIX accepts either
    fd = os.open(path, os.O_RDWR | getattr(os, "O_BINARY", 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_dir(folder: str | os.PathLike) -> None:
    """Sync a folder's entries (after a rename or a new file in it), where the OS supports it:
    a no-op on Windows and on file systems that refuse to open or sync a folder."""
    if os.name == "nt" or not hasattr(os, "O_DIRECTORY"):
        return
    try:
        fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    except OSError as e:
        if e.errno in _NO_SYNC_ERRNOS:
            return
        raise
    try:
        os.fsync(fd)
    except OSError as e:
        if e.errno not in _NO_SYNC_ERRNOS:
            raise
    finally:
        os.close(fd)


_FULL_ERRNOS = (errno.ENOSPC, errno.EFBIG, errno.EDQUOT)


def write_error(path: Path, e: OSError) -> OSError:
    """``e`` reworded to name ``path`` and, for a full disk, say so: a short write of numpy's
    ``tofile`` says only "2880 requested and 688 written", with no errno."""
    import shutil

    reason = e.strerror or str(e)
    if str(path) in reason:
        return e
    full = e.errno in _FULL_ERRNOS or (e.errno is None and "requested and" in str(e))
    msg = f"{path}: cannot write ({reason})"
    if full:
        try:
            free = f"; {shutil.disk_usage(path.parent).free} bytes free there"
        except OSError:
            free = ""
        msg += f": the disk is full or a file-size limit was reached{free}; the previous file is kept"
    err = (type(e) if type(e).__module__ == "builtins" else OSError)(msg)  # PermissionError stays one
    err.errno = e.errno if e.errno is not None else (errno.ENOSPC if full else None)
    return err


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


def write_png(path: str | os.PathLike, image) -> None:
    """Atomic PNG write of a ``uint8`` image ``[H, W, 3]`` (or ``[H, W]``, ``[H, W, 4]``)."""
    from PIL import Image

    with atomic_write(path) as tmp:
        Image.fromarray(image).save(tmp, format="PNG")


NPZ_MAX_RATIO = 1100
"""Deflate cannot expand data more than ~1032x: an array that would need more is a lie of its header."""


class NpzArrays(dict):
    """The arrays of an npz file (``{name: array}``), with ``files`` and a context manager, so that it
    stands in for ``np.load``'s ``NpzFile`` (the archive is already closed)."""

    @property
    def files(self) -> list[str]:
        return list(self)

    def __enter__(self) -> "NpzArrays":
        return self

    def __exit__(self, *exc) -> None:
        return None


def read_npz(path: str | os.PathLike, error=ValueError, what: str = "npz") -> NpzArrays:
    """Every array of an npz archive, with memory bounded by the file and every failure as
    ``error(message)`` (an exception class or factory), the message starting with the path.

    ``np.load`` allocates what an array's ``.npy`` header declares before reading the data, so one
    edited header (``'shape': (10**12,)``) asks for terabytes; and it raises half a dozen exception types
    (``BadZipFile``, ``NotImplementedError``, ``tokenize.TokenError``, ``EOFError`` ...) for damaged
    archives. Here each member is decompressed first (``zipfile`` checks its CRC; the size is bounded by
    the compressed size), its header parsed, and the data must fill exactly what the header declares.
    Object arrays (pickles) are refused. A plain ``.npy`` file is not an npz and is refused too.
    """
    import io
    import zipfile

    import numpy as np

    path = Path(path)

    def fail(msg: str) -> Exception:
        return error(f"{path}: {msg}")

    try:
        size = path.stat().st_size
        zf = zipfile.ZipFile(path)
    except FileNotFoundError:
        raise fail(f"no such {what} file") from None
    except IsADirectoryError:
        raise fail(f"is a directory, not a {what} file") from None
    except Exception as e:  # parsing untrusted bytes: BadZipFile, EOFError, NotImplementedError ("zip file version
        # 10.9" of a damaged directory entry), struct errors ... all mean the same to the caller
        raise fail(f"not a readable {what} (not a zip archive: truncated, corrupt or another format; "
                   f"{type(e).__name__}: {e})") from None
    out = NpzArrays()
    with zf:
        for info in zf.infolist():
            name = info.filename
            if not name.endswith(".npy"):
                continue
            key = name[:-4]
            bound = info.compress_size * (1 if info.compress_type == zipfile.ZIP_STORED else NPZ_MAX_RATIO)
            if info.compress_size > size or info.file_size > bound:
                raise fail(f"damaged {what}: member {name!r} declares {info.file_size} bytes in {info.compress_size} "
                           f"compressed bytes of a {size}-byte file")
            try:
                raw = zf.read(info)
            except Exception as e:  # BadZipFile (CRC), NotImplementedError (compression), zlib.error, EOFError
                raise fail(f"damaged {what}: cannot read member {name!r} ({type(e).__name__}: {e})") from None
            f = io.BytesIO(raw)
            try:
                version = np.lib.format.read_magic(f)
                if version not in ((1, 0), (2, 0)):
                    raise ValueError(f".npy format version {version} (1.0 and 2.0 are read)")
                read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                               else np.lib.format.read_array_header_2_0)
                shape, fortran, dtype = read_header(f, max_header_size=10000)
            except Exception as e:  # ValueError, SyntaxError, tokenize.TokenError ... of a damaged header
                raise fail(f"damaged {what}: array {key!r} has an unreadable .npy header "
                           f"({type(e).__name__}: {e})") from None
            if dtype.hasobject:
                raise fail(f"array {key!r} holds Python objects (pickled data), which are never loaded")
            count = math.prod(shape)
            data = memoryview(raw)[f.tell():]
            if count * dtype.itemsize != len(data):
                raise fail(f"damaged {what}: array {key!r} declares shape {list(shape)} of {dtype} "
                           f"({count * dtype.itemsize} bytes) but holds {len(data)} bytes")
            try:
                a = np.frombuffer(data, dtype=dtype, count=count) if count else np.empty(0, dtype)
                a = a.reshape(shape[::-1]).transpose() if fortran else a.reshape(shape)
            except (ValueError, TypeError) as e:
                raise fail(f"damaged {what}: array {key!r}: {e}") from None
            out[key] = a.copy()  # writable, and independent of the archive's bytes
    return out
