"""Faults: ``kill -9`` at random moments of ``dgh animate``, ``dgh dataset geometry`` and ``dgh train coarse``,
and a full disk (a file-size limit, ``RLIMIT_FSIZE``, in the child).

After a kill, every visible file of the output folder is complete (it reads back with the project's readers;
``atomic_write`` temporaries are hidden dot-files, which may be left behind), and rerunning the same command
ends with the outputs of an uninterrupted run (the dataset and the trainer resume; animate starts over).
A write that fails for lack of space gives one clear error line and leaves the previous files untouched.

The kill moment: after the command's first output appears (startup is most of a toy run), plus a seeded
random delay. Short versions here (one kill each); ``DGH_FAULTS_LONG=1`` runs several kills (slow).
"""
from __future__ import annotations

import json
import os
import random
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
DGH = [sys.executable, "-m", "dgh_avatar.cli"]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}
LONG = os.environ.get("DGH_FAULTS_LONG") == "1"
TIMEOUT = 900  # seconds for one toy command on a busy 2-core machine

ANIMATE = ["animate", "--model", "rigid", "--strands", "60", "--body-gaussians", "1500", "--frames", "8",
           "--no-video", "--no-preview", "--seed", "1"]
DATASET = ["dataset", "geometry", "--preset", "toy", "--style", "short", "--strands", "20", "--vertices", "6",
           "--sequences", "4", "--frames", "4", "--test-fraction", "0.25", "--quiet", "--seed", "2"]
TRAIN = ["train", "coarse", "--data", "synthetic", "--preset", "toy", "--steps", "40", "--points", "256",
         "--save-every", "5", "--seed", "3", "--threads", "1", "--quiet"]


def run(args: list[str], **kw) -> subprocess.CompletedProcess:
    return subprocess.run(DGH + args, cwd=REPO, env=ENV, capture_output=True, text=True, timeout=TIMEOUT, **kw)


def visible(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("*") if p.is_file() and not p.name.startswith("."))


def check_complete(root: Path) -> None:
    """Every visible file reads back whole; hidden leftovers are atomic_write temporaries only."""
    import torch

    from dgh_avatar.adapters.ply import read_ply
    from dgh_avatar.io_utils import read_npz

    for p in visible(root):
        if p.suffix == ".ply":
            read_ply(p)
        elif p.suffix == ".npz":
            read_npz(p)
        elif p.suffix == ".json":
            json.loads(p.read_text())
        elif p.suffix == ".jsonl":
            for line in p.read_text().splitlines():
                json.loads(line)
        elif p.suffix == ".pt":
            torch.load(p, weights_only=True)
    for p in root.rglob(".*"):
        assert ".tmp" in p.name, f"unexpected hidden file {p}"


def kill_at_random_moment(args: list[str], out: Path, started, rng: random.Random, max_delay: float) -> int:
    """Start ``dgh args``, wait until ``started(out)`` (its first output), sleep a random moment, SIGKILL."""
    proc = subprocess.Popen(DGH + args, cwd=REPO, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t0 = time.time()
    while proc.poll() is None and not started(out) and time.time() - t0 < TIMEOUT:
        time.sleep(0.02)
    time.sleep(rng.uniform(0.0, max_delay))
    if proc.poll() is None:
        proc.send_signal(signal.SIGKILL)
    return proc.wait(timeout=60)


TIMINGS = {"seconds"}
"""Arrays that hold wall-clock timings (a shard's simulation time): not part of the result."""


def same_arrays(a: Path, b: Path) -> None:
    from dgh_avatar.io_utils import read_npz

    za, zb = read_npz(a), read_npz(b)
    assert sorted(za) == sorted(zb), (a, sorted(za), sorted(zb))
    for k in sorted(set(za) - TIMINGS):
        assert np.array_equal(za[k], zb[k]), (a, k)


# ---------------------------------------------------------------------- dgh animate
@pytest.fixture(scope="module")
def animate_ref(tmp_path_factory):
    out = tmp_path_factory.mktemp("animate") / "ref"
    r = run(ANIMATE + ["--out", str(out)])
    assert r.returncode == 0, r.stderr
    return out


def _frames_started(out: Path) -> bool:
    return any(out.glob("frame_*.ply"))


def _same_animation(ref: Path, out: Path) -> None:
    frames = sorted(p.name for p in ref.glob("frame_*.ply"))
    assert frames == sorted(p.name for p in out.glob("frame_*.ply")) and len(frames) == 8
    for name in frames:
        assert (ref / name).read_bytes() == (out / name).read_bytes(), name
    same_arrays(ref / "strands_hair.npz", out / "strands_hair.npz")


@pytest.mark.parametrize("seed", [0] + ([1, 2, 3, 4] if LONG else []))
def test_kill9_animate_then_rerun(animate_ref, tmp_path, seed):
    out = tmp_path / "out"
    kill_at_random_moment(ANIMATE + ["--out", str(out)], out, _frames_started, random.Random(seed), 3.0)
    check_complete(out)
    r = run(ANIMATE + ["--out", str(out)])
    assert r.returncode == 0, r.stderr
    check_complete(out)
    _same_animation(animate_ref, out)


def _fsize_limit(nbytes: int):
    def limit():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG, as on a full disk
        resource.setrlimit(resource.RLIMIT_FSIZE, (nbytes, nbytes))
    return limit


def test_full_disk_animate_keeps_the_previous_frames(animate_ref, tmp_path):
    import shutil

    out = tmp_path / "out"
    shutil.copytree(animate_ref, out)
    before = {p.name: p.read_bytes() for p in visible(out)}
    # frames are ~200 KB: the first frame's write fails; a different seed would change every frame
    r = run(ANIMATE[:-1] + ["2", "--out", str(out)], preexec_fn=_fsize_limit(50_000))
    assert r.returncode != 0
    err = r.stderr.strip()
    assert "Traceback" not in err, err[-2000:]
    # one line naming the file and the cause (it said only "2880 requested and 688 written" before)
    assert "disk is full" in err and str(out / "frame_00000.ply") in err, err[-2000:]
    assert {p.name: p.read_bytes() for p in visible(out)} == before
    check_complete(out)


WRITE_CODE = """
import resource, signal, sys
import numpy as np
from pathlib import Path
from dgh_avatar.io_utils import atomic_write
p = Path(sys.argv[1])
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
resource.setrlimit(resource.RLIMIT_FSIZE, (4096, 4096))
try:
    with atomic_write(p) as tmp:
        if sys.argv[2] == "numpy":
            np.zeros(10000).tofile(str(tmp))
        else:
            with open(tmp, "wb") as f:
                f.write(b"x" * 100000)
except OSError as e:
    print(e)
    sys.exit(3)
"""


@pytest.mark.parametrize("how", ["numpy", "python"])
def test_atomic_write_on_a_full_disk(tmp_path, how):
    p = tmp_path / "f.bin"
    p.write_bytes(b"previous")
    r = subprocess.run([sys.executable, "-c", WRITE_CODE, str(p), how], capture_output=True, text=True, timeout=TIMEOUT)
    assert r.returncode == 3, r.stderr
    assert str(p) in r.stdout and "disk is full" in r.stdout, r.stdout
    assert p.read_bytes() == b"previous" and sorted(x.name for x in tmp_path.iterdir()) == ["f.bin"]


# ---------------------------------------------------------------------- dgh dataset geometry
def test_kill9_dataset_geometry_then_resume(tmp_path):
    ref, out = tmp_path / "ref", tmp_path / "out"
    r = run(DATASET + ["--out", str(ref)])
    assert r.returncode == 0, r.stderr
    kill_at_random_moment(DATASET + ["--out", str(out)], out,
                          lambda o: (o / "sequences").is_dir() or (o / "canonical.npz").exists(), random.Random(5), 4.0)
    check_complete(out)
    r = run(DATASET + ["--out", str(out), "--resume"])
    assert r.returncode == 0, r.stderr
    check_complete(out)
    shards = sorted(p.relative_to(ref) for p in ref.glob("sequences/*.npz"))
    assert len(shards) == 4 and shards == sorted(p.relative_to(out) for p in out.glob("sequences/*.npz"))
    for s in shards:
        same_arrays(ref / s, out / s)
    same_arrays(ref / "canonical.npz", out / "canonical.npz")
    assert json.loads((out / "manifest.json").read_text())["complete"]


# ---------------------------------------------------------------------- dgh train coarse
def test_kill9_train_coarse_then_resume(tmp_path):
    import torch

    ref, out = tmp_path / "ref.pt", tmp_path / "run.pt"
    r = run(TRAIN + ["--out", str(ref)])
    assert r.returncode == 0, r.stderr
    log = out.with_suffix(".metrics.jsonl")
    kill_at_random_moment(TRAIN + ["--out", str(out)], out,
                          lambda o: log.exists() and len(log.read_text().splitlines()) >= 6, random.Random(7), 2.0)
    check_complete(tmp_path)
    r = run(TRAIN + ["--out", str(out)])  # resumes from the last saved checkpoint
    assert r.returncode == 0, r.stderr
    a, b = torch.load(ref, weights_only=True), torch.load(out, weights_only=True)
    assert a["step"] == b["step"] == 40
    for k, t in a["model"].items():
        assert torch.equal(t, b["model"][k]), k
