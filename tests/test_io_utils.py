"""Atomic writes: the file appears whole or not at all, with a normal file's permissions."""
import os
import stat

import numpy as np
import pytest

from dgh_avatar.io_utils import atomic_write


def _umask() -> int:
    m = os.umask(0)
    os.umask(m)
    return m


@pytest.mark.parametrize("umask", [0o022, 0o077])
def test_atomic_write_gives_the_permissions_of_a_normally_created_file(tmp_path, umask):
    old = os.umask(umask)
    try:
        target = tmp_path / "out.npz"
        with atomic_write(target) as tmp:
            np.savez(tmp, a=np.arange(3))
        plain = tmp_path / "plain.txt"
        plain.write_text("x")
        assert stat.S_IMODE(target.stat().st_mode) == stat.S_IMODE(plain.stat().st_mode) == 0o666 & ~umask
    finally:
        os.umask(old)
    assert _umask() == old


def test_atomic_write_keeps_the_old_file_when_the_writer_fails(tmp_path):
    target = tmp_path / "a.txt"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_write(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("writer died")
    assert target.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["a.txt"]


def test_write_ply_output_is_readable_by_others(tmp_path):
    from dgh_avatar.adapters import write_ply
    from dgh_avatar.toy import toy_body_gaussians

    old = os.umask(0o022)
    try:
        write_ply(tmp_path / "a.ply", toy_body_gaussians(count=100))
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "a.ply").stat().st_mode) == 0o644


def test_remove_stale_temporaries_finds_a_killed_writers_files_at_any_depth(tmp_path):
    from dgh_avatar.io_utils import atomic_write, remove_stale_temporaries

    (tmp_path / "a" / "b").mkdir(parents=True)
    open_writes = [atomic_write(folder / "img.png") for folder in (tmp_path, tmp_path / "a" / "b")]
    for cm in open_writes:  # kept referenced: a collected generator would clean up as a killed process cannot
        cm.__enter__().write_bytes(b"partial")
    (tmp_path / "a" / "keep.png").write_bytes(b"x")
    (tmp_path / "a" / ".hidden").write_bytes(b"y")
    assert remove_stale_temporaries(tmp_path) == 2
    left = sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*") if p.is_file())
    assert left == ["a/.hidden", "a/keep.png"]
    assert remove_stale_temporaries(tmp_path / "missing") == 0
