"""HairLayer (learned hair as an SDK layer), guide interpolation, shipped-checkpoint lookup and the
animate-to-folder pipeline, on tiny toy-preset models trained here for a few steps."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from dgh_avatar.guides import GuideError, GuideInterpolation, densify_guides
from dgh_avatar.layer import HairLayer, LayeredAvatar, RigidHairLayer
from dgh_avatar.models.config import preset
from dgh_avatar.motion import HeadPose, random_motion
from dgh_avatar.train.checkpoint import export_for_inference
from dgh_avatar.train.stage1 import split_data, synthetic_data, train_stage1

torch.set_num_threads(1)
FAST = dict(points_per_step=512, log_every=10, save_every=1000)


@pytest.fixture(scope="module")
def data():
    return synthetic_data(num_sequences=4, frames=12, num_strands=60, num_vertices=8, seed=5)


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory, data):
    d = tmp_path_factory.mktemp("hairlayer")
    train, _ = split_data(data, 1)
    train_stage1("coarse", train, preset("toy", "coarse", steps=15, **FAST), d / "coarse.pt", progress=False)
    train_stage1("fine", train, preset("toy", "fine", steps=10, **FAST), d / "fine.pt", progress=False,
                 coarse_checkpoint=d / "coarse.pt")
    ship = d / "ship"
    export_for_inference(d / "coarse.pt", ship / "stage1_tiny_coarse.pt", keep_canonical=True)
    export_for_inference(d / "fine.pt", ship / "stage1_tiny_fine.pt", keep_canonical=False)
    return {"coarse": d / "coarse.pt", "fine": d / "fine.pt", "ship": ship}


# ---------------------------------------------------------------- guides
def _guides(S=30, V=6, seed=0):
    rng = np.random.default_rng(seed)
    roots = np.c_[rng.uniform(-0.05, 0.05, S), np.full(S, 1.7), rng.uniform(-0.05, 0.05, S)]
    down = np.linspace(0, 0.2, V)
    g = roots[:, None, :] - np.outer(np.ones(S), down)[..., None] * np.array([0, 1, 0])
    g[..., 0] += 0.02 * np.sin(np.arange(V) / 2.0)[None] * rng.uniform(0.5, 1.5, (S, 1))
    return g.astype(np.float32)


def test_densify_keeps_guides_and_blends_shapes():
    g = _guides()
    d = densify_guides(g, 100, seed=1)
    assert d.shape == (100, 6, 3)
    np.testing.assert_array_equal(d[:30], g)
    # blends are convex combinations: inside the guides' bounding box, shape (vertical drop) preserved
    lo, hi = g.reshape(-1, 3).min(0), g.reshape(-1, 3).max(0)
    assert (d.reshape(-1, 3) >= lo - 1e-6).all() and (d.reshape(-1, 3) <= hi + 1e-6).all()
    np.testing.assert_allclose(d[:, 0, 1] - d[:, -1, 1], 0.2, atol=1e-5)
    with pytest.raises(GuideError, match="num_strands"):
        densify_guides(g, 10)


def test_guide_interpolation_rigid_motion_is_exact_and_guides_follow_themselves():
    g = _guides()
    dense = densify_guides(g, 80, seed=2)
    gi = GuideInterpolation(g, dense, k=4)
    pose = HeadPose.from_euler(20.0, -10.0, 5.0)
    rigid_g = pose.apply(g).astype(np.float32)
    np.testing.assert_allclose(gi.apply(rigid_g, pose), pose.apply(dense), atol=1e-5)
    # a non-rigid offset of one guide: a dense strand at that guide's root moves (almost) with it
    moved = rigid_g.copy()
    moved[3, 1:] += np.array([0.01, 0.0, 0.0], np.float32)
    out = gi.apply(moved, pose)
    np.testing.assert_allclose(out[3], moved[3], atol=1e-4)  # dense[3] is guide 3 (weight ~1)
    # weights are normalised and non-negative
    np.testing.assert_allclose(gi.weights.sum(1), 1.0, rtol=1e-6)
    with pytest.raises(GuideError, match="vertices"):
        GuideInterpolation(g, dense[:, :4])
    with pytest.raises(GuideError, match="guide positions"):
        gi.apply(moved[:5], pose)
    with pytest.raises(GuideError, match="NaN"):
        GuideInterpolation(np.full_like(g, np.nan), dense)


# ---------------------------------------------------------------- HairLayer
def test_hair_layer_streams_strands_and_gaussians(ckpts, data):
    layer = HairLayer.from_checkpoints(ckpts["coarse"], ckpts["fine"], collider=data.collider)
    S, V = data.canonical.shape[:2]
    motion = data.sequences[0].motion()
    frames = []
    for t in range(4):
        f = layer.step(motion[t])
        assert f.strands.shape == (S, V, 3) and np.isfinite(f.strands).all()
        assert len(f.gaussians) == S * (V - 1)
        frames.append(f.strands)
    assert {"volumes", "encode", "points", "interpolate", "appearance"} <= set(layer.timings)
    # reset starts the same sequence again: the recurrent state lives inside and is cleared
    layer.reset()
    again = [layer.step(motion[t]).strands for t in range(4)]
    np.testing.assert_allclose(np.stack(again), np.stack(frames), atol=1e-6)
    # the first frame is the coarse model alone: same as a layer without the fine checkpoint
    coarse_only = HairLayer.from_checkpoints(ckpts["coarse"], collider=data.collider)
    np.testing.assert_allclose(coarse_only.step(motion[0]).strands, frames[0], atol=1e-6)


def test_hair_layer_from_checkpoints_takes_a_groom_of_uneven_strands_with_resample(ckpts, data):
    from dgh_avatar.dynamics import DynamicsError
    from dgh_avatar.groom import Groom

    canon = data.canonical
    uneven = Groom([s if i % 2 else s[:-3] for i, s in enumerate(canon)])  # as read from a strand file
    with pytest.raises(DynamicsError, match="resample=True"):
        HairLayer.from_checkpoints(ckpts["coarse"], ckpts["fine"], groom=uneven, collider=data.collider)
    layer = HairLayer.from_checkpoints(ckpts["coarse"], ckpts["fine"], groom=uneven, collider=data.collider, resample=True)
    assert layer.dynamics.projection == "output"  # the SDK default, as load_hair_layer's
    f = layer.step(data.sequences[0].motion()[0])
    assert f.strands.shape == canon.shape and np.isfinite(f.strands).all()


def test_hair_layer_render_groom_and_errors(ckpts, data):
    base = HairLayer.from_checkpoints(ckpts["coarse"], ckpts["fine"], collider=data.collider)
    dense = densify_guides(base.dynamics.canonical, 150, seed=0)
    layer = HairLayer(base.dynamics, render_groom=dense)
    assert layer.num_strands == 150
    pose = data.sequences[0].motion()[0]
    f = layer.step(pose)
    assert f.strands.shape == (150,) + dense.shape[1:]
    # the first 60 dense strands are the guides themselves: identical to the guide output
    # (both layers share one dynamics object, so reset before each)
    base.reset()
    guides = base.step(pose).strands
    layer.reset()
    np.testing.assert_allclose(layer.step(pose).strands[:60], guides, atol=1e-6)
    with pytest.raises(ValueError, match="colors"):
        HairLayer(base.dynamics, colors=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="non-finite"):  # NaN poses never reach the model
        base.step(HeadPose(np.full((3, 3), np.nan), np.zeros(3), np.zeros(3)))
    with pytest.raises(ValueError, match="expects a HeadPose"):
        base.step(np.zeros(6))


def test_layered_avatar_with_learned_hair_exports_strands(tmp_path, ckpts, data):
    from dgh_avatar.toy import toy_body_gaussians

    layer = HairLayer.from_checkpoints(ckpts["coarse"], ckpts["fine"], collider=data.collider)
    avatar = LayeredAvatar(toy_body_gaussians(count=500, seed=0), {"hair": layer})
    motion = random_motion(3, seed=1)
    seen = []
    rec = avatar.export_sequence(motion, tmp_path / "seq", on_frame=lambda i, c, fr: seen.append((i, len(c))))
    assert [i for i, _ in seen] == list(range(len(motion)))
    man = json.loads(rec.manifest.read_text())
    assert man["strands"] == {"hair": "strands_hair.npz"}
    with np.load(tmp_path / "seq" / "strands_hair.npz") as z:
        assert z["points"].shape == (len(motion),) + data.canonical.shape
        assert float(z["fps"]) == pytest.approx(motion.fps)
    assert set(avatar.timings) == {"body", "hair", "merge"}


# ---------------------------------------------------------------- pretrained lookup
def test_pretrained_lookup_and_fallbacks(monkeypatch, ckpts, data):
    from dgh_avatar import pretrained

    monkeypatch.setenv("DGH_CHECKPOINTS", str(ckpts["ship"]))
    found = pretrained.available()
    assert list(found) == ["tiny"] and found["tiny"].fine is not None and found["tiny"].appearance is None
    layer = pretrained.load_hair_layer("tiny", model="learned", collider=data.collider)
    assert isinstance(layer, HairLayer) and layer.num_strands == data.canonical.shape[0]
    assert layer.dynamics.fine is not None and layer.dynamics.projection == "output"  # the shipped defaults
    assert pretrained.load_hair_layer("tiny", model="learned", collider=data.collider, fine=False).dynamics.fine is None
    fewer = pretrained.load_hair_layer("tiny", model="learned", render_strands=20, collider=data.collider)
    assert fewer.num_strands == 20 and fewer.dynamics.num_strands == data.canonical.shape[0]
    rigid = pretrained.load_hair_layer("tiny", model="rigid")
    assert isinstance(rigid, RigidHairLayer)
    np.testing.assert_allclose(rigid.groom.points, data.canonical, atol=1e-6)  # the same settled training groom
    with pytest.raises(pretrained.PretrainedError, match="available: tiny"):
        pretrained.load_hair_layer("ponytail", model="learned")
    assert isinstance(pretrained.load_hair_layer("ponytail", model="auto", render_strands=50), RigidHairLayer)
    with pytest.raises(ValueError, match="model must be"):
        pretrained.load_hair_layer("tiny", model="physics")


# ---------------------------------------------------------------- animate to a folder
def test_animate_to_folder_writes_everything(tmp_path, ckpts, data):
    from dgh_avatar.animate import animate_to_folder
    from dgh_avatar.toy import toy_body_gaussians

    layer = HairLayer.from_checkpoints(ckpts["coarse"], ckpts["fine"], collider=data.collider)
    avatar = LayeredAvatar(toy_body_gaussians(count=300, seed=0), {"hair": layer})
    motion = random_motion(3, seed=2)
    rep = animate_to_folder(avatar, motion, tmp_path / "out", video=True, preview=True, video_size=64, progress=False)
    out = tmp_path / "out"
    for name in ("frame_00000.ply", "frame_00002.ply", "manifest.json", "strands_hair.npz", "video.mp4", "preview.png"):
        assert (out / name).stat().st_size > 0, name
    assert rep["frames"] == 3 and len(rep["per_frame"]["penetration"]) == 3
    # the metrics are measured: the length error is the network's stretch, > 0 for a learned model
    assert 0 <= rep["metrics"]["penetration"] <= 1 and rep["metrics"]["length_error"] > 0
    import imageio.v3 as iio

    video = iio.imread(out / "video.mp4")
    assert video.shape[0] == 3 and video.shape[1:3] == (64, 64)
