"""The collider projection where the posed head meets the torso (dgh_avatar/projection.py).

The learned layer's long soak put 2.29% of the hair points inside the body at frame 583 of the seed-7
random motion (the soak's bound is 2%): the head turned 69 degrees and bowed 23 towards the shoulder.
There the distilled model's raw output lies up to 3 cm inside, 127 of its 2400 points inside both the
head and the torso grid, and the old projection (two rounds of "push along the gradient of
min(head, torso), then follow-the-leader") left 55 points inside: the push along one part's gradient
lands in the other part, and follow-the-leader after a deep push pulls points back in. The fix: the
push satisfies both parts' linearised SDFs at once, and a strand still being pushed after its rounds
gets more (up to ``MAX_ROUNDS``). Measured at that frame: 2 points inside, 0.6 mm deep.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from dgh_avatar.projection import MAX_ROUNDS, TorchCollider, _push_two_parts, project_strands, project_strands_torch
from dgh_avatar.sim import BodyCollider

MARGIN = 1e-3


def _two_planes():
    """A collider whose head and torso parts are half-spaces (planar SDFs, which trilinear
    interpolation reproduces exactly), meeting in a wedge: head inside where n1 . p < 0.01, torso
    inside where n2 . p < 0.01 (normals 60 degrees apart)."""
    n1 = np.array([0.0, -1.0, 0.0])
    n2 = np.array([np.sin(np.radians(60)), np.cos(np.radians(60)), 0.0])
    box = (np.array([-0.05, -0.05, -0.05]), np.array([0.05, 0.05, 0.05]))
    coll = BodyCollider.from_sdf_functions(lambda p: p @ n1 - 0.01, lambda p: p @ n2 - 0.01, box, box,
                                           voxel_size=0.004, pivot=np.zeros(3))
    return coll, n1, n2


def test_a_point_inside_both_parts_is_pushed_out_of_both_by_the_shortest_move():
    coll, n1, n2 = _two_planes()
    p = np.array([0.004, 0.0, 0.0])
    d1, d2 = p @ n1 - 0.01, p @ n2 - 0.01  # -0.010, -0.0065: inside both
    c = np.array([MARGIN - d1, MARGIN - d2])
    g = n1 @ n2
    a, b = np.linalg.solve([[1.0, g], [g, 1.0]], c)  # both constraints active: n_k . delta = c_k
    want = p + a * n1 + b * n2
    # the gradient of min(head, torso) is the deeper part's (the head): pushing along it alone
    # leaves the point inside the torso, which is what the old projection did
    single = p + c[0] * n1
    assert single @ n2 - 0.01 < 0
    x = p.astype(np.float32)[None, None].copy()
    assert _push_two_parts(x, 0, 0, np.eye(3), np.zeros(3), *coll.kernel_args(), MARGIN, MARGIN)  # identity pose
    np.testing.assert_allclose(x[0, 0], want, atol=2e-6)
    np.testing.assert_allclose([x[0, 0] @ n1 - 0.01, x[0, 0] @ n2 - 0.01], [MARGIN, MARGIN], atol=2e-6)


def test_a_point_near_one_part_only_gets_the_plain_push():
    coll, n1, n2 = _two_planes()
    p = np.array([0.04, 0.005, 0.0])  # head SDF -0.015; torso 27 mm outside, 19 mm after the push
    x = p.astype(np.float32)[None, None].copy()
    assert _push_two_parts(x, 0, 0, np.eye(3), np.zeros(3), *coll.kernel_args(), MARGIN, MARGIN)
    np.testing.assert_allclose(x[0, 0], p + (MARGIN - (p @ n1 - 0.01)) * n1, atol=2e-6)
    y = np.array([[[0.04, -0.02, 0.0]]], np.float32)  # 10 and 15 mm outside: untouched
    assert not _push_two_parts(y, 0, 0, np.eye(3), np.zeros(3), *coll.kernel_args(), MARGIN, MARGIN)
    np.testing.assert_array_equal(y[0, 0], np.float32([0.04, -0.02, 0.0]))


@pytest.fixture(scope="module")
def worst_frame():
    """A hard frame for the projection: 100 strands of the straight groom at frame 583 of the soak's
    seed-7 random motion, as the distilled model shipped until session 17 output it, raw (27% of the
    points inside the body), with roots, rest lengths and pose (tests/reference/crevice_frame.npz, made
    from that model's file in git history; the collider is the default body)."""
    from dgh_avatar.dynamics import default_body
    from dgh_avatar.motion import HeadPose

    z = np.load(Path(__file__).parent / "reference" / "crevice_frame.npz")
    pose = HeadPose(z["rotation"], z["translation"], z["pivot"])
    return z["raw"], z["roots"], z["rest"], default_body(), pose


def _check(out, w, most_inside):
    raw, roots, rest, coll, pose = w
    inside = float(np.mean(coll.sdf(out.reshape(-1, 3), pose) < 0))
    lengths = np.linalg.norm(np.diff(out.astype(np.float64), axis=1), axis=-1)
    assert np.abs(lengths / rest - 1).max() < 1e-4
    np.testing.assert_allclose(out[:, 0], roots, atol=1e-6)
    assert inside <= most_inside, inside
    return inside


def test_the_soaks_worst_frame_is_projected_out(worst_frame):
    raw, roots, rest, coll, pose = worst_frame
    assert float(np.mean(coll.sdf(raw.reshape(-1, 3), pose) < 0)) > 0.2  # the raw output: 27% inside
    # on the soak's own 100 strands the old projection (2 rounds, the min's gradient) left 2.29% inside, the new 2 of 2400 points
    _check(project_strands(raw, roots, rest, coll, pose), worst_frame, 0.0025)
    # more rounds alone are what most of it takes; two rounds with the two-part push leave 43 points (1.8%)
    assert float(np.mean(coll.sdf(project_strands(raw, roots, rest, coll, pose, max_rounds=2).reshape(-1, 3),
                                  pose) < 0)) > 0.01


def test_the_torch_projection_on_the_worst_frame(worst_frame):
    """The GPU path's rule, run on CPU tensors: the same fix (old torch path: 53 points inside, now 1)."""
    raw, roots, rest, coll, pose = worst_frame
    out = project_strands_torch(torch.from_numpy(raw), torch.from_numpy(roots), torch.from_numpy(rest.astype(np.float32)),
                                TorchCollider(coll, "cpu"), pose, max_rounds=MAX_ROUNDS).numpy()
    _check(out, worst_frame, 0.0025)
