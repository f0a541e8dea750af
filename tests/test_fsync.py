"""atomic_write's durability: the temporary is synced before the rename, the folder after it."""
from __future__ import annotations

import errno
import os
import sys

import pytest

from dgh_avatar import io_utils
from dgh_avatar.io_utils import atomic_write

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/self/fd to name synced files")


@pytest.fixture
def calls(monkeypatch):
    """Every os.fsync (the path its descriptor names) and os.replace, in order."""
    seen = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        seen.append(("fsync", os.readlink(f"/proc/self/fd/{fd}")))
        return real_fsync(fd)

    def replace(a, b):
        seen.append(("replace", os.fspath(a), os.fspath(b)))
        return real_replace(a, b)

    monkeypatch.setattr(io_utils.os, "fsync", fsync)
    monkeypatch.setattr(io_utils.os, "replace", replace)
    return seen


def test_the_temporary_is_synced_before_the_rename_and_the_folder_after(tmp_path, calls):
    target = tmp_path / "frame.ply"
    with atomic_write(target) as tmp:
        tmp.write_bytes(b"data")
    assert [c[0] for c in calls] == ["fsync", "replace", "fsync"], calls
    assert calls[0][1] == calls[1][1] != str(target)  # the temporary's data, then the rename
    assert calls[1][2] == str(target)
    assert calls[2][1] == str(tmp_path)  # the folder's entry
    assert target.read_bytes() == b"data"


def test_fsync_false_syncs_nothing(tmp_path, calls):
    with atomic_write(tmp_path / "a.txt", fsync=False) as tmp:
        tmp.write_text("x")
    assert [c[0] for c in calls] == ["replace"]


def test_a_failed_sync_is_a_failed_write_and_keeps_the_previous_file(tmp_path, monkeypatch):
    target = tmp_path / "a.txt"
    target.write_text("old")

    def eio(fd):
        raise OSError(errno.EIO, "Input/output error")

    monkeypatch.setattr(io_utils.os, "fsync", eio)
    with pytest.raises(OSError) as ei:
        with atomic_write(target) as tmp:
            tmp.write_text("new")
    assert str(target) in str(ei.value) and "Input/output error" in str(ei.value)
    assert target.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["a.txt"]


def test_a_folder_that_cannot_be_synced_is_not_an_error(tmp_path, monkeypatch):
    real = os.fsync

    def no_dirs(fd):
        if os.path.isdir(os.readlink(f"/proc/self/fd/{fd}")):
            raise OSError(errno.EINVAL, "Invalid argument")  # as some FUSE and network file systems do
        return real(fd)

    monkeypatch.setattr(io_utils.os, "fsync", no_dirs)
    with atomic_write(tmp_path / "a.txt") as tmp:
        tmp.write_text("new")
    assert (tmp_path / "a.txt").read_text() == "new"
