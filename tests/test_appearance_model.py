"""Stage II appearance model: configs, curvature blending (hand-computed case, loop reference),
Gaussian conventions, gradients through the rasterizer, baselines and input errors."""
import math

import numpy as np
import pytest
import torch

from dgh_avatar.camera import Camera
from dgh_avatar.models.appearance import (NUM_SH, OUT_DIM, AppearanceConfigError, AppearanceModel, AppearanceModelConfig,
                                          PerGaussianAppearance, appearance_preset, blend_reference,
                                          blend_with_previous, build_appearance_model, curvature_weights,
                                          check_same_architecture, curvature_weights_reference)
from dgh_avatar.models.volumes import head_grid
from dgh_avatar.render.rasterize import rasterize
from dgh_avatar.sh import eval_sh
from dgh_avatar.strand_gaussians import segment_frames


def strands(S=6, V=7, seed=0):
    rng = np.random.default_rng(seed)
    roots = np.stack([rng.uniform(-0.05, 0.05, S), 1.7 + rng.uniform(0, 0.02, S), rng.uniform(-0.05, 0.05, S)], -1)
    out = [roots]
    d = np.tile([0.0, -1.0, 0.0], (S, 1))
    for _ in range(V - 1):
        d = d + 0.3 * rng.standard_normal((S, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        out.append(out[-1] + 0.03 * d)
    return torch.tensor(np.stack(out, 1), dtype=torch.float32)


def toy_model(method="full", pts=None, **kw):
    cfg = appearance_preset("toy", method, **kw)
    pts = strands() if pts is None else pts
    grid = head_grid(pts.numpy(), pts.reshape(-1, 3).mean(0).numpy(), cfg.volume_resolution, cfg.volume_padding)
    torch.manual_seed(0)
    return build_appearance_model(cfg, grid, canonical=pts), pts


def test_presets_and_paper_widths():
    p = appearance_preset("paper")
    assert p.input_dim() == 169 and OUT_DIM == 50 and p.mlp_hidden == (256, 256, 256, 128)
    assert appearance_preset("paper", "no_tangent_blend").input_dim() == 169 - 45
    for name in ("toy", "cpu"):
        c = appearance_preset(name)
        assert c.to_dict()["kind"] == "appearance"
        assert type(c).from_dict(c.to_dict()) == c
    with pytest.raises(AppearanceConfigError, match="unknown method"):
        appearance_preset("toy", "nerf")
    with pytest.raises(AppearanceConfigError, match="unknown preset"):
        appearance_preset("huge")


def test_curvature_weights_and_blend_hand_computed():
    th = math.radians(60)
    t = torch.tensor([[[1.0, 0, 0], [1.0, 0, 0], [math.cos(th), math.sin(th), 0], [0.0, 1.0, 0]]])
    w = curvature_weights(t, eps=0.0)
    k3 = 2 * math.sin(math.radians(15))  # |t3 - t2|, the angle between them is 30 degrees
    assert torch.allclose(w, torch.tensor([[0.0, 0.0, 1.0, k3]]), atol=1e-6)
    v = torch.tensor([[1.0, 2.0, 3.0, 4.0]])
    out = blend_with_previous(v, w)
    assert torch.allclose(out, torch.tensor([[1.0, 2.0, 2.0, 4 * (1 - k3) + 3 * k3]]), atol=1e-6)
    # a straight strand has no curvature: nothing is blended
    z = curvature_weights(torch.tensor([[[0.0, -1, 0]] * 5]))
    assert torch.equal(z, torch.zeros(1, 5))


def test_vectorised_blending_matches_loop_reference():
    pts = strands(S=5, V=9, seed=3)
    _, tan, _ = segment_frames(pts)
    w = curvature_weights(tan)
    assert torch.allclose(w, curvature_weights_reference(tan), atol=1e-6)
    assert (w >= 0).all() and (w < 1).all() and torch.allclose(w.amax(1), torch.ones(5), atol=1e-4)
    v = torch.randn(5, 8, NUM_SH, 3)
    assert torch.allclose(blend_with_previous(v, w), blend_reference(v, w), atol=1e-6)


def test_model_output_conventions():
    model, pts = toy_model()
    S, V = pts.shape[:2]
    out = model(pts, torch.tensor([0.0, 1.6, 1.0]))
    N = S * (V - 1)
    mid, tan, length = segment_frames(pts)
    assert out.sh.shape == (N, NUM_SH, 3) and out.quats.shape == (N, 4) and out.opacities.shape == (N,)
    assert torch.allclose(out.means, mid.reshape(N, 3))
    from dgh_avatar.rotation import quat_to_matrix

    R = quat_to_matrix(out.quats)
    assert torch.allclose(R[:, :, 0], tan.reshape(N, 3), atol=1e-5)  # local x along the tangent
    cfg = model.cfg
    assert torch.allclose(out.log_scales[:, 1:], torch.full((N, 2), math.log(cfg.radius)))
    factor = out.log_scales[:, 0].exp() / (0.5 * length.reshape(N))
    assert ((factor > cfg.min_length_factor) & (factor < cfg.max_length_factor)).all()
    assert torch.allclose(factor, torch.ones(N), atol=0.3)  # starts near the plain length rule
    assert out.blend_weights.shape == (S, V - 1)
    cloud = out.to_cloud(S, V - 1)
    assert cloud.sh_degree == 3 and len(cloud) == N
    assert cloud.extras["strand"][V - 1] == 1 and cloud.extras["segment"][V - 1] == 0
    # implicit in position: another strand count works
    more = model(strands(S=11, V=V, seed=5), torch.tensor([0.0, 1.6, 1.0]))
    assert more.sh.shape[0] == 11 * (V - 1)


def test_full_equals_blended_no_blend_with_the_same_weights():
    full, pts = toy_model("full")
    nob, _ = toy_model("no_blend", pts)
    nob.load_state_dict(full.state_dict())
    o = torch.tensor([0.3, 1.7, 0.8])
    a, b = full(pts, o), nob(pts, o)
    S, M = pts.shape[0], pts.shape[1] - 1
    assert b.blend_weights is None
    want = blend_reference(b.sh.reshape(S, M, NUM_SH, 3), a.blend_weights).reshape(-1, NUM_SH, 3)
    assert torch.allclose(a.sh, want, atol=1e-6)
    assert torch.allclose(a.opacities, blend_reference(b.opacities.reshape(S, M), a.blend_weights).reshape(-1), atol=1e-6)
    assert not torch.allclose(a.sh, b.sh)
    nt, _ = toy_model("no_tangent_blend", pts)
    assert nt.mlp.in_dim == full.mlp.in_dim - 3 * (1 + 2 * full.cfg.pe_tangent)


def test_blend_scale_scales_the_paper_weights_and_old_configs_keep_the_paper():
    full, pts = toy_model("full")
    half, _ = toy_model("full", pts, blend_scale=0.5)
    half.load_state_dict(full.state_dict())
    o = torch.tensor([0.3, 1.7, 0.8])
    a, b = full(pts, o), half(pts, o)
    _, tan, _ = segment_frames(pts)
    assert torch.allclose(a.blend_weights, curvature_weights_reference(tan), atol=1e-6)
    assert torch.allclose(b.blend_weights, 0.5 * a.blend_weights, atol=1e-7)
    nob, _ = toy_model("no_blend", pts)
    nob.load_state_dict(full.state_dict())
    raw = nob(pts, o)
    S, M = pts.shape[0], pts.shape[1] - 1
    want = blend_reference(raw.sh.reshape(S, M, NUM_SH, 3), 0.5 * a.blend_weights).reshape(-1, NUM_SH, 3)
    assert torch.allclose(b.sh, want, atol=1e-6)
    old = full.cfg.to_dict()
    del old["blend_scale"]  # a checkpoint config from before the field: the paper's weights
    assert AppearanceModelConfig.from_dict(old).blend_scale == 1.0
    check_same_architecture(old, full.cfg)
    with pytest.raises(AppearanceConfigError, match="different appearance configuration"):
        check_same_architecture(old, half.cfg)
    with pytest.raises(AppearanceConfigError, match="blend_scale"):
        appearance_preset("toy", "no_blend", blend_scale=0.5)
    with pytest.raises(AppearanceConfigError, match="blend_scale"):
        appearance_preset("toy", "full", blend_scale=1.5)


def test_gradient_flows_through_rasterizer_to_mlp_and_encoder():
    model, pts = toy_model()
    cam = Camera.orbit(pts.reshape(-1, 3).mean(0).numpy(), 0.6, 20.0, 10.0, width=24, height=24, fov_y_deg=40)
    out = model(pts, cam.position)
    img = rasterize(out.means, out.quats, out.log_scales.exp(), out.opacities, sh=out.sh, camera=cam,
                    background=torch.ones(3), return_depth=False).rgb
    (img - 0.2).abs().mean().backward()
    assert model.mlp.layers[0].weight.grad.abs().sum() > 0
    assert model.mlp.last.weight.grad.abs().sum() > 0
    assert model.encoder.head.weight.grad.abs().sum() > 0


def test_per_gaussian_baselines_propagate_colour_with_the_segment_rotation():
    pts = strands(S=4, V=5)
    g, _ = toy_model("gs3d", pts)
    with torch.no_grad():
        g.sh.normal_(0, 0.3)
    pivot = pts.reshape(-1, 3).mean(0)
    a = math.radians(35)
    R = torch.tensor([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
    moved = (pts - pivot) @ R.T + pivot
    o0, o1 = g(pts, torch.zeros(3)), g(moved, torch.zeros(3))
    d = torch.nn.functional.normalize(torch.randn(o0.sh.shape[0], 3), dim=-1)
    # seen from R d, the moved Gaussian has the colour the canonical one had from d
    assert torch.allclose(eval_sh(o1.sh, d @ R.T), eval_sh(o0.sh, d), atol=1e-4)
    assert torch.allclose(o0.sh, g.sh)  # the canonical frame is not rotated
    assert torch.allclose(o0.opacities, torch.full_like(o0.opacities, g.cfg.init_opacity))
    assert g.log_scales.requires_grad and g.log_scales.shape == (16, 3)
    h, _ = toy_model("haircut", pts)
    ho = h(moved, torch.zeros(3))
    _, _, length = segment_frames(moved)
    factor = ho.log_scales[:, 0].exp() / (0.5 * length.reshape(-1))
    assert torch.allclose(factor, torch.ones_like(factor), atol=1e-5)  # tied to the segment length
    with pytest.raises(ValueError, match="cannot change strand count"):
        g(strands(S=5, V=5), torch.zeros(3))
    assert isinstance(g, PerGaussianAppearance) and isinstance(toy_model()[0], AppearanceModel)


def test_bad_inputs_name_the_problem():
    model, pts = toy_model()
    o = torch.zeros(3)
    with pytest.raises(ValueError, match=r"\[S>=1, V>=2, 3\]"):
        model(pts[0], o)
    bad = pts.clone()
    bad[2, 3, 1] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        model(bad, o)
    with pytest.raises(ValueError, match="view_origin"):
        model(pts, torch.zeros(2))
    with pytest.raises(AppearanceConfigError, match="canonical"):
        cfg = appearance_preset("toy", "gs3d")
        build_appearance_model(cfg, model.grid)


def test_segment_rotations_map_canonical_tangents_onto_deformed_ones():
    from dgh_avatar.models.appearance import minimal_rotations, segment_rotations

    a = torch.nn.functional.normalize(torch.randn(50, 3), dim=-1)
    b = torch.nn.functional.normalize(torch.randn(50, 3), dim=-1)
    b[0] = -a[0]
    R = minimal_rotations(a, b)
    assert torch.allclose((R @ a[..., None])[..., 0], b, atol=1e-5)
    assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3).expand(50, 3, 3), atol=1e-5)
    p0 = strands(S=3, V=6, seed=1)
    p1 = strands(S=3, V=6, seed=2)
    Rseg = segment_rotations(p0, p1)
    _, t0, _ = segment_frames(p0)
    _, t1, _ = segment_frames(p1)
    assert torch.allclose((Rseg @ t0.reshape(-1, 3, 1))[..., 0], t1.reshape(-1, 3), atol=1e-5)
    assert torch.allclose(torch.det(Rseg), torch.ones(15), atol=1e-5)


def test_image_metrics_known_answers():
    from dgh_avatar.metrics import lpips, lpips_available, psnr, ssim

    gt = np.full((16, 16, 3), 0.5, np.float32)
    pred = gt + 0.1
    assert psnr(pred, gt) == pytest.approx(20.0, abs=1e-4)
    mask = np.zeros((16, 16), bool)
    mask[:4] = True
    pred2 = gt.copy()
    pred2[:4] += 0.01  # only inside the mask
    assert psnr(pred2, gt, mask) == pytest.approx(40.0, abs=1e-3)
    assert psnr(pred2, gt) == pytest.approx(40.0 + 10 * math.log10(4), abs=1e-3)
    img = np.random.default_rng(0).uniform(0, 1, (32, 32, 3)).astype(np.float32)
    assert ssim(img, img) == pytest.approx(1.0, abs=1e-6) and ssim(img, 1 - img) < 0.5
    lp = lpips(img, img)
    assert (lp is None) == (not lpips_available())


def test_loss_window_covers_hair_and_rendered_gaussians():
    from dgh_avatar.train.appearance import loss_window

    mask = np.zeros((64, 64), np.float32)
    mask[20:30, 10:25] = 1.0
    alpha = torch.zeros(64, 64)
    alpha[35, 40] = 0.5  # a stray Gaussian outside the hair is still inside the loss box
    assert loss_window(mask, alpha, margin=8) == (12, 44, 2, 49)
    assert loss_window(np.zeros((64, 64)), torch.zeros(64, 64)) == (0, 64, 0, 64)


def test_canonical_root_input_identifies_strands():
    from dgh_avatar.models.appearance import check_same_architecture

    base, pts = toy_model()
    model, _ = toy_model(pe_root=3)
    assert model.cfg.input_dim() == base.cfg.input_dim() + 3 * (1 + 2 * 3) and model.cfg.uses_roots
    assert not appearance_preset("toy", "gs3d", pe_root=3).uses_roots  # baselines have no D
    o = torch.tensor([0.0, 1.6, 1.0])
    with pytest.raises(ValueError, match="canonical strand roots"):
        model(pts, o)
    with pytest.raises(ValueError, match=r"roots must be \[6, 3\]"):
        model(pts, o, roots=torch.zeros(5, 3))
    roots = pts[:, 0].clone()
    a = model(pts, o, roots=roots)
    moved = roots.clone()
    moved[2] += torch.tensor([0.01, 0.0, -0.01])
    b = model(pts, o, roots=moved)
    M = pts.shape[1] - 1
    diff = (a.sh - b.sh).abs().amax(dim=(1, 2)).reshape(6, M)
    # only strand 2's Gaussians change (blending mixes within a strand, never across strands)
    assert diff[2].min() > 1e-6 and torch.cat([diff[:2], diff[3:]]).max() == 0
    # models without the input ignore roots
    assert torch.equal(base(pts, o).sh, base(pts, o, roots=moved).sh)
    with pytest.raises(AppearanceConfigError, match="pe_root"):
        appearance_preset("toy", pe_root=-1)
    # a checkpoint config written before the field existed reads as pe_root = 0
    old = {k: v for k, v in base.cfg.to_dict().items() if k != "pe_root"}
    check_same_architecture(old, base.cfg)
    with pytest.raises(AppearanceConfigError, match="pe_root"):
        check_same_architecture(old, model.cfg)


def test_canonical_roots_undo_the_head_pose():
    from dgh_avatar.models.appearance import canonical_roots
    from dgh_avatar.motion import HeadPose

    pts = strands().numpy()
    pose = HeadPose.from_euler(yaw=35.0, pitch=-12.0, roll=8.0, translation=(0.02, -0.01, 0.03))
    posed = pose.apply(pts)
    assert np.abs(posed[:, 0] - pts[:, 0]).max() > 0.01
    np.testing.assert_allclose(canonical_roots(posed, pose), pts[:, 0], atol=1e-6)
    np.testing.assert_allclose(canonical_roots(torch.from_numpy(posed)), posed[:, 0], atol=0)


def test_baseline_architecture_check_ignores_the_neural_fields():
    from dgh_avatar.models.appearance import check_same_architecture

    old = appearance_preset("cpu", "gs3d", pe_root=0, mlp_hidden=(64, 64, 64)).to_dict()
    check_same_architecture(old, appearance_preset("cpu", "gs3d"))  # D's widths do not shape a baseline
    with pytest.raises(AppearanceConfigError, match="radius"):
        check_same_architecture(old, appearance_preset("cpu", "gs3d", radius=1e-3))
    with pytest.raises(AppearanceConfigError, match="mlp_hidden"):
        check_same_architecture(appearance_preset("cpu", "full", mlp_hidden=(64, 64, 64)).to_dict(), appearance_preset("cpu"))
