"""The Layer protocol every hair layer implements, the ``collider=`` keyword (``body=`` deprecated),
and the posed body SDF volume built once per frame by the reference full model.

Real layers on toy data: the rigid layer on a procedural groom, the learned layer on the shipped
checkpoints (the distilled model and the networks) on a subset of their training groom, and the
physics layer on the analytic test body. Known answers: at the identity pose a layer's strands are
its canonical strands (rigid, first physics frame); the collider a layer reports is the object given.
"""
from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from dgh_avatar.dynamics import HairDynamics
from dgh_avatar.layer import HairLayer, Layer, LayerFrame, RigidHairLayer
from dgh_avatar.models.checkpoint import load_checkpoint
from dgh_avatar.motion import HeadPose, random_motion
from dgh_avatar.physics_layer import PhysicsHairLayer
from dgh_avatar.pretrained import checkpoint_paths
from dgh_avatar.sim import SimConfig
from dgh_avatar.sim.analytic import analytic_collider, make_strands
from dgh_avatar.toy import make_groom

torch.set_num_threads(1)
STYLE = "ponytail"  # shipped with a fine model anchored on the coarse one that samples pose features


@pytest.fixture(scope="module")
def collider():
    return analytic_collider(voxel_size=0.008)


@pytest.fixture(scope="module")
def shipped():
    paths = checkpoint_paths(STYLE)
    canonical = np.asarray(load_checkpoint(paths.coarse, "coarse")["meta"]["canonical"], np.float32)
    return paths, canonical[::25]  # 40 of the 1000 training strands: the models take any strand count


def _check_layer(layer, collider_expected, V: int):
    """What the protocol promises, on a real instance."""
    assert isinstance(layer, Layer)
    S = layer.num_strands
    assert isinstance(S, int) and S > 0
    assert layer.canonical.shape == (S, V, 3)
    assert layer.collider is collider_expected
    layer.view_origin = np.array([0.0, 1.5, 1.0], np.float32)  # settable on every layer (a viewer does this)
    layer.reset()
    pose = HeadPose.from_euler(yaw=15.0)
    f = layer.step(pose)
    assert isinstance(f, LayerFrame) and np.asarray(f.strands).shape == (S, V, 3)
    assert len(f.gaussians) == S * (V - 1)  # one Gaussian per segment
    assert isinstance(layer.timings, dict) and layer.timings and all(v >= 0 for v in layer.timings.values())
    return f


def test_rigid_layer_implements_the_protocol():
    groom = make_groom("straight", 30, 8, seed=0)
    layer = RigidHairLayer(groom)
    _check_layer(layer, None, 8)
    np.testing.assert_array_equal(layer.canonical, groom.points)
    layer.reset()
    np.testing.assert_allclose(layer.step(HeadPose.identity()).strands, groom.points, atol=1e-7)


def test_physics_layer_implements_the_protocol(collider):
    guides = make_strands(12, 8, 0.2, "straight", seed=1)
    layer = PhysicsHairLayer(guides, collider, sim_config=SimConfig(settle_frames=10))
    _check_layer(layer, collider, 8)
    np.testing.assert_array_equal(layer.canonical, guides.astype(np.float32))
    assert set(layer.timings) == {"simulate", "interpolate", "project", "appearance"}


@pytest.mark.parametrize("fast", [True, False])
def test_learned_layer_implements_the_protocol(shipped, collider, fast):
    paths, groom = shipped
    layer = HairLayer.from_checkpoints(paths.coarse, None, groom=groom, collider=collider, fast=fast, projection="none")
    assert type(layer.dynamics).__name__ == ("FastHairDynamics" if fast else "HairDynamics")
    _check_layer(layer, collider, groom.shape[1])
    np.testing.assert_array_equal(layer.canonical, groom)
    assert layer.dynamics.collider is collider and layer.dynamics.body is collider  # .body: the former name


def test_a_class_without_the_attributes_is_not_a_layer():
    class StepOnly:
        def reset(self):
            pass

        def step(self, pose):
            return None

    assert not isinstance(StepOnly(), Layer)


# ---------------------------------------------------------------- collider= (body= deprecated)
def test_body_keyword_still_works_with_a_deprecation_warning(shipped, collider):
    paths, groom = shipped
    with pytest.warns(DeprecationWarning, match=r"body= is deprecated.*use collider="):
        dyn = HairDynamics.from_checkpoints(paths.coarse, None, groom=groom, body=collider)
    assert dyn.collider is collider
    with pytest.warns(DeprecationWarning, match="collider="):
        layer = HairLayer.from_checkpoints(paths.coarse, None, groom=groom, body=collider, fast=True)
    assert layer.collider is collider
    from dgh_avatar.fast import FastHairDynamics, fast_checkpoint_for

    with pytest.warns(DeprecationWarning, match="collider="):
        fd = FastHairDynamics.from_checkpoint(fast_checkpoint_for(paths.coarse), groom=groom, body=collider)
    assert fd.collider is collider
    with pytest.raises(TypeError, match="both collider= and its deprecated name body="):
        HairDynamics.from_checkpoints(paths.coarse, None, groom=groom, body=collider, collider=collider)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the new name warns about nothing
        assert HairDynamics.from_checkpoints(paths.coarse, None, groom=groom, collider=collider).collider is collider


def test_load_hair_layer_and_the_volume_functions_take_collider(collider):
    from dgh_avatar.models.volumes import body_sdf, body_sdf_volume
    from dgh_avatar.pretrained import load_hair_layer
    from dgh_avatar.volume import Grid

    pts = np.array([[0.0, 1.62, 0.0], [0.0, 3.0, 0.0]])  # the analytic head's centre (inside), far above (outside)
    pose = HeadPose.identity()
    d = body_sdf(collider, pts, pose)
    assert d[0] < 0 < d[1]
    with pytest.warns(DeprecationWarning, match="collider="):
        np.testing.assert_array_equal(body_sdf(body=collider, points=pts, pose=pose), d)
    g = Grid(np.array([-0.1, 1.5, -0.1]), np.array([0.1, 1.7, 0.1]), 4)
    with pytest.warns(DeprecationWarning, match="collider="):
        np.testing.assert_array_equal(body_sdf_volume(body=collider, grid=g, pose=pose),
                                      body_sdf_volume(collider, g, pose))
    with pytest.warns(DeprecationWarning, match="collider="):
        layer = load_hair_layer(STYLE, model="learned", body=collider, fine=False)
    assert layer.collider is collider
    assert load_hair_layer(STYLE, model="learned", collider=collider, fine=False).collider is collider


# ---------------------------------------------------------------- one posed body volume per frame
def test_full_model_builds_the_body_volume_once_per_frame_and_gives_the_same_hair(shipped, collider, monkeypatch):
    import dgh_avatar.dynamics as dynamics_module

    paths, groom = shipped
    calls = []
    real = dynamics_module.body_sdf_volume

    def counted(c, grid, pose):
        calls.append(pose.rotvec.copy())
        return real(c, grid, pose)

    monkeypatch.setattr(dynamics_module, "body_sdf_volume", counted)

    class PerStage(HairDynamics):
        """The path before the change: the coarse anchor builds its own volume."""

        def _coarse(self, pose, tm, body_volume=None):
            return super()._coarse(pose, tm)

    motion = random_motion(4, fps=30, seed=7)
    shared = HairDynamics.from_checkpoints(paths.coarse, paths.fine, groom=groom, collider=collider, projection="none")
    assert shared.fine.cfg.anchor == "coarse" and shared.fine.e_pose is not None  # both stages need the volume
    out = shared.run(motion)
    assert len(calls) == len(motion)  # one per frame
    for i, rv in enumerate(calls):
        np.testing.assert_array_equal(rv, motion[i].rotvec)  # at that frame's pose
    calls.clear()
    per = PerStage.from_checkpoints(paths.coarse, paths.fine, groom=groom, collider=collider, projection="none")
    ref = per.run(motion)
    assert len(calls) == 2 * len(motion) - 1  # frame 0 is the coarse model alone
    np.testing.assert_array_equal(out, ref)
