"""The fast Stage II path (dgh_avatar.fast_appearance) against the reference appearance model.

Exactness: with every segment evaluated, per-frame features and float32, the fast path is the
reference computation reorganised (first layer split into a per-groom and a per-frame part, fused
kernels), so its Gaussians equal the reference's to float32 rounding. Accuracy of the default
(canonical features, every 2nd segment, bf16 where native): PSNR of rendered images against the
reference path on a held-out motion and orbit of views with the shipped model; measured 50.5 dB
(hair alone) / 51.5 dB (scene) minimum at 2k strands, 160 x 160 (python benchmarks/bench_appearance.py
--quick --fast-accuracy); asserted here >= 45 dB on another motion (600 strands, 96 x 96, hair alone).
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from dgh_avatar.appearance import HairAppearance
from dgh_avatar.errors import DGHError
from dgh_avatar.fast_appearance import (FastAppearanceConfig, FastAppearanceError, FastHairAppearance,
                                        evaluated_segments, fast_appearance_for, interpolation_table)
from dgh_avatar.models.appearance import appearance_preset, build_appearance_model
from dgh_avatar.models.volumes import head_grid
from dgh_avatar.rotation import matrix_to_quat
from dgh_avatar.strand_gaussians import segment_frames, segment_geometry, tangent_rotations


def strands(S=12, V=9, seed=0):
    rng = np.random.default_rng(seed)
    d = np.tile([0.0, -1.0, 0.0], (S, 1))
    out = [rng.uniform(-0.08, 0.08, (S, 3)) + [0.0, 1.6, 0.0]]
    for _ in range(V - 1):
        d = d + 0.3 * rng.standard_normal((S, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        out.append(out[-1] + 0.03 * d)
    return torch.tensor(np.stack(out, 1), dtype=torch.float32)


def toy_appearance(pe_root=2, method="full", **kw) -> tuple[HairAppearance, torch.Tensor]:
    pts = strands()
    cfg = appearance_preset("toy", method, pe_root=pe_root, **kw)
    grid = head_grid(pts.numpy(), pts.reshape(-1, 3).mean(0).numpy(), cfg.volume_resolution, cfg.volume_padding)
    torch.manual_seed(0)
    model = build_appearance_model(cfg, grid, canonical=pts)
    if cfg.neural:
        with torch.no_grad():  # outputs that vary with every input (the init's last layer is nearly constant)
            model.mlp.last.weight.normal_(0.0, 0.5)
    return HairAppearance(model, cfg, {"num_vertices": pts.shape[1]}), pts


def test_segment_geometry_matches_the_torch_functions():
    torch.manual_seed(0)
    p = torch.cumsum(torch.randn(50, 12, 3) * 0.01, 1)
    p[3, 5] = p[3, 4]  # a zero-length segment (+y tangent)
    p[7, :, :2] = 0.0  # a strand along z (the reference axis switches to x)
    mid, tan, length, q = segment_geometry(p)
    m2, t2, l2 = segment_frames(p)
    q2 = matrix_to_quat(tangent_rotations(t2.reshape(-1, 3)))
    assert torch.allclose(mid, m2, atol=1e-7) and torch.allclose(length, l2, atol=1e-7)
    assert torch.allclose(tan, t2, atol=1e-6) and torch.allclose(q, q2, atol=1e-6)
    assert (q[:, 0] >= 0).all()


def test_evaluated_segments_and_interpolation_by_hand():
    assert evaluated_segments(5, 2).tolist() == [0, 2, 4]
    assert evaluated_segments(6, 2).tolist() == [0, 2, 4, 5]
    assert evaluated_segments(4, 1).tolist() == [0, 1, 2, 3]
    lo, hi, a = interpolation_table(6, evaluated_segments(6, 2))
    # segment 1 is halfway between evaluated segments 0 and 2; 3 halfway between 2 and 4; 5 is evaluated
    assert lo.tolist() == [0, 0, 1, 1, 2, 3] and hi.tolist() == [1, 1, 2, 2, 3, 3]
    assert np.allclose(a.numpy(), [0, 0.5, 0, 0.5, 0, 0])


@pytest.mark.parametrize("pe_root", [0, 2])
def test_every_segment_per_frame_features_float32_equals_the_reference(pe_root):
    app, canon = toy_appearance(pe_root=pe_root)
    fast = FastHairAppearance(app, canon, FastAppearanceConfig("frame", 1, "float32"))
    moved = canon + 0.01 * torch.sin(torch.arange(canon.shape[1], dtype=torch.float32))[None, :, None]
    origin = np.array([0.3, 1.7, 1.5], np.float32)
    ref = app.gaussians(moved, view_origin=origin, roots=canon[:, 0])
    got = fast.gaussians(moved, view_origin=origin)
    assert len(got) == len(ref) and np.array_equal(got.extras["segment"], ref.extras["segment"])
    for name in ("means", "quats", "log_scales", "logit_opacities", "sh"):
        a, b = getattr(got, name), getattr(ref, name)
        assert torch.allclose(a, b, atol=2e-4, rtol=1e-4), (name, float((a - b).abs().max()))


def test_stride_interpolates_outputs_along_the_strand():
    """stride 2, no blending: an interpolated segment's raw outputs are the mean of its evaluated neighbours'."""
    app, canon = toy_appearance(method="no_blend")
    full = FastHairAppearance(app, canon, FastAppearanceConfig("frame", 1, "float32")).gaussians(canon)
    half = FastHairAppearance(app, canon, FastAppearanceConfig("frame", 2, "float32")).gaussians(canon)
    M = canon.shape[1] - 1  # 8 segments: evaluated 0, 2, 4, 6, 7
    sh_f, sh_h = full.sh.reshape(-1, M, 16, 3), half.sh.reshape(-1, M, 16, 3)
    for i in (0, 2, 4, 6, 7):
        assert torch.allclose(sh_h[:, i], sh_f[:, i], atol=1e-5)
    for i in (1, 3, 5):
        assert torch.allclose(sh_h[:, i], 0.5 * (sh_f[:, i - 1] + sh_f[:, i + 1]), atol=1e-5)
    assert torch.allclose(half.means, full.means) and torch.allclose(half.quats, full.quats)


def test_bad_input_and_settings():
    app, canon = toy_appearance()
    fast = FastHairAppearance(app, canon)
    with pytest.raises(ValueError, match="set up for"):
        fast.gaussians(canon[:5])
    bad = canon.clone()
    bad[2, 3, 1] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        fast.gaussians(bad)
    for cfg in (FastAppearanceConfig(features="grid"), FastAppearanceConfig(segment_stride=0),
                FastAppearanceConfig(precision="half"), FastAppearanceConfig(outer_layers="bfloat16")):
        with pytest.raises(FastAppearanceError) as e:
            FastHairAppearance(app, canon, cfg)
        assert isinstance(e.value, DGHError)
    base, canon_b = toy_appearance(pe_root=0, method="gs3d")
    assert fast_appearance_for(base, canon_b) is base  # per-Gaussian baselines keep the reference path


def test_bf16_outer_layers_stay_close_to_float32_ones():
    # D's first and last layers in bf16 (outer_layers="precision", the default where bf16 is native) against the
    # same model with them in float32: the same outputs to bf16 rounding; float32 precision ignores the setting
    app, canon = toy_appearance()
    pts = canon + 0.01 * torch.sin(torch.arange(canon.numel(), dtype=torch.float32).reshape(canon.shape))
    o = np.array([0.3, 1.7, 1.0])
    out = {}
    for outer in ("float32", "precision"):
        for prec in ("float32", "bfloat16"):
            f = FastHairAppearance(app, canon, FastAppearanceConfig(precision=prec, outer_layers=outer))
            assert (f._outer is not None) == (outer == "precision" and prec == "bfloat16")
            out[outer, prec] = f.gaussians(pts, view_origin=o)
    a, b = out["float32", "bfloat16"], out["precision", "bfloat16"]
    torch.testing.assert_close(out["float32", "float32"].sh, out["precision", "float32"].sh, rtol=0, atol=0)
    for name in ("sh", "log_scales", "logit_opacities"):
        x, y = getattr(a, name), getattr(b, name)
        err = float((x - y).abs().max())
        assert 0 < err <= 0.05 * float(x.abs().max()) + 1e-3, (name, err)  # rounded, not equal, and close
    torch.testing.assert_close(a.means, b.means, rtol=0, atol=0)  # geometry does not go through D


def _shipped():
    from dgh_avatar.pretrained import available

    if "straight" not in available():
        pytest.skip("shipped straight checkpoints not present")


def test_hair_layer_uses_the_fast_path_by_default_with_an_opt_out():
    _shipped()
    from dgh_avatar.layer import HairLayer
    from dgh_avatar.pretrained import load_hair_layer

    layer = load_hair_layer("straight", render_strands=100, appearance=True)
    assert isinstance(layer.appearance, FastHairAppearance)
    ref = HairLayer(layer.dynamics, layer.appearance, fast_appearance=False)
    assert type(ref.appearance) is HairAppearance and ref.appearance is layer.appearance.reference


def test_default_fast_path_matches_the_reference_renders_on_held_out_poses_and_views():
    _shipped()
    from dgh_avatar.camera import Camera
    from dgh_avatar.motion import random_motion
    from dgh_avatar.pretrained import load_hair_layer
    from dgh_avatar.render.rasterize import render_cloud

    layer = load_hair_layer("straight", render_strands=600, appearance=True)
    fast = layer.appearance
    ref = fast.reference
    motion = random_motion(12, fps=30, seed=4242)  # not a training or distillation motion
    layer.reset()
    worst = np.inf
    for t in range(len(motion)):
        pts = layer.dynamics.step(motion[t])
        if t % 4 != 3:
            continue
        cam = Camera.orbit([0.0, 1.5, 0.0], 1.0, -35.0 + 25.0 * t / 4, 8.0, width=96, height=96, fov_y_deg=40)
        o = cam.position.numpy()
        imgs = [render_cloud(c, cam, backend="fast", return_depth=False).rgb.numpy()
                for c in (fast.gaussians(pts, view_origin=o), ref.gaussians(pts, view_origin=o, pose=motion[t]))]
        worst = min(worst, -10 * np.log10(max(float(np.mean((imgs[0] - imgs[1]) ** 2)), 1e-12)))
    assert worst >= 45.0, worst
