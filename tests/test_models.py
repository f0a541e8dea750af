"""Stage I networks: encodings, U-Net, attention, coarse/fine models, configs, head-centric volumes."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dgh_avatar.models import (CoarseConfig, CoarseModel, ConfigError, FineConfig, FineModel, LatentCrossAttention,
                               UNet3D, count_parameters, positional_encoding, preset)
from dgh_avatar.models.config import check_same_architecture, config_from_dict
from dgh_avatar.models.encodings import positional_encoding_dim
from dgh_avatar.models.volumes import body_sdf_volume, hair_distance_volume, head_grid, voxel_size
from dgh_avatar.volume import Grid

torch.set_num_threads(1)


def _grid(res=32):
    return Grid(np.array([-0.25, 1.3, -0.25]), np.array([0.25, 1.8, 0.25]), res)


# ---------------------------------------------------------------------- encodings
def test_positional_encoding_values_and_dims():
    x = torch.tensor([[0.25, -0.5, 1.0]])
    e = positional_encoding(x, 2)
    assert e.shape == (1, positional_encoding_dim(3, 2)) == (1, 15)
    assert torch.allclose(e[0, :3], x[0])
    # layout: x, the sines of every frequency (frequency-major), then the cosines
    expect_sin = torch.sin(torch.stack([math.pi * x[0], 2 * math.pi * x[0]])).reshape(-1)
    expect_cos = torch.cos(torch.stack([math.pi * x[0], 2 * math.pi * x[0]])).reshape(-1)
    assert torch.allclose(e[0, 3:9], expect_sin, atol=1e-6)
    assert torch.allclose(e[0, 9:], expect_cos, atol=1e-6)
    assert torch.equal(positional_encoding(x, 0), x)
    assert positional_encoding(torch.zeros(4, 5, 3), 10).shape == (4, 5, 63)  # NeRF's 63 for L = 10
    with pytest.raises(ValueError):
        positional_encoding(x, -1)


# ---------------------------------------------------------------------- U-Net
@pytest.mark.parametrize("output_level", [0, 1])
def test_unet_shapes_and_gradients(output_level):
    u = UNet3D(1, 16, base=4, levels=4, output_level=output_level)
    x = torch.rand(2, 1, 32, 32, 32, requires_grad=True)
    y = u(x)
    r = 32 // 2 ** output_level
    assert y.shape == (2, 16, r, r, r)
    y.square().mean().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all()
    assert u.channels == [4, 8, 16, 32]  # F, 2F, 4F, 8F
    feats = u.encode(x.detach())
    assert [f.shape[-1] for f in feats] == [32, 16, 8, 4, 2]


def test_unet_input_checks_and_inject():
    u = UNet3D(1, 16, base=4, levels=4)
    with pytest.raises(ValueError, match="divisible"):
        u(torch.rand(1, 1, 24, 24, 24))
    with pytest.raises(ValueError, match=r"\[B, 1"):
        u(torch.rand(1, 2, 32, 32, 32))
    x = torch.rand(1, 1, 32, 32, 32)
    seen = {}

    def hook(level, h):
        seen[level] = h.shape
        return torch.zeros_like(h)

    a = u(x, inject=(2, hook))
    b = u(torch.rand(1, 1, 32, 32, 32), inject=(2, hook))
    assert seen[2] == (1, 8, 8, 8, 8)
    # zeroed level-2 features: the deeper levels no longer depend on the input, only the skips do
    assert not torch.allclose(a, b)
    assert len(u.encode(x, stop_at=2)) == 3


def test_cross_attention_starts_as_identity_and_mixes_after_training():
    att = LatentCrossAttention(8, dim=16, heads=2)
    q, kv = torch.rand(2, 8, 4, 4, 4), torch.rand(2, 8, 4, 4, 4)
    assert torch.allclose(att(q, kv), kv)  # zero-initialised output projection
    torch.nn.init.normal_(att.out.weight)
    out = att(q, kv)
    assert out.shape == kv.shape and not torch.allclose(out, kv)
    # queries matter: another t-2 grid changes the result
    assert not torch.allclose(att(torch.rand(2, 8, 4, 4, 4), kv), out)
    with pytest.raises(ValueError):
        att(torch.rand(2, 8, 2, 2, 2), kv)


# ---------------------------------------------------------------------- models
def test_coarse_model_forward_and_chunk_invariance():
    cfg = preset("toy")
    m = CoarseModel(cfg, _grid(32), displacement_scale=0.02).eval()
    hv, bv = torch.rand(1, 32, 32, 32) * 0.02, torch.rand(1, 32, 32, 32) * 0.1 - 0.03
    pts = torch.rand(1, 100, 3) * 0.4 + torch.tensor([-0.2, 1.35, -0.2])
    pose = torch.zeros(1, 6)
    with torch.no_grad():
        feats = m.encode(hv, bv)
        assert feats.shape == (1, 32, 16, 16, 16)  # E_pose ++ E_hair at R/2 for the toy preset
        full = m.decode_points(feats, pts, pose)
        parts = torch.cat([m.decode_points(feats, pts[:, :37], pose), m.decode_points(feats, pts[:, 37:], pose)], 1)
    assert full.shape == (1, 100, 3)
    assert torch.allclose(full, parts, atol=1e-6)  # per-point: any strand count, any chunking
    assert m.in_dim == 2 * 16 + positional_encoding_dim(3, cfg.pe_freqs) + 6
    with pytest.raises(ValueError):
        CoarseModel(cfg, _grid(64))


def test_fine_model_variants():
    g = _grid(32)
    hv = torch.rand(1, 32, 32, 32) * 0.02
    pts = torch.rand(1, 50, 3) * 0.4 + torch.tensor([-0.2, 1.35, -0.2])
    pose, flow, anchor = torch.zeros(1, 6), torch.zeros(1, 50, 3), torch.rand(1, 50, 3) * 0.01
    for att in (True, False):
        cfg = preset("toy", "fine", use_attention=att)
        m = FineModel(cfg, g).eval()
        with torch.no_grad():
            out = m(hv, hv, hv, pts, pose, flow, anchor)
        assert out.shape == (1, 50, 3) and torch.isfinite(out).all()
        assert (m.attention is not None) == att
    with pytest.raises(ValueError, match="anchor"):
        FineModel(preset("toy", "fine"), g)(hv, hv, hv, pts, pose, flow, None)
    # the paper's literal D*: no anchor, the network output is the flow
    m = FineModel(preset("toy", "fine", anchor="none", flow_base="zero"), g).eval()
    with torch.no_grad():
        assert m(hv, hv, hv, pts, pose, flow).shape == (1, 50, 3)
    with pytest.raises(ConfigError, match="needs an anchor"):
        preset("toy", "fine", anchor="none", flow_base="anchor")
    # flow bases: with a zero output scale the flow is exactly the base
    prev = torch.rand(1, 50, 3) * 0.003
    for base, want in (("previous", prev), ("anchor", anchor), ("zero", torch.zeros_like(prev))):
        m = FineModel(preset("toy", "fine", flow_base=base), g, output_scale=0.0).eval()
        with torch.no_grad():
            assert torch.allclose(m(hv, hv, hv, pts, pose, prev, anchor), want), base


def test_parameter_counts_and_paper_widths():
    counts = {}
    for p in ("toy", "cpu", "paper"):
        cfg = preset(p)
        r = cfg.volume.resolution
        m = CoarseModel(cfg, _grid(r))
        counts[p] = count_parameters(m)
        widths = [layer.out_features for layer in m.mlp.layers] + [m.mlp.last.out_features]
        assert widths == list(cfg.mlp_hidden) + [3]
    assert preset("paper").mlp_hidden == (512, 512, 256, 128)  # appendix B.1: [176, 512, 512, 256, 128, 3]
    assert counts["toy"] < counts["cpu"] < counts["paper"]


def test_sampling_half_resolution_feature_grid_at_voxel_centres():
    m = CoarseModel(preset("toy"), _grid(32))
    half = Grid(m.grid.min, m.grid.max, 16)
    vol = torch.rand(1, 3, 16, 16, 16)
    idx = np.array([[0, 0, 0], [5, 9, 2], [15, 15, 15], [7, 3, 12]])
    pts = torch.from_numpy(half.grid_to_world(idx)).float()[None]
    got = m.sample(vol, pts)[0]
    want = vol[0, :, idx[:, 0], idx[:, 1], idx[:, 2]].T
    assert torch.allclose(got, want, atol=1e-5)


# ---------------------------------------------------------------------- configs
def test_config_round_trip_and_errors():
    for kind in ("coarse", "fine"):
        for p in ("toy", "cpu", "paper"):
            c = preset(p, kind)
            d = c.to_dict()
            assert config_from_dict(d) == c
            assert isinstance(d["mlp_hidden"], list)
    with pytest.raises(ConfigError, match="unknown preset"):
        preset("huge")
    with pytest.raises(ConfigError, match="unknown"):
        CoarseConfig.from_dict({**preset("toy").to_dict(), "bogus": 1})
    with pytest.raises(ConfigError, match="fine"):
        CoarseConfig.from_dict(preset("toy", "fine").to_dict())
    with pytest.raises(ConfigError, match="divisible"):
        preset("toy", volume={"resolution": 40})
    with pytest.raises(ConfigError, match=r"mlp_hidden.*checkpoint"):
        check_same_architecture(preset("toy").to_dict(), preset("cpu"))
    # training fields may differ (e.g. train longer on resume)
    check_same_architecture(preset("toy").to_dict(), preset("toy", steps=10_000, lr=1e-4))
    assert preset("cpu").lr == 1e-4 and preset("paper").lr == 1e-4  # the paper's learning rate
    assert preset("cpu").lambda_sdf == 0.01 and preset("cpu").lambda_point == 1.0
    assert preset("paper", "fine").attention_level() == 4 and preset("cpu", "fine").attention_level() == 3
    assert isinstance(preset("toy", "fine"), FineConfig)


# ---------------------------------------------------------------------- volumes
def test_hair_distance_volume_matches_exact_in_band():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(500, 3)) * 0.05 + np.array([0.0, 1.55, 0.0])
    grid = head_grid(pts, np.array([0, 1.5, 0]), 32)
    vs = voxel_size(grid)
    trunc = 6 * vs
    fast = hair_distance_volume(pts, grid, trunc)
    exact = hair_distance_volume(pts, grid, trunc, exact=True)
    assert fast.shape == grid.shape and fast.dtype == np.float32
    near = exact < 0.5 * vs  # within the exact band by construction
    assert near.any()
    np.testing.assert_allclose(fast[near], exact[near], atol=1e-6)
    assert np.abs(fast - exact).max() <= 0.87 * vs + 1e-6  # half a voxel diagonal elsewhere
    assert fast.max() <= trunc + 1e-6
    assert np.all(hair_distance_volume(np.zeros((0, 3)), grid, trunc) == np.float32(trunc))
    with pytest.raises(ValueError):
        hair_distance_volume(np.full((3, 3), np.nan), grid, trunc)


def test_head_grid_and_body_volume():
    from dgh_avatar.motion import HeadPose
    from dgh_avatar.sim.analytic import posed_sdf

    pts = np.array([[0.0, 1.3, 0.0], [0.1, 1.8, 0.2]])
    g = head_grid(pts, np.array([0.0, 1.5, 0.0]), 16, padding=0.1)
    assert g.contains(pts).all()
    assert np.allclose(g.size, g.size[0])  # cubic voxels
    pose = HeadPose.from_euler(yaw=30)
    vol = body_sdf_volume(lambda p, ps: posed_sdf(p, ps), g, pose)
    np.testing.assert_allclose(vol, posed_sdf(g.points(np.float64).reshape(-1, 3), pose).reshape(g.shape), atol=1e-6)
