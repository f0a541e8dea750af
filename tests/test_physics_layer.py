"""The physics hair layer (dgh_avatar.physics_layer) and the voxelized-body collider it runs against.

Known answers: the toy avatar (metric, y up, neck joint (0, 1.5, 0)); its Gaussians voxelized by
prepare_avatar give the body; the layer's first frame after reset is the settled groom placed
rigidly at the pose; the simulator is deterministic, so two runs agree bitwise.
"""
from __future__ import annotations

import numpy as np
import pytest

from dgh_avatar.layer import LayeredAvatar, LayerFrame
from dgh_avatar.motion import DEFAULT_PIVOT, HeadMotion, HeadPose
from dgh_avatar.physics_layer import PhysicsHairLayer, PhysicsLayerError, pick_guides
from dgh_avatar.sim import BodyCollider, SimConfig, SimulationError
from dgh_avatar.toy import make_groom, toy_body, toy_body_gaussians, toy_sdf
from dgh_avatar.volume import Grid

SIM = SimConfig(settle_frames=40)


@pytest.fixture(scope="module")
def body():
    return toy_body()


@pytest.fixture(scope="module")
def avatar(body):
    from dgh_avatar.adapters.avatar import prepare_avatar

    cloud = toy_body_gaussians(body, 6000, seed=0)
    return prepare_avatar(cloud, up="+y", front="+z", scale=1.0, pivot=DEFAULT_PIVOT, voxel_size=0.006)


@pytest.fixture(scope="module")
def groom(body, avatar):
    """A curly toy groom placed on the voxelized head as a user's groom is (roots 1 mm outside)."""
    from dgh_avatar.adapters.avatar import fit_groom_to_head

    return fit_groom_to_head(make_groom("curly", 60, 12, seed=0, body=body), avatar).groom


def shake(frames: int = 24, yaw: float = 50.0, pitch: float = 20.0) -> HeadMotion:
    """A fast head shake and nod (a full swing in under a second): hair swings into the body."""
    t = np.arange(frames) / 30.0
    rv = np.stack([np.deg2rad(pitch) * np.sin(2 * np.pi * 1.5 * t), np.deg2rad(yaw) * np.sin(2 * np.pi * 1.2 * t),
                   np.zeros_like(t)], 1)
    return HeadMotion(rv, np.zeros((frames, 3)), np.asarray(DEFAULT_PIVOT), 30.0)


@pytest.fixture(scope="module")
def layer(avatar, groom):
    return PhysicsHairLayer.from_groom(groom, avatar.collider, max_guides=20, sim_config=SIM)


def test_contract_first_frame_is_the_settled_groom_at_the_pose(layer, groom):
    assert layer.num_strands == groom.num_strands == 60 and layer.guides.shape == (20, 12, 3)
    layer.reset()
    pose = HeadPose.from_euler(yaw=20.0, pivot=DEFAULT_PIVOT)
    f = layer.step(pose)
    assert isinstance(f, LayerFrame)
    assert f.strands.shape == (60, 12, 3) and f.strands.dtype == np.float32
    assert len(f.gaussians) == 60 * 11
    # guides: the settled shape (hanging: it moved from the gravity-free groom), rigidly at the pose
    np.testing.assert_allclose(layer.sim.points(), pose.apply(layer.settled), atol=1e-5)
    sag = np.linalg.norm(layer.settled - layer.guides, axis=-1).max()
    assert sag > 0.005, sag
    # roots stay on the head: the first vertices follow the pose exactly
    np.testing.assert_allclose(f.strands[:, 0], pose.apply(groom.points[:, 0]), atol=1e-5)
    assert set(layer.timings) == {"simulate", "interpolate", "project", "appearance"}


def test_hair_moves_non_rigidly_and_keeps_lengths(layer):
    m = shake(12)
    layer.reset()
    frames = [layer.step(m[i]).strands for i in range(len(m))]
    rigid = m[len(m) - 1].apply(layer.sim.settled)
    g = layer.sim.points()
    lag = np.linalg.norm(g[:, -1] - rigid[:, -1], axis=-1).mean()
    assert lag > 0.01, lag  # tips lag behind a fast head (> 1 cm)
    seg = np.linalg.norm(np.diff(g, axis=1), axis=-1)
    np.testing.assert_allclose(seg, layer.sim.rest_len, rtol=1e-4)
    assert all(np.isfinite(f).all() for f in frames)


def test_collisions_against_the_voxelized_body(avatar, layer):
    """No rendered hair point deeper than one voxel inside the voxelized body on a fast shake."""
    voxel = float(avatar.grid.size.max())
    m = shake(24)
    layer.reset()
    worst, inside = 0.0, 0.0
    for i in range(len(m)):
        f = layer.step(m[i])
        d = avatar.collider.sdf(f.strands.reshape(-1, 3), m[i])
        worst = min(worst, float(d.min()))
        inside = max(inside, float((d < 0).mean()))
    assert worst > -voxel, (worst, voxel)
    assert inside < 0.01, inside
    # the same hair without a body goes through it: the test can fail
    free = PhysicsHairLayer(layer.guides, None, render_groom=layer.canonical, sim_config=SIM, settled=None)
    free.reset()
    deepest = min(float(avatar.collider.sdf(free.step(m[i]).strands.reshape(-1, 3), m[i]).min()) for i in range(len(m)))
    assert deepest < -voxel, deepest


def test_deterministic_and_reset_replays_the_sequence(avatar, groom, layer):
    m = shake(8)
    layer.reset()
    a = [layer.step(m[i]) for i in range(len(m))]
    layer.reset()
    b = [layer.step(m[i]) for i in range(len(m))]
    other = PhysicsHairLayer.from_groom(groom, avatar.collider, max_guides=20, sim_config=SIM)
    c = [other.step(m[i]) for i in range(len(m))]
    for x, y, z in zip(a, b, c):
        assert np.array_equal(x.strands, y.strands) and np.array_equal(x.strands, z.strands)
        assert np.array_equal(x.gaussians.means.numpy(), z.gaussians.means.numpy())
    np.testing.assert_array_equal(layer.settled, other.settled)
    # a given settled shape is used as is (no second settle)
    again = PhysicsHairLayer(layer.guides, avatar.collider, render_groom=layer.canonical, sim_config=SIM,
                             settled=layer.settled)
    assert again.settle_seconds == 0.0
    assert np.array_equal(again.step(m[0]).strands, a[0].strands)


def test_in_a_layered_avatar(avatar, layer):
    av = LayeredAvatar(avatar.cloud, {"hair": layer})
    av.reset()
    merged, frames = av.step(HeadPose.from_euler(yaw=10.0, pivot=avatar.pivot))
    assert len(merged) == len(avatar.cloud) + len(frames["hair"].gaussians)
    assert set(np.unique(merged.extras["layer"]).tolist()) == {0, 1}


def test_bad_input_is_refused(layer, groom):
    with pytest.raises(PhysicsLayerError, match="colors"):
        PhysicsHairLayer(layer.guides, None, colors=np.zeros((3, 3)), sim_config=SIM)
    with pytest.raises(PhysicsLayerError, match="settled"):
        PhysicsHairLayer(layer.guides, None, settled=np.zeros((2, 12, 3)), sim_config=SIM)
    with pytest.raises(PhysicsLayerError, match="guides"):
        PhysicsHairLayer(np.zeros((4, 1, 3)), None)
    assert pick_guides(10, None).tolist() == list(range(10))
    assert pick_guides(10, 3).tolist() == [0, 4, 9]


# ---------------------------------------------------------------------- BodyCollider.from_grid with head weights
@pytest.fixture(scope="module")
def toy_grid():
    g = Grid.with_voxel_size(np.array([-0.25, 1.05, -0.2]), np.array([0.25, 1.8, 0.2]), 0.008)
    vol = toy_sdf(g.points(np.float64).reshape(-1, 3)).reshape(g.shape).astype(np.float32)
    y = g.points(np.float64)[..., 1]
    w = np.clip((y - 1.47) / 0.06, 0, 1)  # head above the neck band
    return g, vol, w


def test_from_grid_split_is_exact_at_rest_and_turns_the_head(toy_grid, body):
    g, vol, w = toy_grid
    col = BodyCollider.from_grid(vol, g, pivot=DEFAULT_PIVOT, head_weights=w)
    assert col.head is not None and col.torso is not None
    q = g.points(np.float64).reshape(-1, 3)[::7]
    np.testing.assert_allclose(col.sdf(q), vol.reshape(-1)[::7], atol=1e-5)
    # posed (turned and nodding): the head's surface turns with the head ...
    pose = HeadPose.from_euler(yaw=60.0, pitch=40.0, pivot=DEFAULT_PIVOT)
    head_pts = body.vertices[body.head_weights > 0.999][::10].astype(np.float64)
    assert np.abs(col.sdf(pose.apply(head_pts), pose)).mean() < 0.006
    # ... and the shoulders stay where they are
    sh = body.vertices[(body.head_weights < 1e-3) & (body.vertices[:, 1] > 1.3)][::10].astype(np.float64)
    assert np.abs(col.sdf(sh, pose)).mean() < 0.006
    # a one-part grid (no weights) moves everything or nothing
    static = BodyCollider.from_grid(vol, g)
    assert static.head is None and np.abs(static.sdf(pose.apply(head_pts), pose)).mean() > 0.01


def test_from_grid_checks_its_input(toy_grid):
    g, vol, w = toy_grid
    with pytest.raises(SimulationError, match="one per voxel"):
        BodyCollider.from_grid(vol, g, head_weights=w[:-1])
    with pytest.raises(SimulationError, match="not both"):
        BodyCollider.from_grid(vol, g, part="head", head_weights=w)
    only_torso = BodyCollider.from_grid(vol, g, head_weights=np.zeros_like(w))
    assert only_torso.head is None and only_torso.torso is not None


# ---------------------------------------------------------------------- dgh animate --model xpbd
def test_cli_animate_xpbd_on_a_y_down_centimetre_capture(tmp_path):
    """A real-style capture (the toy avatar y-down, in centimetres, as COLMAP-style captures come):
    the physics layer runs end to end on its voxelized body, hair on the head, < 1% inside."""
    import json

    from scipy.spatial.transform import Rotation

    from dgh_avatar.adapters.ply import write_ply
    from dgh_avatar.cli import main

    R = Rotation.from_euler("x", 180, degrees=True).as_matrix()
    cloud = toy_body_gaussians(count=8000, seed=0)
    cap = cloud.transform(R, scale=100.0)
    write_ply(tmp_path / "capture.ply", cap)
    pivot = R @ np.asarray(DEFAULT_PIVOT) * 100.0
    out = tmp_path / "frames"
    rc = main(["animate", "--model", "xpbd", "--avatar", str(tmp_path / "capture.ply"), "--up=-y", "--front=-z",
               "--scale", "0.01", "--pivot", ",".join(f"{v:g}" for v in pivot), "--strands", "60", "--guides", "20",
               "--vertices", "12", "--frames", "6", "--no-video", "--no-preview", "--out", str(out)])
    assert rc == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["frames"] == 6 and "xpbd" in rep["hair_model"]
    assert rep["metrics"]["penetration"] < 0.01
    pts = np.load(out / "strands_hair.npz")["points"]
    assert pts.shape == (6, 60, 12, 3)
    # on the head: roots within 2 cm of the scalp's height band (above the neck pivot)
    assert (pts[0, :, 0, 1] > DEFAULT_PIVOT[1]).all()
