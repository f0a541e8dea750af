"""``kill -9`` inside every stage of ``dgh fit`` (tiny preset), and the torchrun training stages.

Known answer: an uninterrupted run of the same command. One folder is killed with SIGKILL once
inside each of the ten stages in turn (the moment: when the previous stage's done-marker appears,
plus a seeded random share of that stage's duration in the reference run), rerun after every kill,
and finally run to the end. Every visible file is complete after each kill
(tests/test_faults.check_complete), and the end result equals the uninterrupted run's: weights
bitwise, npz arrays equal apart from timing fields, the avatar PLY and every rendered image byte
for byte, the held-out L2 values equal. ``DGH_FAULTS_LONG=1`` runs three more seeds.
"""
from __future__ import annotations

import json
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from test_faults import ENV, LONG, REPO, TIMEOUT, check_complete, same_arrays
from test_fit import inputs  # noqa: F401  (the fixture: toy avatar PLY + 200-strand curly groom)

DGH = [sys.executable, "-m", "dgh_avatar.cli"]
FIT = ["fit", "--preset", "tiny", "--up", "+y", "--front", "+z", "--scale", "1", "--pivot", "0,1.5,0", "--quiet"]


def _args(inputs: Path, out: Path, *extra: str) -> list[str]:
    return FIT + ["--avatar", str(inputs / "avatar.ply"), "--groom", str(inputs / "curly.data"), "--out", str(out), *extra]


def _run(args: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run(DGH + args, cwd=REPO, env=ENV, capture_output=True, text=True, timeout=TIMEOUT)


@pytest.fixture(scope="module")
def reference(inputs, tmp_path_factory):
    out = tmp_path_factory.mktemp("fit_fault_ref") / "model"
    r = _run(_args(inputs, out))
    assert r.returncode == 0, r.stdout + r.stderr
    return out


def _markers(out: Path) -> set[str]:
    return {p.stem for p in (out / "work" / "done").glob("*.json")} if (out / "work" / "done").is_dir() else set()


def _weights(path: Path) -> dict:
    ck = torch.load(path, map_location="cpu", weights_only=True)
    return ck.get("model", ck.get("state"))


def _same_state(a: dict, b: dict, where: str) -> None:
    """Tensors bitwise, other values equal, nested dicts (the latent model's ``flow``) alike."""
    assert a.keys() == b.keys(), where
    for k in a:
        if isinstance(a[k], dict):
            _same_state(a[k], b[k], f"{where}/{k}")
        elif isinstance(a[k], torch.Tensor):
            assert torch.equal(a[k], b[k]), (where, k)
        else:
            assert a[k] == b[k], (where, k)


def same_fit(ref: Path, out: Path) -> None:
    """The end result of two fits of the same command: bitwise / array-equal apart from timings."""
    for name in ("coarse.pt", "fine.pt", "appearance.pt", "fast.pt"):
        _same_state(_weights(ref / name), _weights(out / name), name)
    for rel in ("groom.npz", "collider.npz", "work/avatar_sdf.npz", "work/data/canonical.npz"):
        same_arrays(ref / rel, out / rel)
    for shard in sorted((ref / "work" / "data" / "sequences").glob("*.npz")):
        same_arrays(shard, out / "work" / "data" / "sequences" / shard.name)
    for rel in ("body.ply", "work/avatar.ply", "work/preview_baked_hair.png"):
        assert (ref / rel).read_bytes() == (out / rel).read_bytes(), rel
    imgs = sorted(p.relative_to(ref) for p in (ref / "work" / "appearance_data").rglob("*.png"))
    assert imgs and imgs == sorted(p.relative_to(out) for p in (out / "work" / "appearance_data").rglob("*.png"))
    for rel in imgs:
        assert (ref / rel).read_bytes() == (out / rel).read_bytes(), rel
    ea = json.loads((ref / "eval.json").read_text())["methods"]
    eb = json.loads((out / "eval.json").read_text())["methods"]
    assert {m: v["l2"] for m, v in ea.items()} == {m: v["l2"] for m, v in eb.items()}
    ma, mb = (json.loads((d / "manifest.json").read_text()) for d in (ref, out))
    assert ma["default_model"] == mb["default_model"] and ma["eval"]["best_over_rigid"] == mb["eval"]["best_over_rigid"]


@pytest.mark.slow
@pytest.mark.parametrize("seed", [26] + ([1, 2, 3] if LONG else []))
def test_kill9_inside_every_stage_then_rerun(inputs, reference, tmp_path, seed):
    from dgh_avatar.fit import STAGES

    seconds = {s: json.loads((reference / "work" / "done" / f"{s}.json").read_text())["seconds"] for s in STAGES}
    rng = random.Random(seed)
    out = tmp_path / "model"
    args = _args(inputs, out)
    landed = []
    for i, stage in enumerate(STAGES):
        if stage in _markers(out):  # an earlier kill landed after this stage
            continue
        proc = subprocess.Popen(DGH + args, cwd=REPO, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                                text=True)
        start = f"[{i + 1}/{len(STAGES)}] {stage}: "
        for line in proc.stdout:  # the stage's start line (printed at once, flushed)
            if line.startswith(start) and " done in " not in line:
                break
        time.sleep(rng.uniform(0.05, 0.9) * seconds[stage])
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
        proc.stdout.close()
        rc = proc.wait(timeout=60)
        landed.append((stage, rc, next((s for s in STAGES if s not in _markers(out)), None)))
        check_complete(out)
    print("\nkills (stage, exit code, first stage not done after the kill):", landed)
    assert sum(rc == -signal.SIGKILL for _, rc, _ in landed) >= 5  # most kills landed inside a run
    r = _run(args)
    assert r.returncode == 0, r.stdout + r.stderr
    same_fit(reference, out)


@pytest.mark.slow
def test_nproc2_torchrun_training_stages(inputs, tmp_path):
    """``--nproc 2``: coarse and fine trained by two gloo workers under torch.distributed.run; the
    folder loads and animates, and its checkpoints say they were trained by 2 processes."""
    from dgh_avatar.models.checkpoint import load_checkpoint
    from dgh_avatar.pretrained import load_hair_layer

    out = tmp_path / "model"
    r = _run(_args(inputs, out, "--nproc", "2"))
    assert r.returncode == 0, r.stdout + r.stderr
    assert "2 torchrun workers (gloo)" in r.stdout
    for kind in ("coarse", "fine"):
        ck = load_checkpoint(out / "work" / f"{kind}.pt", kind)
        assert ck["meta"]["world_size"] == 2 and len(ck["rng"]) == 2, kind
    rep = json.loads((out / "fit_report.json").read_text())
    assert rep["cpu_seconds"]["coarse"] > 0  # the workers' CPU time is counted (children of dgh fit)
    ev = rep["eval"]
    assert np.isfinite(ev["coarse_l2"]) and np.isfinite(ev["full_l2"])
    from dgh_avatar.motion import HeadPose

    for model in ("coarse", "learned"):
        layer = load_hair_layer(str(out), model=model)
        layer.reset()
        f = layer.step(HeadPose.from_euler(yaw=10.0, pivot=(0.0, 1.5, 0.0)))
        assert f.strands.shape == (200, 8, 3) and np.isfinite(f.strands).all()
    # the count of workers is part of the settings: a resume with another count is refused
    r1 = _run(_args(inputs, out))
    assert r1.returncode != 0 and "other inputs or settings" in r1.stderr
