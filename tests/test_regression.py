"""Regression references of the whole chain on the toy avatar with the shipped checkpoints.

Shipped Stage I (+ Stage II when shipped) checkpoints -> toy avatar -> fixed random head motion:
strand positions at frames 0, 2 and 5, one merged PLY frame (a fixed subset of its Gaussians, every
field), and one image rendered with the software rasterizer are compared with the small files in
``tests/reference/``. Any change that alters results shows here.

Tolerances (float32 CPU arithmetic differs slightly across CPUs and thread counts):
    strands: 2e-5 m absolute (the recurrent fine stage re-feeds its outputs; observed run-to-run
    difference on one machine is 0); PLY fields: 1e-4 absolute on pre-activation values of the
    body Gaussians, 1e-3 of the hair Gaussians; image: mean |diff| <= 0.5/255 and max |diff| <=
    8/255 over pixels.
    Why the hair's PLY tolerance is wider: its rotations, and through the appearance MLP's tangent
    and view inputs its opacities and SH, are functions of segment directions, which turn a
    position difference into an angle divided by the segment length (~4 mm here). On a fresh
    machine (session 10, same pinned packages) the strands differed from the references by 2e-6 m
    and the hair fields by up to 2.8e-4 (quats 1.8e-4, logit opacity 2.8e-4, SH 2.2e-4), while the
    body fields stayed within 1e-4; the strand tolerance (2e-5 m) alone would allow ~5e-3.

When a change is intended, regenerate the references and commit them with the change:

    DGH_UPDATE_REFERENCES=1 .venv/bin/pytest tests/test_regression.py
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

REF = Path(__file__).resolve().parent / "reference"
UPDATE = os.environ.get("DGH_UPDATE_REFERENCES") == "1"
FRAMES = (0, 2, 5)
HAIR_LAYER = 1  # the merged cloud's "layer" extra: 0 the body's Gaussians, 1 the hair's
SEED = 0


def _chain():
    from dgh_avatar.camera import Camera
    from dgh_avatar.motion import random_motion
    from dgh_avatar.pretrained import available, load_demo_avatar
    from dgh_avatar.render.rasterize import render_cloud, to_uint8

    if "straight" not in available():
        pytest.fail("the shipped straight checkpoints are missing from dgh_avatar/checkpoints/ (scripts/train_stage1_cpu.sh)")
    torch.manual_seed(SEED)
    avatar = load_demo_avatar("straight", strands=200, model="learned", body_gaussians=2000, seed=SEED)
    cam = Camera.orbit([0.0, 1.45, 0.0], 1.3, 30.0, 8.0, width=96, height=96, fov_y_deg=40)
    hair = avatar.layers["hair"]
    # the reference Stage II path (the fast default is tested against it: tests/test_fast_appearance.py)
    hair.appearance = getattr(hair.appearance, "reference", hair.appearance)
    hair.view_origin = cam.position.numpy()
    motion = random_motion(max(FRAMES) + 1, fps=30, seed=SEED)
    avatar.reset()
    strands, cloud = {}, None
    for t in range(len(motion)):
        cloud, frames = avatar.step(motion[t])
        if t in FRAMES:
            strands[t] = frames["hair"].strands.copy()
    with torch.no_grad():
        image = to_uint8(render_cloud(cloud, cam, background=(1.0, 1.0, 1.0), return_depth=False).rgb)
    return strands, cloud, image, hair


@pytest.fixture(scope="module")
def chain():
    return _chain()


def _cloud_arrays(cloud) -> dict[str, np.ndarray]:
    idx = np.arange(0, len(cloud), 7)  # a fixed subset keeps the reference file small
    sub = cloud.select(torch.from_numpy(idx))
    return {"means": sub.means.numpy(), "quats": sub.quats.numpy(), "log_scales": sub.log_scales.numpy(),
            "logit_opacities": sub.logit_opacities.numpy(), "sh": sub.sh.numpy(),
            "layer": np.asarray(sub.extras["layer"]), "count": np.int64(len(cloud))}


def _save(name: str, **arrays) -> None:
    REF.mkdir(exist_ok=True)
    np.savez_compressed(REF / name, **arrays)


def _load(name: str) -> dict[str, np.ndarray]:
    path = REF / name
    if not path.exists():
        pytest.fail(f"{path} is missing; create it with DGH_UPDATE_REFERENCES=1 pytest tests/test_regression.py")
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def test_strands_match_reference(chain):
    strands, _, _, hair = chain
    got = {f"frame_{t}": s.astype(np.float32) for t, s in strands.items()}
    if UPDATE:
        _save("regression_strands.npz", **got, kind=np.array(type(hair).__name__))
    ref = _load("regression_strands.npz")
    assert str(ref["kind"]) == type(hair).__name__
    for k, v in got.items():
        np.testing.assert_allclose(v, ref[k], rtol=0, atol=2e-5, err_msg=k)


def test_merged_ply_frame_matches_reference(chain, tmp_path):
    from dgh_avatar.adapters import read_ply, write_ply

    _, cloud, _, _ = chain
    # through the file: what a user's viewer reads
    path = tmp_path / "frame.ply"
    export = cloud.detach()
    export.extras = {"layer": cloud.extras["layer"]}
    write_ply(path, export)
    got = _cloud_arrays(read_ply(path))
    if UPDATE:
        _save("regression_frame.npz", **got)
    ref = _load("regression_frame.npz")
    assert int(got["count"]) == int(ref["count"])
    np.testing.assert_array_equal(got["layer"], ref["layer"])
    hair = got["layer"] == HAIR_LAYER
    assert hair.any() and (~hair).any()
    for k in ("means", "quats", "log_scales", "logit_opacities", "sh"):
        np.testing.assert_allclose(got[k][~hair], ref[k][~hair], rtol=0, atol=1e-4, err_msg=f"{k} (body)")
        np.testing.assert_allclose(got[k][hair], ref[k][hair], rtol=0, atol=1e-3, err_msg=f"{k} (hair)")


def test_rendered_image_matches_reference(chain):
    from PIL import Image

    _, _, image, _ = chain
    path = REF / "regression_render.png"
    if UPDATE:
        REF.mkdir(exist_ok=True)
        Image.fromarray(image).save(path)
    if not path.exists():
        pytest.fail(f"{path} is missing; create it with DGH_UPDATE_REFERENCES=1 pytest tests/test_regression.py")
    ref = np.asarray(Image.open(path).convert("RGB"), np.float64)
    diff = np.abs(image.astype(np.float64) - ref)
    assert (image < 250).any(axis=-1).mean() > 0.05  # the avatar is in view, not a blank image
    assert diff.mean() <= 0.5 and diff.max() <= 8, f"mean {diff.mean():.3f}, max {diff.max():.0f} (of 255)"


def test_learned_hair_stays_outside_the_body(chain):
    """Hair driven through LayeredAvatar with the shipped model and the default projection never
    ends inside the toy body by more than one collider voxel (6 mm, the resolution of Stage I's
    collision proxy), and almost no hair point is inside at all."""
    from dgh_avatar.motion import random_motion

    _, _, _, hair = chain
    body = hair.dynamics.body
    motion = random_motion(10, fps=30, seed=4)
    hair.reset()
    shares, deepest = [], []
    for t in range(len(motion)):
        pts = hair.step(motion[t]).strands.reshape(-1, 3)
        d = body.sdf(pts, motion[t])
        shares.append(float((d < 0).mean()))
        deepest.append(float(d.min()))
    assert min(deepest) > -0.006, deepest
    assert np.mean(shares) < 1e-3, shares
