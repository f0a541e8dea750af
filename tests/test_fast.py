"""The fast Stage I path (dgh_avatar/fast.py, models/fast.py, projection.py, train/distill.py) against
closed forms and against the reference path (HairDynamics: the networks, HairDynamics.project)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from dgh_avatar.dynamics import HairDynamics, restore_lengths
from dgh_avatar.fast import FastHairDynamics, fast_checkpoint_for
from dgh_avatar.guides import GuideInterpolation, densify_guides
from dgh_avatar.models.fast import FastStage1, pose_feature_count
from dgh_avatar.motion import HeadPose, random_motion
from dgh_avatar.projection import interpolate_posed, project_strands, restore_lengths_fast
from dgh_avatar.train.distill import fit_fast_model


def _groom(S=40, V=6, seed=0):
    rng = np.random.default_rng(seed)
    roots = np.stack([rng.uniform(-0.05, 0.05, S), 1.65 + rng.uniform(0, 0.02, S), rng.uniform(-0.05, 0.05, S)], 1)
    t = np.linspace(0, 1, V)[None, :, None]
    return (roots[:, None] + t * np.array([0.0, -0.2, -0.05])).astype(np.float32)  # [S, V, 3]


def _frames(F, K, seed=1):
    ms = [random_motion(40, 30.0, seed=seed + i) for i in range((F + 9) // 10)]
    from dgh_avatar.models.fine import head_motion

    rv, tr, mo = [], [], []
    for m in ms:
        for t in range(3, 40, 4)[:10]:
            rv.append(m.rotvecs[t]), tr.append(m.translations[t]), mo.append(head_motion(m.rotvecs, m.translations, t, K))
    return np.array(rv[:F]), np.array(tr[:F]), np.array(mo[:F])


def test_fit_recovers_a_low_rank_model_exactly():
    """Displacements made by a model of the fitted form (rank 3 basis, linear in the features) are
    reproduced by the fit on frames it has not seen (known answer: the generating model)."""
    can = _groom()
    K, F = 2, 120
    rv, tr, mo = _frames(F, K)
    rng = np.random.default_rng(3)
    N = can.size
    B = np.linalg.qr(rng.normal(size=(N, 3)))[0].T * 0.01  # [3, N]
    W = rng.normal(size=(pose_feature_count(K), 3))
    true = FastStage1(can, rng.normal(size=N) * 1e-3, B, W, np.zeros(9), np.ones(9), K, np.zeros(6 * K), np.ones(6 * K))
    disp = np.stack([true.displacement(true.coefficients(true.features(rv[i], tr[i], mo[i]))).numpy().reshape(-1)
                     for i in range(F)])
    frames = {"rotvecs": rv[:100], "translations": tr[:100], "motion": mo[:100], "displacement": disp[:100]}
    model, rep = fit_fast_model(can, frames, rank=3, ridge=0.0, motion_history=K)
    assert rep["explained_variance"] > 1 - 1e-9
    for i in range(100, F):  # held out
        got = model.displacement(model.coefficients(model.features(rv[i], tr[i], mo[i]))).numpy().reshape(-1)
        np.testing.assert_allclose(got, disp[i], atol=2e-6 * np.abs(disp).max())


def test_restore_lengths_matches_reference():
    rng = np.random.default_rng(0)
    x = _groom() + rng.normal(0, 0.01, (40, 6, 3)).astype(np.float32)
    rest = rng.uniform(0.01, 0.05, (40, 5))
    np.testing.assert_allclose(restore_lengths_fast(x, rest), restore_lengths(x, rest), atol=1e-6)


def test_interpolate_posed_matches_guide_interpolation():
    guides = _groom()
    dense = densify_guides(guides, 150, seed=2)
    gi = GuideInterpolation(guides, dense, k=4)
    pose = HeadPose.from_euler(20.0, -10.0, 5.0)
    gt = pose.apply(guides) + np.random.default_rng(1).normal(0, 0.01, guides.shape)
    want = gi.apply(gt.astype(np.float32), pose)
    disp = (gt - pose.apply(guides)).astype(np.float32)
    out = np.empty_like(dense)
    interpolate_posed(dense, gi.index.astype(np.int64), gi.weights, disp, np.ascontiguousarray(pose.matrix()[:3], np.float32), out)
    np.testing.assert_allclose(out, want, atol=2e-6)


class _Sphere:
    """A hand-made body: a sphere about the head pivot region (analytic SDF), posed with the head."""

    def sdf(self, points, pose=None):
        p = np.asarray(points, np.float64)
        if pose is not None:
            p = pose.apply_inverse(p)
        return np.linalg.norm(p - np.array([0.0, 1.55, 0.0]), axis=-1) - 0.1


def test_projection_matches_reference_on_an_sdf_callable():
    """Any sdf body: the fast projection is the reference's algorithm (same central differences)."""
    can = _groom()
    pose = HeadPose.from_euler(10.0, 20.0, 0.0)
    x = pose.apply(can).astype(np.float32)
    x[:, 2:] -= np.array([0.0, 0.12, 0.0], np.float32)  # drive the lower points into the sphere
    dyn = HairDynamics.__new__(HairDynamics)  # the reference project() needs only these three fields
    dyn.canonical, dyn.collider = can, _Sphere()
    dyn.rest_len = np.linalg.norm(np.diff(can.astype(np.float64), axis=1), axis=-1)
    ref = dyn.project(x, pose)
    roots = pose.apply(can[:, 0].astype(np.float64)).astype(np.float32)
    got = project_strands(x, roots, dyn.rest_len, _Sphere(), pose)
    assert (_Sphere().sdf(x.reshape(-1, 3), pose) < 0).mean() > 0.2  # the case tests something
    np.testing.assert_allclose(got, ref, atol=2e-5)


def test_projection_with_a_collider_matches_reference():
    """Collider bodies: one fused kernel with the trilinear gradient of the collider's grid; the
    reference uses 1 mm central differences of the posed SDF. For points up to 8 mm inside (the
    networks' outputs penetrate by millimetres) they agree to 0.05 mm on average and 2 mm at most
    (measured 0.019 / 1.04 mm), and both leave no point inside. (Deeper, the two gradients' directions
    part and so do the results: 0.4 / 30 mm mean / max for points 2-4 cm inside.)"""
    from dgh_avatar.dynamics import default_body
    from dgh_avatar.pretrained import checkpoint_paths
    from dgh_avatar.train.checkpoint import load_checkpoint

    body = default_body()
    can = np.asarray(load_checkpoint(checkpoint_paths("ponytail").coarse, "coarse")["meta"]["canonical"], np.float32)[::10]
    pose = HeadPose.from_euler(30.0, 25.0, 0.0)
    x = pose.apply(can).astype(np.float32)
    centre = pose.apply(np.array([0.0, 1.62, 0.0])).astype(np.float32)
    x[:, 4:] = 0.9 * x[:, 4:] + 0.1 * centre  # pull the strands a little into the head
    dyn = HairDynamics.__new__(HairDynamics)
    dyn.canonical, dyn.collider = can, body
    dyn.rest_len = np.linalg.norm(np.diff(can.astype(np.float64), axis=1), axis=-1)
    d0 = body.sdf(x[:, 1:].reshape(-1, 3), pose)
    assert (d0 < 0).mean() > 0.1 and d0.min() > -0.009  # a real case, of the depth asserted
    ref = dyn.project(x, pose)
    got = project_strands(x, pose.apply(can[:, 0].astype(np.float64)).astype(np.float32), dyn.rest_len, body, pose)
    err = np.linalg.norm(got - ref, axis=-1)
    assert err.mean() < 5e-5 and err.max() < 2e-3, (err.mean(), err.max())
    for out in (ref, got):
        assert (body.sdf(out[:, 1:].reshape(-1, 3), pose) < 0).mean() == 0.0


def _shipped(style):
    from dgh_avatar.pretrained import available

    p = available().get(style)
    if p is None or not fast_checkpoint_for(p.coarse).exists():
        pytest.skip(f"no shipped distilled model for {style!r} (scripts/distill_stage1.py)")
    return p


def test_fast_path_matches_reference_coarse_model():
    """The fast path against the network it was distilled from (the coarse model, the reference
    path), both without projection, on frames of a head motion neither was fitted on: mean point
    distance below 2.5% of the groom's bounding-box diagonal (the stated tolerance; measured 1.6%,
    0.8-3.4% per frame, the largest at a 70 degree turn; the fit's RMS residual on its own frames is
    7.5 mm, 1.4%), and the motion is real (the reference's own displacement from rigid is at least
    twice as large). That is a distillation error, not the quality: on the held-out sequences the
    distilled model's L2 to the ground truth is below the networks' (results/stage1_fast.json).
    Since session 17 the package ships latent models as ``stage1_<groom>_fast.pt``; the distilled
    file of the shipped ponytail coarse model (``scripts/distill_stage1.py``) is kept as test data."""
    from pathlib import Path

    from dgh_avatar.dynamics import default_body
    from dgh_avatar.train.distill import teacher_frames

    p = _shipped("ponytail")
    body = default_body()
    ref = HairDynamics.from_checkpoints(p.coarse, None, collider=body, projection="none")
    distilled = Path(__file__).parent / "reference" / "stage1_ponytail_distilled.pt"
    fast = FastHairDynamics.from_checkpoint(distilled, collider=body, projection="none")
    motion = random_motion(60, 30.0, seed=987654)  # turns the head by 35 degrees, back, then 70 degrees
    frames = teacher_frames(ref, [motion], every=12, seed=0)  # the reference at 5 frames, with their exact history
    c = ref.canonical.reshape(-1, 3)
    diag = float(np.linalg.norm(c.max(0) - c.min(0)))
    run = fast.run(motion)
    dev, disp = [], []
    for rv, d in zip(frames["rotvecs"], frames["displacement"]):
        t = int(np.argmin(np.linalg.norm(motion.rotvecs - rv, axis=1)))
        rigid = motion[t].apply(ref.canonical).reshape(-1, 3)
        dev.append(np.linalg.norm(run[t].reshape(-1, 3) - (rigid + d.reshape(-1, 3)), axis=-1).mean() / diag)
        disp.append(np.linalg.norm(d.reshape(-1, 3), axis=-1).mean() / diag)
    assert len(dev) == 5
    assert np.mean(dev) < 0.025, dev
    assert np.mean(disp) > 2 * np.mean(dev), (disp, dev)


def test_dense_groom_follows_guides_exactly_where_rooted_on_them():
    p = _shipped("straight")
    fast = FastHairDynamics.from_checkpoint(fast_checkpoint_for(p.coarse), projection="none")
    guides = fast.canonical.copy()
    dense = densify_guides(guides, len(guides) + 300, seed=1)
    pose = random_motion(5, 30.0, seed=5)
    fast.reset()
    g = [fast.step(pose[t]) for t in range(5)][-1]
    fast.set_groom(dense)
    fast.reset()
    d = [fast.step(pose[t]) for t in range(5)][-1]
    np.testing.assert_allclose(d[:len(guides)], g, atol=1e-5)  # the first strands are the guides
    gi = GuideInterpolation(guides, dense, k=4)
    np.testing.assert_allclose(d, gi.apply(g, pose[4]), atol=2e-5)


def test_hair_layer_uses_fast_path_by_default():
    from dgh_avatar.layer import HairLayer

    p = _shipped("straight")
    layer = HairLayer.from_checkpoints(p.coarse, p.fine)
    assert isinstance(layer.dynamics, FastHairDynamics)
    assert isinstance(HairLayer.from_checkpoints(p.coarse, p.fine, fast=False).dynamics, HairDynamics)
    frame = layer.step(HeadPose.from_euler(15.0, 0.0, 0.0))
    assert frame.strands.shape == layer.canonical.shape and np.isfinite(frame.strands).all()
    assert len(frame.gaussians) == layer.num_strands * (layer.canonical.shape[1] - 1)


def test_fast_checkpoint_errors_name_the_file(tmp_path):
    from dgh_avatar.dynamics import DynamicsError
    from dgh_avatar.fast import load_fast_checkpoint

    bad = tmp_path / "x_fast.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(DynamicsError, match="x_fast.pt"):
        load_fast_checkpoint(bad)
    torch.save({"format": "something else"}, bad)
    with pytest.raises(DynamicsError, match="not a fast Stage I model"):
        load_fast_checkpoint(bad)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device: the GPU path is not tested here")
def test_fast_path_on_cuda_matches_cpu_and_stays_on_device():
    from dgh_avatar.layer import HairLayer

    p = _shipped("straight")
    motion = random_motion(6, 30.0, seed=11)
    cpu = FastHairDynamics.from_checkpoint(fast_checkpoint_for(p.coarse))
    gpu = FastHairDynamics.from_checkpoint(fast_checkpoint_for(p.coarse), device="cuda", return_tensor=True)
    for t in range(len(motion)):
        a, b = cpu.step(motion[t]), gpu.step(motion[t])
        assert b.device.type == "cuda"
        # the GPU projection samples the collider with grid_sample (gradient by np.gradient): voxel-scale differences
        assert np.abs(b.cpu().numpy() - a).max() < 2e-3
    layer = HairLayer.from_checkpoints(p.coarse, None, p.appearance, device="cuda")
    frame = layer.step(motion[0])
    assert frame.strands.device.type == "cuda" and frame.gaussians.means.device.type == "cuda"
