"""dgh fit (dgh_avatar.fit): files -> trained hair-layer folder, every stage resumable.

Known answers: the toy avatar written as a PLY and a curly toy groom file; a run cut short in
every stage (as a kill leaves it: outputs of the finished work on disk, no done-marker; training
stopped between steps) and rerun ends with exactly the files of an uninterrupted run.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from dgh_avatar.fit import STAGES, FitConfig, FitError, FitRun, run_fit

AXES = dict(up="+y", front="+z", scale=1.0, pivot=(0.0, 1.5, 0.0))  # the toy avatar's (no estimation needed)


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    from dgh_avatar.adapters.ply import write_ply
    from dgh_avatar.adapters.strands import write_strands
    from dgh_avatar.toy import make_groom, toy_body, toy_body_gaussians

    d = tmp_path_factory.mktemp("fit_inputs")
    body = toy_body()
    write_ply(d / "avatar.ply", toy_body_gaussians(body, 6000, seed=0))
    write_strands(d / "curly.data", make_groom("curly", 200, 16, seed=0, body=body))
    return d


def cfg_for(inputs: Path, out: Path, **kw) -> FitConfig:
    kw = {"preset": "tiny", **AXES, **kw}
    return FitConfig(str(inputs / "avatar.ply"), str(inputs / "curly.data"), str(out), **kw)


def quiet(_msg: str) -> None:
    pass


@pytest.fixture(scope="module")
def reference(inputs, tmp_path_factory):
    out = tmp_path_factory.mktemp("fit_ref") / "model"
    lines: list[str] = []
    report = run_fit(cfg_for(inputs, out), progress=False, message=lines.append)
    return out, report, lines


@pytest.mark.slow
def test_plan_then_a_progress_line_per_stage(reference):
    out, report, lines = reference
    plan = lines[0]
    for i, s in enumerate(STAGES):
        assert f"{i + 1}. {s}" in plan
        assert any(line.startswith(f"[{i + 1}/{len(STAGES)}] {s}: done in") for line in lines)
    assert "estimated time left" in plan and "all left ~" in lines[1]
    assert set(report["seconds"]) == set(STAGES)
    man = json.loads((out / "manifest.json").read_text())
    for f in man["files"].values():
        assert (out / f).is_file(), f
    assert man["guides"] == 24 and man["vertices"] == 8 and man["strands"] == 200


@pytest.mark.slow
def test_the_folder_loads_as_every_layer(reference):
    from dgh_avatar.layer import LayeredAvatar
    from dgh_avatar.motion import HeadPose
    from dgh_avatar.physics_layer import PhysicsHairLayer
    from dgh_avatar.pretrained import PretrainedError, load_hair_layer, load_hair_model

    out, _, _ = reference
    m = load_hair_model(out)
    assert m.canonical.shape == (200, 8, 3) and m.settled_guides.shape == (24, 8, 3)
    np.testing.assert_array_equal(m.canonical[m.guides][:, 0], m.settled_guides[:, 0])  # roots do not move
    body = m.body_cloud()
    pose = HeadPose.from_euler(yaw=15.0, pivot=m.pivot)
    for model in ("auto", "coarse", "fast", "xpbd", "rigid"):
        layer = load_hair_layer(str(out), model=model)
        av = LayeredAvatar(body, {"hair": layer})
        av.reset()
        merged, frames = av.step(pose)
        assert frames["hair"].strands.shape == (200, 8, 3)
        # roots follow the head exactly whatever the model
        np.testing.assert_allclose(frames["hair"].strands[:, 0], pose.apply(m.canonical[:, 0]), atol=2e-5)
        assert len(merged) == len(body) + 200 * 7
    assert isinstance(load_hair_layer(str(out), model="xpbd"), PhysicsHairLayer)
    # the command line takes the folder as it is
    from dgh_avatar.cli import main

    frames = out.parent / "frames"
    assert main(["animate", "--hair", str(out), "--frames", "3", "--no-video", "--no-preview", "--out", str(frames)]) == 0
    rep = json.loads((frames / "report.json").read_text())
    # the learned layer's rendered strands are pushed out of the voxelized body too (not only its guides)
    assert rep["frames"] == 3 and "dgh fit folder" in rep["hair_model"] and rep["metrics"]["penetration"] < 0.01
    # the folder's physics layer: the same groom on the same voxelized body, colliding
    assert main(["animate", "--hair", str(out), "--model", "xpbd", "--frames", "3", "--no-video", "--no-preview",
                 "--out", str(frames / "xpbd")]) == 0
    rep = json.loads((frames / "xpbd" / "report.json").read_text())
    assert rep["hair_model"].startswith("xpbd") and rep["metrics"]["penetration"] < 0.01
    assert main(["animate", "--hair", str(out), "--groom", "x.data", "--out", str(frames)]) == 1  # its own groom
    (out / "broken").mkdir(exist_ok=True)
    (out / "broken" / "manifest.json").write_text("{")
    with pytest.raises(PretrainedError, match="unreadable manifest"):
        load_hair_model(out / "broken")


def test_other_settings_are_refused(inputs, tmp_path):
    out = tmp_path / "model"
    assert run_fit(cfg_for(inputs, out), progress=False, message=quiet, stop_after_stage="avatar") == {
        "stopped_after": "avatar"}
    assert (out / "work" / "done" / "avatar.json").is_file() and (out / "work" / "avatar.ply").is_file()
    with pytest.raises(FitError, match="other inputs or settings"):
        run_fit(cfg_for(inputs, out, seed=1), progress=False, message=quiet)
    with pytest.raises(FitError, match="other inputs or settings"):
        run_fit(cfg_for(inputs, out, overrides={"coarse_steps": 7}), progress=False, message=quiet)
    (tmp_path / "x.txt").write_text("not a fit")
    with pytest.raises(FitError, match="not a dgh fit folder"):
        run_fit(cfg_for(inputs, tmp_path), progress=False, message=quiet)
    with pytest.raises(FitError, match="no such groom file"):
        FitRun(FitConfig(str(inputs / "avatar.ply"), str(inputs / "missing.data"), str(tmp_path / "o")))
    with pytest.raises(FitError, match="unknown preset"):
        FitRun(cfg_for(inputs, tmp_path / "o", preset="huge"))
    with pytest.raises(FitError, match="fast_model must be 'latent' or 'linear'"):
        FitRun(cfg_for(inputs, tmp_path / "o", overrides={"fast_model": "cubic"}))


@pytest.mark.slow
def test_fast_stage_fits_the_latent_model(reference):
    """fast.pt is the latent model (the SDK's default Stage I model) with the fit's meta, read by
    FastHairDynamics; on the motions it was fitted to it is far closer to the simulation than rigid hair."""
    from dgh_avatar.fast import FastHairDynamics, load_fast_checkpoint
    from dgh_avatar.models.latent import FORMAT as LATENT_FORMAT
    from dgh_avatar.train.stage1 import load_geometry_data

    out, _, lines = reference
    assert "train the latent fast model (rank 8, MLP 16) 20 rollout steps x 2" in lines[0]
    train = load_geometry_data(out / "work" / "data", "train")
    ck = load_fast_checkpoint(out / "fast.pt")
    assert ck["format"] == LATENT_FORMAT
    meta = ck["meta"]
    assert meta["groom_hash"] == train.groom_hash and meta["num_vertices"] == 8 and "dgh fit" in meta["made_by"]
    assert meta["bbox_diagonal"] == pytest.approx(train.bbox_diagonal())
    assert {k: meta["config"][k] for k in ("rank", "hidden", "steps", "batch", "ridge")} == {
        "rank": 8, "hidden": 16, "steps": 20, "batch": 2, "ridge": 1e-3}
    assert ck["state"]["has_fine"] and ck["state"]["hidden"] == 16
    assert not (out / "work" / "fast.resume.pt").exists()  # deleted once fast.pt was written
    assert json.loads((out / "work" / "done" / "fast.json").read_text())["model"] == "latent"
    dyn = FastHairDynamics.from_checkpoint(out / "fast.pt", projection="none")
    err, rigid = [], []
    for s in train.sequences:
        gt = np.asarray(s.positions)
        err.append(np.linalg.norm(np.asarray(dyn.run(s.motion())) - gt, axis=-1).mean())
        rigid.append(np.linalg.norm(np.stack([s.pose(t).apply(train.canonical) for t in range(len(s))]) - gt, axis=-1).mean())
    assert np.mean(err) < 0.5 * np.mean(rigid), (err, rigid)
    ev = json.loads((out / "eval.json").read_text())["methods"]
    assert all(np.isfinite(ev[k]["l2"]) and ev[k]["l2"] > 0 for k in ("fast", "fast_projected"))
    assert ev["fast_projected"]["penetration"] <= ev["fast"]["penetration"]


@pytest.mark.slow
def test_fast_stage_linear_model_on_request(inputs, reference, tmp_path):
    """``fast_model="linear"`` still fits the older closed-form model, which FastHairDynamics reads too."""
    import shutil

    from dgh_avatar.fast import FastHairDynamics, load_fast_checkpoint
    from dgh_avatar.fit_stages import stage_fast
    from dgh_avatar.models.fast import FORMAT as LINEAR_FORMAT
    from dgh_avatar.train.stage1 import load_geometry_data

    ref, _, _ = reference
    out = tmp_path / "model"
    shutil.copytree(ref / "work" / "data", out / "work" / "data")
    run = FitRun(cfg_for(inputs, out, overrides={"fast_model": "linear"}), message=quiet, progress=False)
    assert "fit the linear fast model (rank 8, 4 motion frames) in closed form" in run.plan_text()
    info = stage_fast(run)
    assert info["model"] == "linear" and info["rank"] == 8
    ck = load_fast_checkpoint(out / "work" / "fast.pt")
    test = load_geometry_data(out / "work" / "data", "test")
    assert ck["format"] == LINEAR_FORMAT and ck["meta"]["groom_hash"] == test.groom_hash
    pts = FastHairDynamics.from_checkpoint(out / "work" / "fast.pt", projection="none").run(test.sequences[0].motion())
    assert np.shape(pts) == np.shape(test.sequences[0].positions) and np.isfinite(pts).all()


def _weights(path: Path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=True)["model"]


@pytest.mark.slow
def test_every_stage_resumes_to_the_same_result(inputs, reference, tmp_path):
    ref, _, _ = reference
    out = tmp_path / "model"
    cfg = cfg_for(inputs, out)
    done = out / "work" / "done"

    def rerun(**kw):
        return run_fit(cfg, progress=False, message=quiet, **kw)

    # a kill after a stage wrote its outputs but before its marker: the stage runs again
    for stage in ("avatar", "groom"):
        assert rerun(stop_after_stage=stage) == {"stopped_after": stage}
        (done / f"{stage}.json").unlink()
    # a kill in the middle of the simulation: some shards written, no marker
    rerun(stop_after_stage="dataset")
    shards = sorted((out / "work" / "data" / "sequences").glob("seq_*.npz"))
    shards[1].unlink()
    (done / "dataset.json").unlink()
    # training killed between steps (the trainers' own stop): a checkpoint to continue from
    # the latent fast model's rollout training stopped between steps: its resume state to continue from
    assert rerun(stage_hooks={"fast": {"stop_after": 5}}) == {"stopped_in": "fast"}
    assert (out / "work" / "fast.resume.pt").is_file() and not (out / "work" / "fast.pt").exists()
    assert rerun(stage_hooks={"coarse": {"stop_after": 3}}) == {"stopped_in": "coarse"}
    assert rerun(stage_hooks={"fine": {"stop_after": 2}}) == {"stopped_in": "fine"}
    # renders cut short
    rerun(stop_after_stage="appearance_data")
    pngs = sorted((out / "work" / "appearance_data" / "train" / "rgb").glob("*.png"))
    for p in pngs[len(pngs) // 2:]:
        p.unlink()
    (done / "appearance_data.json").unlink()
    assert rerun(stage_hooks={"appearance": {"stop_after": 1}}) == {"stopped_in": "appearance"}
    for stage in ("eval", "export"):
        rerun(stop_after_stage=stage)
        (done / f"{stage}.json").unlink()
    report = rerun()
    assert set(report["seconds"]) == set(STAGES)

    for name in ("coarse.pt", "fine.pt", "appearance.pt"):
        a, b = _weights(ref / name), _weights(out / name)
        assert a.keys() == b.keys()
        for k in a:
            assert torch.equal(a[k], b[k]), (name, k)
    fa, fb = (torch.load(d / "fast.pt", map_location="cpu", weights_only=True)["state"] for d in (ref, out))
    assert fa.keys() == fb.keys() and fa["flow"].keys() == fb["flow"].keys()
    for k in fa:
        for a, b in (((fa[k][n], fb[k][n]) for n in fa[k]) if k == "flow" else [(fa[k], fb[k])]):
            assert torch.equal(a, b) if isinstance(a, torch.Tensor) else a == b, ("fast.pt", k)
    assert not (out / "work" / "fast.resume.pt").exists()
    for rel in ("groom.npz", "collider.npz"):
        with np.load(ref / rel) as za, np.load(out / rel) as zb:
            assert za.files == zb.files
            for k in za.files:
                assert np.array_equal(za[k], zb[k]), (rel, k)
    assert (ref / "body.ply").read_bytes() == (out / "body.ply").read_bytes()
    for shard in sorted((ref / "work" / "data" / "sequences").glob("seq_*.npz")):
        with np.load(shard) as za, np.load(out / "work" / "data" / "sequences" / shard.name) as zb:
            assert np.array_equal(za["positions"], zb["positions"]), shard.name
    ea = json.loads((ref / "eval.json").read_text())["methods"]
    eb = json.loads((out / "eval.json").read_text())["methods"]
    assert {m: v["l2"] for m, v in ea.items()} == {m: v["l2"] for m, v in eb.items()}
    ra = sorted(p.name for p in (ref / "work" / "appearance_data" / "train" / "rgb").glob("*.png"))
    for name in ra:
        assert ((ref / "work" / "appearance_data" / "train" / "rgb" / name).read_bytes()
                == (out / "work" / "appearance_data" / "train" / "rgb" / name).read_bytes()), name
