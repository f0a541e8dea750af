"""The pose-space linear reference of the deformation evaluation (dgh_avatar.eval.pose_space)."""
from __future__ import annotations

import numpy as np
import pytest

from dgh_avatar.eval.deformation import Checkpoints, evaluate_deformation, markdown_report
from dgh_avatar.eval.pose_space import PoseSpaceLinear, _quadratic, motion_features, pose_features
from dgh_avatar.train.stage1 import split_data, synthetic_data


@pytest.fixture(scope="module")
def data():
    return synthetic_data(num_sequences=5, frames=20, num_strands=40, num_vertices=8, seed=3)


def test_recovers_a_displacement_that_is_quadratic_in_the_pose(data):
    z = np.concatenate([pose_features(s.rotvecs, s.translations) for s in data.sequences])
    mean, scale = z.mean(0), np.where(z.std(0) > 1e-9, z.std(0), 1.0)
    W = np.random.default_rng(0).normal(0, 0.002, (55, data.canonical.size))
    for s in data.sequences:  # replace the simulated hair with a known pose-space model
        phi = _quadratic((pose_features(s.rotvecs, s.translations) - mean) / scale)
        rigid = np.stack([s.pose(t).apply(data.canonical) for t in range(len(s))])
        s.positions = (rigid + (phi @ W).reshape(rigid.shape)).astype(np.float32)
    fit = PoseSpaceLinear.fit(data, ridge=0.0)
    s = data.sequences[2]
    np.testing.assert_allclose(fit.run(s), s.positions, atol=2e-5)


def test_fits_simulated_hair_better_than_rigid_and_reports_as_a_reference(data):
    data = synthetic_data(num_sequences=6, frames=24, num_strands=60, num_vertices=10, seed=4)
    train, test = split_data(data, 2)
    fit = PoseSpaceLinear.fit(train)
    diag = train.bbox_diagonal()
    err = lambda a, b: np.linalg.norm(a - b, axis=-1).mean() / diag  # noqa: E731
    s = train.sequences[0]
    rigid = np.stack([s.pose(t).apply(train.canonical) for t in range(len(s))])
    assert err(fit.run(s), s.positions) < 0.9 * err(rigid, s.positions)
    report = evaluate_deformation({"g": (test, Checkpoints(), train)}, methods=("rigid", "linear"), progress=False)
    m = report["grooms"]["g"]["methods"]
    assert set(m) == {"rigid", "linear"} and m["linear"]["seconds_per_frame"] > 0
    assert "Reference: a pose-space linear fit" in markdown_report(report)
    skipped = evaluate_deformation({"g": (test, Checkpoints())}, methods=("rigid", "linear"), progress=False)
    assert skipped["grooms"]["g"]["skipped"] == {"linear": "no training data given"}
    other = synthetic_data(num_sequences=3, frames=10, num_strands=30, num_vertices=10, seed=9)
    with pytest.raises(ValueError, match="groom"):
        evaluate_deformation({"g": (test, Checkpoints(), other)}, methods=("linear",), progress=False)
    with pytest.raises(ValueError, match="fitted to a groom"):
        fit.run(other.sequences[0])
    with pytest.raises(ValueError, match="ridge"):
        PoseSpaceLinear.fit(train, ridge=-1)


def test_with_head_motion_recovers_a_displacement_that_depends_on_how_the_head_moved(data):
    data = synthetic_data(num_sequences=5, frames=20, num_strands=40, num_vertices=8, seed=3)
    K = 3
    z = np.concatenate([pose_features(s.rotvecs, s.translations) for s in data.sequences])
    m = np.concatenate([motion_features(s.rotvecs, s.translations, K) for s in data.sequences])
    zs = lambda x, a: (x - a.mean(0)) / np.where(a.std(0) > 1e-9, a.std(0), 1.0)  # noqa: E731
    rng = np.random.default_rng(1)
    W = rng.normal(0, 0.002, (55, data.canonical.size))
    Wm = rng.normal(0, 0.002, (6 * K, data.canonical.size))
    for s in data.sequences:  # a known model: quadratic in the pose plus linear in the last K frames of motion
        phi = _quadratic(zs(pose_features(s.rotvecs, s.translations), z))
        mo = zs(motion_features(s.rotvecs, s.translations, K), m)
        rigid = np.stack([s.pose(t).apply(data.canonical) for t in range(len(s))])
        s.positions = (rigid + (phi @ W + mo @ Wm).reshape(rigid.shape)).astype(np.float32)
    s = data.sequences[2]
    fit = PoseSpaceLinear.fit(data, ridge=0.0, motion_history=K)
    np.testing.assert_allclose(fit.run(s), s.positions, atol=5e-5)
    static = PoseSpaceLinear.fit(data, ridge=0.0)  # the pose alone cannot tell how the head got there
    assert np.abs(static.run(s) - s.positions).max() > 20 * np.abs(fit.run(s) - s.positions).max()
    assert motion_features(s.rotvecs, s.translations, 0).shape == (len(s), 0)
    with pytest.raises(ValueError, match="motion_history"):
        PoseSpaceLinear.fit(data, motion_history=-1)
    train, test = split_data(data, 2)
    report = evaluate_deformation({"g": (test, Checkpoints(), train)}, methods=("rigid", "linear", "linear_motion"),
                                  progress=False, linear_motion_history=K)
    r = report["grooms"]["g"]["methods"]
    assert r["linear_motion"]["motion_history"] == K and r["linear_motion"]["l2"] < 0.5 * r["linear"]["l2"]
    assert "last 3 frames" in markdown_report(report)
