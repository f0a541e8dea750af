"""Every writing command says, before it writes, how much it will write and how long it will take
(dgh_avatar/announce.py), and prints a first line before its heavy imports.

The in-process tests run ``dgh_avatar.cli.main(argv)`` on small inputs with stderr replaced by a
recorder that notes, at every write, whether the output exists yet; they check that the ``will
write`` line came while nothing of the output was on disk, and that the size it states is within 2x
of the bytes the command then wrote. The subprocess test checks that the first stderr line of each
command comes while torch is not imported yet. No wall-clock asserts.
"""
from __future__ import annotations

import io
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dgh_avatar.announce import npz_bytes, plan_line, sample_cost
from dgh_avatar.cli import main

REPO = Path(__file__).resolve().parents[1]
UNITS = {"B": 1, "kB": 1e3, "MB": 1e6, "GB": 1e9, "TB": 1e12}


class Recorder(io.TextIOBase):
    """A stderr that remembers each write and whether ``out`` existed (with any bytes) at that moment."""

    def __init__(self, out: Path):
        self.out, self.writes = out, []

    def write(self, text: str) -> int:
        self.writes.append((text, _bytes(self.out)))
        return len(text)

    def isatty(self) -> bool:
        return False

    def lines(self) -> list[tuple[str, int]]:
        out = []
        for text, nbytes in self.writes:
            for ln in text.replace("\r", "\n").split("\n"):
                if ln.strip():
                    out.append((ln, nbytes))
        return out


def _bytes(p: Path) -> int:
    if p.is_file():
        return p.stat().st_size
    if p.is_dir():
        return sum(f.stat().st_size for f in p.rglob("*") if f.is_file())
    return -1  # not there


def record(argv: list[str], out: Path) -> tuple[int, list[tuple[str, int]]]:
    """``main(argv)`` with stderr recorded (see :class:`Recorder`) -> (exit status, stderr lines)."""
    rec = Recorder(out)
    old, sys.stderr = sys.stderr, rec
    try:
        rc = main(argv)
    finally:
        sys.stderr = old
    return rc, rec.lines()


def stated_bytes(line: str) -> float:
    m = re.search(r"will write .+?: (?:about )?([\d.]+) (B|kB|MB|GB|TB)\b", line)
    assert m, line
    return float(m.group(1)) * UNITS[m.group(2)]


def exact_bytes(line: str) -> int:
    m = re.search(r"exactly ([\d,]+) bytes", line)
    assert m, line
    return int(m.group(1).replace(",", ""))


def check_announced(rc: int, lines, out: Path, command: str, written: int | None = None) -> str:
    """The command succeeded; its first line is a stage line written before the output existed; the
    ``will write`` line came before any byte of the output and states a size within 2x of it."""
    assert rc == 0, lines[-5:]
    assert lines and lines[0][0].startswith(f"dgh {command.split()[0]}") and lines[0][1] <= 0, lines[:3]
    plan = [(ln, b) for ln, b in lines if "will write" in ln]
    assert len(plan) == 1, [ln for ln, _ in lines]
    line, before = plan[0]
    assert line.startswith(f"dgh {command}: will write"), line
    assert before <= 0, f"{before} bytes of {out} were written before: {line}"  # -1: absent, 0: empty folder
    written = _bytes(out) if written is None else written
    stated = stated_bytes(line)
    assert 0.5 <= stated / written <= 2.0, (stated, written, line)
    return line


# ---------------------------------------------------------------- the helpers
def test_npz_bytes_is_exact_for_arrays_and_shapes(tmp_path):
    arrays = {"positions": np.zeros((7, 30, 8, 3), np.float32), "fps": np.float64(30), "name": np.asarray("abc"),
              "m": np.zeros((7, 4, 4)), "ids": np.arange(5)}
    p = tmp_path / "a.npz"
    np.savez(p, **arrays)
    assert npz_bytes(arrays) == p.stat().st_size
    shapes = {k: (np.shape(v), np.asarray(v).dtype) for k, v in arrays.items()}
    assert npz_bytes(shapes) == p.stat().st_size


def test_sample_cost_fits_fixed_and_per_unit_bytes(tmp_path):
    def write(path: Path, n: int) -> None:  # a 100-byte header + 12 bytes a unit
        path.write_bytes(b"h" * 100 + b"x" * (12 * n))

    c = sample_cost(write, ".bin", 1000, 10, 40)
    assert c.bytes_per_unit == pytest.approx(12) and c.nbytes == 100 + 12 * 1000


def test_plan_line_states_size_and_time():
    line = plan_line("dgh x", "out", 2_500_000, exact=True, detail="3 frames", units=40, unit="frame",
                     unit_seconds=1.5, measured="measured")
    assert line == ("dgh x: will write out: 2.5 MB (exactly 2,500,000 bytes; 3 frames); one frame took 1.5 s here (measured), so about "
                    "1 min 00 s for 40 frames on this machine")
    assert "about 30 s for up to 20 frames on 2 workers" in plan_line("dgh x", "o", 10, units=20, unit_seconds=3.0,
                                                                      parallel=2, at_most=True)


# ---------------------------------------------------------------- the commands
def test_simulate_announces_before_writing_and_timing_does_not_change_the_result(tmp_path):
    out = tmp_path / "seq.npz"
    argv = ["simulate", "--strands", "30", "--vertices", "6", "--frames", "5", "--settle-frames", "4", "--quiet",
            "--out", str(out)]
    rc, lines = record(argv, out)
    line = check_announced(rc, lines, out, "simulate")
    assert exact_bytes(line) == out.stat().st_size
    assert "so about" in line and "up to 8 frames" in line  # 4 settling frames at most + 4 steps
    # the timed step before settling must not change what is simulated
    from dgh_avatar.motion import random_motion
    from dgh_avatar.sim.collider import BodyCollider
    from dgh_avatar.sim.config import SimConfig
    from dgh_avatar.sim.simulator import HairSimulator
    from dgh_avatar.toy import make_groom, toy_body

    sim = HairSimulator(make_groom("straight", 30, 6, seed=0), BodyCollider.from_body(toy_body(), voxel_size=0.004),
                        SimConfig())
    settled = sim.settle(frames=4)
    ref = sim.simulate(random_motion(5, fps=30.0, seed=0), progress=False, settled=settled)
    with np.load(out) as z:
        np.testing.assert_array_equal(z["positions"], ref.positions)


@pytest.fixture(scope="module")
def geometry(tmp_path_factory):
    out = tmp_path_factory.mktemp("geo") / "data"
    return (out,) + record(["dataset", "geometry", "--sequences", "3", "--frames", "5", "--strands", "24", "--vertices",
                            "6", "--quiet", "--out", str(out)], out)


def test_dataset_geometry_announces_before_the_first_file(geometry):
    out, rc, lines = geometry
    line = check_announced(rc, lines, out, "dataset geometry")
    assert "3 of 3 sequences" in line and "measured while settling" in line and "12 frames" in line


def test_dataset_geometry_resume_announces_what_is_left(geometry, tmp_path):
    import shutil

    src = geometry[0]
    out = tmp_path / "data"
    shutil.copytree(src, out)
    shard = sorted((out / "sequences").glob("seq_*.npz"))[-1]
    size = shard.stat().st_size
    shard.unlink()
    rc, lines = record(["dataset", "geometry", "--sequences", "3", "--frames", "5", "--strands",
                                           "24", "--vertices", "6", "--quiet", "--out", str(out)], shard)
    line = check_announced(rc, lines, shard, "dataset geometry", written=size)
    assert "1 of 3 sequences" in line and "resuming" in line


@pytest.fixture(scope="module")
def appearance(tmp_path_factory):
    out = tmp_path_factory.mktemp("app") / "data"
    return (out,) + record(["dataset", "appearance", "--preset", "toy", "--strands", "30", "--vertices", "6", "--source",
                            "rigid", "--resolution", "32", "--frames", "2", "--test-frames", "2", "--out", str(out)], out)


def test_dataset_appearance_announces_before_rendering(appearance):
    out, rc, lines = appearance
    line = check_announced(rc, lines, out, "dataset appearance")
    assert "50 of 50 images" in line  # 2 frames x 24 views + 2 test images


def test_render_announces_pngs_and_video(tmp_path):
    from dgh_avatar.adapters.ply import write_ply
    from dgh_avatar.toy import toy_body_gaussians

    ply = tmp_path / "body.ply"
    write_ply(ply, toy_body_gaussians(count=400, seed=0))
    for out, what in ((tmp_path / "views", "PNG"), (tmp_path / "orbit.mp4", "key frame")):
        rc, lines = record(["render", str(ply), "--orbit", "3", "--resolution", "48", "--out",
                                               str(out)], out)
        line = check_announced(rc, lines, out, "render") if what == "PNG" else None
        if what == "key frame":  # an upper bound: later frames of an MP4 are smaller than the key frame
            assert rc == 0
            line = next(ln for ln, b in lines if "will write" in ln and b == -1)
            assert "at most" in line and _bytes(out) <= stated_bytes(line) * 1.05
        assert "3 image(s) at 48x48" in line and "1 more image" in line


def test_groom_make_and_convert_announce(tmp_path):
    src = tmp_path / "g.npz"
    rc, lines = record(["groom", "make", "--strands", "150", "--vertices", "12", "--out", str(src)], src)
    check_announced(rc, lines, src, "groom make")
    for suffix in (".hair", ".ply", ".data"):
        dst = tmp_path / f"g{suffix}"
        rc, lines = record(["groom", "convert", str(src), str(dst)], dst)
        line = check_announced(rc, lines, dst, "groom convert")
        assert stated_bytes(line) == pytest.approx(dst.stat().st_size, rel=0.02)  # linear formats: nearly exact


def test_motion_make_announces_the_exact_size(tmp_path):
    out = tmp_path / "m.npz"
    rc, lines = record(["motion", "make", "--frames", "25", "--out", str(out)], out)
    line = check_announced(rc, lines, out, "motion make")
    assert exact_bytes(line) == out.stat().st_size


def test_motion_from_bvh_announces_the_exact_size(tmp_path):
    bvh = Path("/work/shared/data/bvh_mixamo_rig_test_freebvh.bvh")
    if not bvh.is_file():
        pytest.skip(f"{bvh}: the shared test data is not here (see /work/shared/data/SOURCES.md)")
    out = tmp_path / "m.npz"
    rc, lines = record(["motion", "from-bvh", str(bvh), "--fps", "10", "--out", str(out)], out)
    assert exact_bytes(check_announced(rc, lines, out, "motion from-bvh")) == out.stat().st_size


@pytest.fixture(scope="module")
def coarse(geometry, tmp_path_factory):
    out = tmp_path_factory.mktemp("ck") / "coarse.pt"
    return (out,) + record(["train", "coarse", "--data", str(geometry[0]), "--preset", "toy", "--steps", "3", "--quiet",
                            "--out", str(out)], out)


def _run_files(ckpt: Path) -> int:
    return sum(f.stat().st_size for f in ckpt.parent.iterdir() if f.name.startswith(ckpt.stem) and f.is_file())


def test_train_coarse_announces_the_checkpoint_before_saving_it(coarse):
    out, rc, lines = coarse
    line = check_announced(rc, lines, out, "train coarse", written=_run_files(out))
    assert "step 2, measured" in line and "1 more step" in line


def test_train_fine_announces(coarse, geometry, tmp_path):
    out = tmp_path / "fine.pt"
    rc, lines = record(["train", "fine", "--data", str(geometry[0]), "--preset", "toy", "--steps",
                                           "3", "--coarse", str(coarse[0]), "--quiet", "--out", str(out)], out)
    check_announced(rc, lines, out, "train fine", written=_run_files(out))


def test_train_and_eval_appearance_announce(appearance, tmp_path):
    ck = tmp_path / "app.pt"
    rc, lines = record(["train", "appearance", "--data", str(appearance[0]), "--preset", "toy",
                                           "--steps", "3", "--no-lpips", "--quiet", "--out", str(ck)], ck)
    check_announced(rc, lines, ck, "train appearance", written=_run_files(ck))
    out = tmp_path / "eval"
    rc, lines = record(["eval", "appearance", "--data", str(appearance[0]), "--full", str(ck),
                                           "--max-images", "2", "--quiet", "--out", str(out)], out)
    line = check_announced(rc, lines, out, "eval appearance")
    assert exact_bytes(line) == _bytes(out)


def test_eval_deformation_announces_its_reports(coarse, geometry, tmp_path):
    out = tmp_path / "eval"
    rc, lines = record(["eval", "deformation", "--data", str(geometry[0]), "--coarse",
                                           str(coarse[0]), "--quiet", "--out", str(out)], out)
    line = check_announced(rc, lines, out, "eval deformation")
    assert "deformation.json" in line and exact_bytes(line) == _bytes(out)


def test_avatar_voxelize_announces_the_exact_size(tmp_path):
    from dgh_avatar.adapters.ply import write_ply
    from dgh_avatar.toy import toy_body_gaussians

    ply = tmp_path / "body.ply"
    write_ply(ply, toy_body_gaussians(count=3000, seed=0))
    out = tmp_path / "vol.npz"
    rc, lines = record(["avatar", "voxelize", str(ply), "--up=+y", "--front=+z", "--scale", "1",
                                           "--voxel-size", "0.02", "--force", "--out", str(out)], out)
    line = check_announced(rc, lines, out, "avatar voxelize")
    assert exact_bytes(line) == out.stat().st_size


# ---------------------------------------------------------------- the first line comes before torch
FIRST_LINE = r"""
import os, sys
class First:
    def write(self, text):
        if text.strip():
            sys.__stdout__.write(repr((text.strip().splitlines()[0], "torch" in sys.modules)) + "\n")
            sys.__stdout__.flush()
            os._exit(0)
        return len(text)
    def flush(self):
        pass
    def isatty(self):
        return False
sys.stderr = First()
from dgh_avatar.cli import main
main(sys.argv[1:])
sys.__stdout__.write("no stderr line\n")
"""

WRITERS = [
    (["simulate", "--out", "x.npz"], "dgh simulate"),
    (["dataset", "geometry", "--out", "d"], "dgh dataset"),
    (["dataset", "appearance", "--out", "d"], "dgh dataset"),
    (["render", "IN", "--out", "x.png"], "dgh render"),
    (["groom", "make", "--out", "g.npz"], "dgh groom"),
    (["groom", "convert", "IN", "g.hair"], "dgh groom"),
    (["motion", "make", "--out", "m.npz"], "dgh motion"),
    (["motion", "from-bvh", "IN", "--out", "m.npz"], "dgh motion"),
    (["train", "coarse", "--data", "synthetic", "--out", "c.pt"], "dgh train"),
    (["train", "appearance", "--data", "d", "--out", "a.pt"], "dgh train"),
    (["eval", "deformation", "--data", "synthetic", "--coarse", "c.pt"], "dgh eval"),
    (["eval", "dynamics"], "dgh eval"),
    (["avatar", "voxelize", "IN", "--out", "v.npz"], "dgh avatar"),
    (["animate", "--out", "o"], "dgh animate"),
    (["demo", "--out", "o"], "dgh demo"),
]


@pytest.mark.parametrize("argv,prefix", WRITERS, ids=[" ".join(w[0][:2]) for w in WRITERS])
def test_first_line_comes_before_torch_is_imported(tmp_path, argv, prefix):
    inp = tmp_path / "in.ply"
    inp.write_bytes(b"")  # exists: the command gets past the missing-input check (it stops at the first line)
    argv = [str(inp) if x == "IN" else x for x in argv]
    r = subprocess.run([sys.executable, "-c", FIRST_LINE] + argv, cwd=tmp_path, capture_output=True, text=True,
                       timeout=300)
    first, torch_loaded = eval(r.stdout.strip().splitlines()[-1])  # noqa: S307 (our own repr)
    assert first.startswith(prefix) and first.endswith("..."), first
    assert not torch_loaded, first


def test_progress_lines_only_on_rank_zero_of_a_torchrun_launch(monkeypatch, capsys):
    from dgh_avatar.announce import say
    from dgh_avatar.progress import Stage

    for rank, shown in (("0", True), ("1", False), ("3", False)):
        monkeypatch.setenv("RANK", rank)
        with Stage("dgh train coarse", "reading the training data"):
            pass
        say("dgh train coarse: will write c.pt: about 2 MB")
        err = capsys.readouterr().err
        assert ("reading the training data" in err and "will write c.pt" in err) == shown, (rank, err)
        assert shown or err == ""
    monkeypatch.delenv("RANK")
    with Stage("dgh demo", "loading"):
        pass
    assert "dgh demo: loading" in capsys.readouterr().err
