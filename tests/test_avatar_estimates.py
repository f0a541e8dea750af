"""Estimates that know when they are unsure, geometry head weights, grooms fitted to real-style heads.

Real-style captures (tests/avatar_captures.py) are the toy avatar with what real files have: a
y-down centimetre or z-up metre frame, a plinth under the bust, a full body, a nose and a chin that
reaches below the neck joint. Known answers: the toy's neck joint (0, 1.5, 0) and its frames.
"""
from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from avatar_captures import R_YDOWN, R_ZUP, SHIFT, capture, splats, with_face, with_full_body, with_plinth
from dgh_avatar.adapters.avatar import (CONFIDENCE_THRESHOLDS, AvatarError, UnsureEstimateError,
                                        before_after_preview, face_shear, fit_groom_to_head, head_weights,
                                        inside_share, prepare_avatar, treat_baked_hair)
from dgh_avatar.adapters.ply import read_ply
from dgh_avatar.motion import DEFAULT_PIVOT
from dgh_avatar.toy import make_groom, toy_body, toy_body_gaussians

DATA = Path(__file__).parents[2] / "shared" / "data"
DONUT = DATA / "gs_sh0_mipsplatting_donut_45624_nonormals.ply"
PIVOT_TOL = 0.02  # metres (measured 1..7 mm on these captures)
FRAMES = {"y-down-cm": (R_YDOWN, 100.0, "-y", "-z", 0.01), "z-up-m": (R_ZUP, 1.0, "+z", "-y", 1.0)}
KINDS = {"bust": lambda c: c, "plinth": with_plinth, "full-body": with_full_body, "face": with_face,
         "face-plinth": lambda c: with_plinth(with_face(c))}


@pytest.fixture(scope="module")
def toy():
    return toy_body_gaussians(toy_body(), 12000, seed=0)


def _canonical_shift(pa, original) -> np.ndarray:
    """prepare_avatar's result minus the original canonical cloud: a pure translation (the estimated
    pivot moved onto DEFAULT_PIVOT) when every estimate is right."""
    d = pa.cloud.means.numpy().astype(np.float64) - original.means.numpy()[: len(pa.cloud)]
    assert np.abs(d - d.mean(0)).max() < 1e-4
    return d.mean(0)


@pytest.mark.parametrize("kind,frame", [("bust", "y-down-cm"), ("plinth", "z-up-m"), ("full-body", "y-down-cm"),
                                        ("face", "z-up-m"), ("face-plinth", "y-down-cm")])
def test_every_estimate_right_and_confident_on_real_style_captures(toy, kind, frame):
    R, s, up, front, scale = FRAMES[frame]
    canon = KINDS[kind](toy)
    pa = prepare_avatar(capture(canon, R, s), crop=False, collider=False, voxel_size=0.008)
    est, conf = pa.report["estimated"], pa.report["confidence"]
    print(f"\n{kind} {frame}: " + ", ".join(f"{k} {v:.2f}" for k, v in conf.items()))
    assert est["up"] == up and est["front"] == front and est["scale"] == pytest.approx(scale)
    assert all(conf[k] >= CONFIDENCE_THRESHOLDS[k] for k in conf)
    np.testing.assert_allclose(pa.pivot, DEFAULT_PIVOT, atol=1e-9)
    # the estimated neck joint is the toy's (0, 1.5, 0): the whole cloud moved by less than PIVOT_TOL
    assert np.linalg.norm(_canonical_shift(pa, canon)) < PIVOT_TOL


def _refusal(cloud, tmp_path, **kw) -> UnsureEstimateError:
    png = tmp_path / "estimate.png"
    with pytest.raises(UnsureEstimateError) as ei:
        prepare_avatar(cloud, collider=False, voxel_size=0.01, preview=png, **kw)
    e = ei.value
    assert png.is_file() and png.stat().st_size > 1000 and e.preview == str(png)  # the picture of what was found
    assert str(png) in str(e)
    return e


def test_refuses_a_head_without_shoulders_and_suggests_a_pivot(toy, tmp_path):
    """A head-and-neck capture (cut at the shoulders' top): no shoulders under the neck, so the
    neck score and the up sign drop (a head alone is nearly as wide at both ends); the refusal
    names them and suggests the pivot it measured, in the file's coordinates (y-down cm)."""
    head = toy.select(toy.means[:, 1].numpy() > 1.445)
    e = _refusal(capture(head, R_YDOWN, 100.0), tmp_path)
    print(f"\nhead only: {e.confidence}; suggested {e.flags}")
    assert {"pivot", "up_sign"} <= set(e.unsure) and e.confidence["pivot"] < CONFIDENCE_THRESHOLDS["pivot"]
    assert "--pivot=" in str(e) and "--up=" in str(e) and "--front=" in str(e) and "--scale=" in str(e)
    suggested = np.array([float(v) for v in e.flags["--pivot"].split(",")])
    want = R_YDOWN @ np.asarray(DEFAULT_PIVOT) * 100.0 + SHIFT * 100.0
    assert np.linalg.norm(suggested - want) < 100.0 * 0.05  # the neck it measured, within 5 cm
    # passing the suggested values goes through
    pa = prepare_avatar(capture(head, R_YDOWN, 100.0), up="-y", front="-z", scale=0.01, pivot=suggested,
                        collider=False, voxel_size=0.01)
    assert "pivot" not in pa.report["estimated"] and pa.report["confidence"]["pivot"] == 1.0


def test_refuses_unknown_units(toy, tmp_path):
    """A bust in arbitrary units (3 units per metre: a 0.66 unit head fits no unit) is refused on
    the scale, with the normalised scale as the suggestion; --scale makes it go through."""
    e = _refusal(toy.transform(np.eye(3), scale=3.0), tmp_path)
    assert e.unsure == ["scale"] and e.confidence["scale"] == 0.0
    assert float(e.flags["--scale"]) * 3.0 == pytest.approx(1.0, rel=0.1)
    pa = prepare_avatar(toy.transform(np.eye(3), scale=3.0), scale=1 / 3, collider=False, voxel_size=0.01)
    assert pa.report["given"]["scale"] == pytest.approx(1 / 3)


def test_refuses_a_front_it_cannot_tell(toy, tmp_path):
    """The toy made front-back symmetric (every Gaussian also mirrored in z): no cue says where the
    face is; the refusal names front_sign and the flag to pass."""
    m = toy.means.numpy().astype(np.float64)
    sym = splats(np.concatenate([m, m * [1, 1, -1]]), 0.004)
    e = _refusal(sym, tmp_path)
    assert "front_sign" in e.unsure and e.confidence["front_sign"] < 0.1
    assert "--front=" in str(e)


def test_unsure_modes_and_thresholds(toy, tmp_path):
    cloud = toy.transform(np.eye(3), scale=3.0)
    with pytest.warns(UserWarning, match="not sure of the avatar's scale"):
        pa = prepare_avatar(cloud, collider=False, voxel_size=0.02, on_unsure="warn")
    assert pa.report["unsure"]["estimates"] == ["scale"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        prepare_avatar(cloud, collider=False, voxel_size=0.02, on_unsure="ignore")
        prepare_avatar(cloud, collider=False, voxel_size=0.02, min_confidence={"scale": 0.0})
    with pytest.raises(UnsureEstimateError):  # a stricter threshold refuses a confident toy
        prepare_avatar(toy, collider=False, voxel_size=0.02, min_confidence=1.01)
    with pytest.raises(AvatarError, match="unknown estimates"):
        prepare_avatar(toy, min_confidence={"nose": 0.5})
    with pytest.raises(AvatarError, match="on_unsure"):
        prepare_avatar(toy, on_unsure="maybe")


# ====================================================================== head weights
@pytest.fixture(scope="module")
def face_capture(toy):
    canon = with_plinth(with_face(toy))
    return canon, prepare_avatar(capture(canon, R_YDOWN, 100.0), crop=False, voxel_size=0.006, collider=False)


FACE_SPREAD_MAX_DEG = 0.5  # measured 0.00 (height weights: 19.4)
NECK_STEP_MAX_DEG = 12.0  # per 1 cm between neighbours; measured ~10 (the chin's crease), height weights ~6


def test_face_turns_rigidly_and_the_neck_is_smooth(face_capture):
    """Face shear at a 40 degree turn: every face Gaussian (in front of the neck, chin included,
    reaching 1.5 cm under the pivot) turns by the same angle; neighbours 1 cm apart differ by at
    most NECK_STEP_MAX_DEG; torso and plinth stay exactly still. The old height-only weights fail
    the face bound (the measure can fail)."""
    canon, pa = face_capture
    m = pa.cloud.means.numpy().astype(np.float64) - _canonical_shift(pa, canon)  # back in the toy's frame
    face = (m[:, 2] > 0.07) & (m[:, 1] > 1.48)
    fs = face_shear(pa.cloud, pa.pivot, face, turn_deg=40.0, radius=0.01)
    print(f"\nface shear (geometry weights): face spread {fs.face_spread_deg:.3f} deg over {fs.face_count} "
          f"Gaussians, neck max step {fs.neck_max_step_deg:.2f} deg per cm")
    assert fs.face_count > 300
    assert fs.face_spread_deg < FACE_SPREAD_MAX_DEG and abs(np.median(fs.angles_deg[face]) - 40.0) < 1e-3
    assert fs.neck_max_step_deg < NECK_STEP_MAX_DEG
    w = pa.cloud.extras["head_weight"]
    assert (w[m[:, 1] < 1.43] == 0).all()  # shoulders, chest and the plinth
    assert (w[m[:, 1] > 1.56] == 1).all()
    old = head_weights(pa.cloud, pa.pivot, mode="height")
    fs_old = face_shear(pa.cloud, pa.pivot, face, weights=old)
    print(f"height weights: face spread {fs_old.face_spread_deg:.2f} deg")
    assert fs_old.face_spread_deg > 10 * FACE_SPREAD_MAX_DEG
    assert pa.report["head_weights"]["split"] is True


def test_full_body_legs_and_arms_stay(toy):
    canon = with_full_body(toy)
    pa = prepare_avatar(canon, crop=False, collider=False, voxel_size=0.008)
    m = pa.cloud.means.numpy()
    w = pa.cloud.extras["head_weight"]
    assert (w[m[:, 1] < 1.42] == 0).all() and (w[m[:, 1] > 1.57] == 1).all()


# ====================================================================== grooms
@pytest.mark.parametrize("head_scale", [1.08, 0.93])
def test_shipped_groom_fitted_to_another_head_stays_outside(toy, head_scale):
    """The toy's groom on a bigger (8 %) or smaller (7 %) real-style head in centimetres: as shipped
    17.6 % / 0 % of its points are inside; fitted: roots on the scalp (1 mm out), < 1 % inside."""
    body = toy_body()
    groom = make_groom("straight", 150, 16, seed=0, body=body)
    canon = with_face(toy).transform(np.eye(3), scale=head_scale)
    pa = prepare_avatar(capture(canon, R_YDOWN, 100.0), collider=False, voxel_size=0.006)
    raw = inside_share(list(groom.points), pa.sdf_volume, pa.grid)
    fit = fit_groom_to_head(groom, pa, pivot=pa.pivot)
    print(f"\nhead x{head_scale}: toy groom inside {raw:.2%} as shipped, {fit.inside_before:.2%} after the root fit, "
          f"{fit.inside_after:.2%} after the push-out")
    assert fit.inside_after < 0.01
    assert fit.root_sdf_after < 5e-4
    seg0 = [np.linalg.norm(np.diff(s, axis=0), axis=1) for s in groom.strands]
    seg1 = [np.linalg.norm(np.diff(s, axis=0), axis=1) for s in fit.groom.strands]
    np.testing.assert_allclose(np.concatenate(seg1), np.concatenate(seg0), rtol=1e-4, atol=1e-6)  # lengths kept


def test_baked_hair_keep_recolour_remove_with_preview(toy, tmp_path):
    import torch

    body = toy_body()
    groom = make_groom("straight", 120, 16, seed=1, body=body)
    pts = groom.points[:, 2:].reshape(-1, 3)
    baked = splats(pts + np.random.default_rng(0).normal(0, 0.001, pts.shape), 0.001, (0.05, 0.04, 0.03), 1.0)
    both = type(toy).concat([toy, baked])
    n = len(toy)
    kept, mask = treat_baked_hair(both, groom, "keep")
    assert kept is both and mask[n:].mean() > 0.95 and mask[:n].mean() < 0.01
    removed, mask_r = treat_baked_hair(both, groom, "remove")
    assert len(removed) == len(both) - mask_r.sum()
    recol, mask_c = treat_baked_hair(both, groom, "recolour")
    assert len(recol) == len(both)
    from dgh_avatar.sh import sh_to_rgb

    rgb = sh_to_rgb(recol.sh, torch.zeros(len(recol), 3)).numpy()
    np.testing.assert_allclose(rgb[mask_c], np.tile(groom.colors.mean(0), (mask_c.sum(), 1)), atol=1e-5)
    np.testing.assert_array_equal(recol.sh[~torch.from_numpy(mask_c)].numpy(), both.sh[~torch.from_numpy(mask_c)].numpy())
    with pytest.raises(AvatarError, match="keep"):
        treat_baked_hair(both, groom, "dye")
    png = tmp_path / "hair.png"
    before_after_preview(png, both, removed, groom.strands, title="remove")
    assert png.stat().st_size > 1000


# ====================================================================== the real file
@pytest.mark.skipif(not DONUT.is_file(), reason=f"shared test data not found: {DONUT} (../shared/data)")
def test_real_donut_is_refused(tmp_path):
    """A 3DGS donut (a real Mip-Splatting capture) is not an avatar: no head on a neck on
    shoulders at either end, pivot confidence 0; prepare_avatar refuses instead of guessing."""
    e = _refusal(read_ply(DONUT), tmp_path)
    print("\ndonut: " + ", ".join(f"{k} {v:.2f}" for k, v in e.confidence.items()) + f"; unsure {e.unsure}")
    assert "pivot" in e.unsure and e.confidence["pivot"] == 0.0 and e.confidence["up"] < 0.3


def test_place_groom_on_an_avatar_with_baked_hair(toy, tmp_path):
    """A y-down centimetre capture whose head wears 5 mm thick baked hair: place_groom_on_avatar
    removes it, voxelizes the body again and fits the groom on the scalp underneath (roots 1 mm
    out of the clean body, < 1 % of the hair inside it), with a before/after preview."""
    from dgh_avatar.adapters.avatar import place_groom_on_avatar
    from dgh_avatar.volume import sample_trilinear

    body = toy_body()
    groom = make_groom("straight", 150, 16, seed=1, body=body)
    rng = np.random.default_rng(0)
    pts = groom.points[:, 2:6].reshape(-1, 3)  # vertices 2-5 of every strand (off the scalp): a cap of hair
    baked = splats(pts + rng.normal(0, 0.002, pts.shape), 0.002, (0.05, 0.04, 0.03), 1.0)
    cap = capture(type(toy).concat([toy, baked]), R_YDOWN, 100.0)
    # hair baked at the back outweighs the face's forward reach: the front is refused, not guessed
    with pytest.raises(UnsureEstimateError, match="front_sign"):
        prepare_avatar(cap, voxel_size=0.006, collider=False)
    pa = prepare_avatar(cap, front="-z", voxel_size=0.006)
    png = tmp_path / "hair.png"
    placed = place_groom_on_avatar(groom, pa, "remove", preview=png)
    n = len(toy)
    rep = placed.report
    print(f"\nbaked hair: removed {placed.baked[n:].sum()} of {len(baked)} baked and {placed.baked[:n].sum()} of "
          f"{n} body Gaussians; hair inside {rep['inside']:.2%}")
    assert placed.baked[n:].mean() > 0.9 and placed.baked[:n].mean() < 0.01
    clean, grid = placed.prepared.sdf_volume, placed.prepared.grid
    roots = sample_trilinear(clean, grid, placed.groom.roots)
    assert np.abs(roots - 0.001).max() < 1.5e-3  # on the scalp, not on the removed hair
    assert inside_share(list(placed.groom.strands), clean, grid) < 0.01
    assert placed.prepared.collider is not None and png.stat().st_size > 1000


def test_head_joined_to_the_shoulders_by_baked_hair(toy):
    """Long hair baked onto the shoulders joins head and torso outside the neck column; the thin
    strands are opened away, so head and torso split again and the hair blends along its length;
    nothing of the body under the band moves and nothing over it lags."""
    from dgh_avatar.toy import make_groom

    body = toy_body()
    g = make_groom("straight", 200, 16, length=0.30, seed=2, body=body)
    pts = g.points[:, 2:].reshape(-1, 3)
    long_hair = splats(pts, 0.006, (0.1, 0.08, 0.06), 1.0)
    cloud = type(toy).concat([toy, long_hair])
    pa = prepare_avatar(cloud, up="+y", front="+z", scale=1.0, pivot=DEFAULT_PIVOT, crop=False, collider=False)
    info = pa.report["head_weights"]
    w = pa.cloud.extras["head_weight"]
    y = pa.cloud.means.numpy()[:, 1]
    n = len(toy)
    print(f"\nlong baked hair: split {info['split']}, thin bridges opened {info['thin_bridges_opened']}")
    assert info["split"] is True and info["thin_bridges_opened"] is True
    lo, hi = info["band"]
    top = w[:n][y[:n] > hi + 0.006]
    print(f"body over the band: min weight {top.min():.4f}, {np.mean(top < 1):.1%} under 1")
    assert (w[:n][y[:n] < lo - 0.006] == 0).all() and top.min() > 0.99
    hw, hy = w[n:], y[n:]
    print("hair weight by height: " + ", ".join(f"{a:.2f}-{a + 0.05:.2f} m: {hw[(hy >= a) & (hy < a + 0.05)].mean():.2f}"
                                                for a in np.arange(1.30, 1.75, 0.05) if ((hy >= a) & (hy < a + 0.05)).any()))
    assert hw[hy > 1.60].mean() > 0.95 and hw[hy < 1.40].mean() < 0.2


def test_short_bust_up_axis_from_the_neck_profile(toy):
    """A bust cut at the chest (0.47 m tall, 0.46 m wide): the PCA cannot tell height from width
    (eigenvalue gap < 0.5), the neck profile can; up is right with confidence >= its threshold."""
    from dgh_avatar.adapters.avatar import estimate_frame

    bust = toy.select(toy.means[:, 1].numpy() > 1.25)
    for R, s, up in ((R_YDOWN, 100.0, "-y"), (R_ZUP, 1.0, "+z")):
        e = estimate_frame(capture(bust, R, s))
        print(f"\nshort bust: up {e.up_axis}, confidence {e.confidence}, profile scores {e.info['profile_score_axes']}")
        assert e.up_axis == up and e.confidence["up"] >= CONFIDENCE_THRESHOLDS["up"]
        assert e.info["profile_score_axes"][0] > 0.9 > 0.1 > e.info["profile_score_axes"][1]
