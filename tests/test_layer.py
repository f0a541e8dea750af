"""Head skinning of body Gaussians, the rigid hair layer and the layered avatar."""
import numpy as np
import torch

from dgh_avatar import GaussianCloud, Groom, HeadPose, random_motion
from dgh_avatar.layer import LayeredAvatar, RigidHairLayer, skin_head
from dgh_avatar.sh import eval_sh


def body_cloud(n=40, degree=1):
    g = torch.Generator().manual_seed(0)
    means = torch.rand(n, 3, generator=g) * torch.tensor([0.3, 0.8, 0.2]) + torch.tensor([-0.15, 1.0, -0.1])
    w = np.clip((means[:, 1].numpy() - 1.4) / 0.1, 0, 1).astype(np.float32)  # 0 below the neck, 1 above
    return GaussianCloud(means, torch.randn(n, 4, generator=g), torch.full((n, 3), -4.0), torch.zeros(n),
                         torch.randn(n, (degree + 1) ** 2, 3, generator=g) * 0.2, {"head_weight": w})


def test_skin_head_moves_head_keeps_torso():
    c = body_cloud()
    pose = HeadPose.from_euler(yaw=40, pitch=10)
    s = skin_head(c, pose)
    w = c.extras["head_weight"]
    still, full = w == 0, w == 1
    assert still.any() and full.any()
    assert torch.equal(s.means[still], c.means[still]) and torch.equal(s.sh[still], c.sh[still])
    expected = torch.from_numpy(pose.apply(c.means[full].numpy().astype(np.float64))).float()
    assert torch.allclose(s.means[full], expected, atol=1e-5)
    # full-weight Gaussians look from R d as they did from d
    R = torch.from_numpy(pose.rotation).float()
    d = torch.nn.functional.normalize(torch.randn(int(full.sum()), 3), dim=-1)
    assert torch.allclose(eval_sh(s.sh[full], d @ R.T), eval_sh(c.sh[full], d), atol=1e-5)
    # partial weights land between (continuity at the neck)
    mid = (w > 0.3) & (w < 0.7)
    if mid.any():
        moved = (s.means[mid] - c.means[mid]).norm(dim=-1)
        full_move = (torch.from_numpy(pose.apply(c.means[mid].numpy().astype(np.float64))).float() - c.means[mid]).norm(dim=-1)
        assert (moved < full_move + 1e-6).all()


def test_layered_avatar_frame_and_export(tmp_path):
    strands = np.stack([np.stack([np.array([x, 1.7 - 0.01 * i, -0.05]) for i in range(6)]) for x in np.linspace(-0.05, 0.05, 4)])
    hair = RigidHairLayer(Groom.from_points(strands))
    av = LayeredAvatar(body_cloud(), {"hair": hair})
    pose = HeadPose.from_euler(yaw=30)
    cloud, frames = av.step(pose)
    assert len(cloud) == 40 + 4 * 5 and cloud.sh_degree == 1
    assert cloud.extras["layer"].tolist() == [0] * 40 + [1] * 20
    assert np.allclose(frames["hair"].strands, pose.apply(strands), atol=1e-6)
    writes = []
    rec = av.export_sequence(random_motion(3, seed=0), tmp_path, writer=lambda p, c: (writes.append((p, len(c))), p.write_bytes(b"x")))
    assert [p.name for p, _ in writes] == ["frame_00000.ply", "frame_00001.ply", "frame_00002.ply"]
    assert rec.manifest.exists() and '"hair": 1' in rec.manifest.read_text()


def test_skin_head_without_weights_says_so():
    import pytest

    c = body_cloud()
    c.extras = {}
    with pytest.raises(ValueError, match="head_weight"):
        skin_head(c, HeadPose.from_euler(yaw=10))
