"""Deformation metrics against hand-made cases and brute force."""
from __future__ import annotations

import numpy as np
import pytest

from dgh_avatar.metrics import (UNITS, bbox_diagonal, chamfer_distance, chamfer_distance_reference, chamfer_sequence,
                                flow_error, flow_error_per_step, l2_error, l2_per_frame, penetration_rate)


def test_l2_known_values():
    gt = np.zeros((2, 3, 3))
    pred = gt.copy()
    pred[0, 0] = [3.0, 4.0, 0.0]  # one point 5 away
    assert l2_error(pred, gt) == pytest.approx(5.0 / 6)
    assert l2_error(pred, gt, diag=2.0) == pytest.approx(5.0 / 12)
    np.testing.assert_allclose(l2_per_frame(pred, gt), [5.0 / 3, 0.0])
    with pytest.raises(ValueError):
        l2_error(pred, gt[:1])
    with pytest.raises(ValueError):
        l2_error(pred, gt, diag=0.0)


def test_bbox_diagonal():
    assert bbox_diagonal(np.array([[0, 0, 0], [1, 2, 2.0]])) == pytest.approx(3.0)
    with pytest.raises(ValueError):
        bbox_diagonal(np.zeros((0, 3)))


def test_chamfer_matches_brute_force_and_conventions():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(200, 3)), rng.normal(size=(150, 3)) + 0.3
    for sq in (False, True):
        assert chamfer_distance(a, b, 2.0, sq) == pytest.approx(chamfer_distance_reference(a, b, 2.0, sq), rel=1e-9)
    assert chamfer_distance(a, a) == 0.0
    # hand case: two single points 2 apart -> 2 (not squared), 4 (squared)
    p, q = np.zeros((1, 3)), np.array([[2.0, 0, 0]])
    assert chamfer_distance(p, q) == pytest.approx(2.0)
    assert chamfer_distance(p, q, squared=True) == pytest.approx(4.0)
    # symmetric, and order-free (no correspondence needed)
    assert chamfer_distance(a, b) == pytest.approx(chamfer_distance(b, a[::-1]))
    seq = chamfer_sequence(np.stack([a, a]), np.stack([a, a + 1.0]))
    assert seq.shape == (2,) and seq[0] == 0 and seq[1] > 0
    with pytest.raises(ValueError):
        chamfer_distance(np.zeros((0, 3)), b)


def test_flow_error_per_step_hand_case():
    gt = np.zeros((3, 2, 3))
    gt[1] = 1.0  # everything moves by (1, 1, 1) between frame 0 and 1, then stays
    gt[2] = 1.0
    pred = gt.copy()
    pred[2, 0] = [1.0, 1.0, 4.0]  # point 0 overshoots by 3 in z at the last step
    f = flow_error_per_step(pred, gt)
    np.testing.assert_allclose(f, [0.0, 1.5])  # mean over the two points
    assert flow_error(pred, gt, diag=3.0) == pytest.approx(0.25)
    # a rigid offset that stays constant has no flow error
    assert flow_error(gt + 0.5, gt) == pytest.approx(0.0)
    with pytest.raises(ValueError):
        flow_error_per_step(pred[:1], gt[:1])


def test_penetration_rate_with_sphere():
    pts = np.array([[0, 0, 0], [0.5, 0, 0], [2, 0, 0], [0, 3, 0.0]])
    sdf = lambda p: np.linalg.norm(p, axis=1) - 1.0  # noqa: E731
    assert penetration_rate(pts, sdf) == pytest.approx(0.5)
    assert penetration_rate(pts, sdf(pts)) == pytest.approx(0.5)
    with pytest.raises(ValueError):
        penetration_rate(pts, np.zeros(3))


def test_units_are_stated():
    assert set(UNITS) == {"l2", "chamfer", "flow", "penetration"}
    assert "not squared" in UNITS["chamfer"] and "diagonal" in UNITS["l2"]
