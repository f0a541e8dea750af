"""The pose-space linear reference of the deformation evaluation (dgh_avatar.eval.pose_space)."""
from __future__ import annotations

import numpy as np
import pytest

from dgh_avatar.eval.deformation import Checkpoints, evaluate_deformation, markdown_report
from dgh_avatar.eval.pose_space import PoseSpaceLinear, _quadratic, pose_features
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
