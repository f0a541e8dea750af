"""Which way is up, which way the avatar faces: :func:`estimate_frame`, with confidences.

Convention:
    Directions are unit 3-vectors **in the capture's coordinates** (the frame of the file), as
    :func:`dgh_avatar.adapters.avatar_frames.canonicalize` takes them. Every confidence is in 0..1
    (0: a coin toss, 1: unambiguous); :data:`CONFIDENCE_THRESHOLDS` are the levels under which
    :func:`dgh_avatar.adapters.avatar.prepare_avatar` refuses to go on with a guess.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from dgh_avatar.gaussians import GaussianCloud

from .avatar_frames import AvatarError, axis_name, check_cloud, points_weights
from .avatar_pivot import estimate_pivot

CONFIDENCE_THRESHOLDS = {"up": 0.3, "up_sign": 0.3, "front": 0.1, "front_sign": 0.3, "scale": 0.5, "pivot": 0.5}
"""Refusal levels of :func:`prepare_avatar` per estimate. Measured on the real-style test captures
(tests/avatar_captures.py: the toy bust, with a plinth, a full body, a nose and chin; y-down cm
and z-up m): up >= 0.69, up_sign >= 0.91, front >= 0.43, front_sign >= 0.58, scale and pivot 1.0.
Refused: a head without shoulders (pivot 0.01, up_sign 0.13), a bust in unknown units (scale 0),
a front-back symmetric body (front_sign < 0.1), hair baked at the back of the head (front_sign
0.17), the shared donut PLY (pivot 0, up 0.07)."""


class FrameEstimate(NamedTuple):
    up: np.ndarray  # [3] unit, capture coordinates
    front: np.ndarray  # [3] unit, orthogonal to up
    up_axis: str | None  # "+y" etc. when snapped to a coordinate axis
    front_axis: str | None
    confidence: dict  # {"up": 0..1, "front": 0..1, "up_sign": 0..1, "front_sign": 0..1}
    info: dict = {}  # the cues behind the signs (profile scores, head offsets)


def _snap(v: np.ndarray, tol_deg: float) -> tuple[np.ndarray, str | None]:
    a = int(np.argmax(np.abs(v)))
    if abs(v[a]) >= np.cos(np.radians(tol_deg)):
        s = np.zeros(3)
        s[a] = np.sign(v[a])
        return s, axis_name(s)
    return v, None


def _narrow_end(t: np.ndarray, perp: np.ndarray, w: np.ndarray, slab: float) -> tuple[float, float]:
    """RMS distance from the long axis in the top and the bottom ``slab`` of the height."""
    lo_q, hi_q = np.quantile(t, [slab, 1 - slab])

    def rms(mask):
        if mask.sum() < 3:
            return np.inf
        pm = perp[mask] - np.average(perp[mask], axis=0, weights=w[mask])
        return float(np.sqrt(np.average((pm ** 2).sum(1), weights=w[mask])))

    return rms(t >= hi_q), rms(t <= lo_q)


def front_cues(p: np.ndarray, pivot: np.ndarray, head_height: float, neck_depth: float) -> dict:
    """Signed cues (positive: the avatar faces +z) of y-up points ``[N, 3]`` with a neck at ``pivot``:

    - ``head_offset``: the head's mean depth ahead of the neck's centre, over the neck's half depth
      (the skull's mass sits in front of the spine; the face, nose and chin more so);
    - ``head_asymmetry``: how much further the head reaches forward of the neck than backward,
      over the head's depth (face and nose in front, a round occiput behind).

    Their sum decides the sign. Long hair baked at the back works against both; then the
    confidence drops and the front must be given."""
    head = p[p[:, 1] > pivot[1] + 0.2 * head_height]
    if len(head) < 10 or not neck_depth > 0:
        return {"head_offset": 0.0, "head_asymmetry": 0.0, "sum": 0.0}
    z = head[:, 2] - pivot[2]
    lo, hi = np.quantile(z, [0.02, 0.98])
    off = float(z.mean() / (0.5 * neck_depth))
    asym = float((hi + lo) / max(hi - lo, 1e-12))
    return {"head_offset": off, "head_asymmetry": asym, "sum": off + asym}


FRONT_CUE_FULL = 0.4
"""|front cue sum| at which ``confidence["front_sign"]`` reaches 1 (the toy bust: ~0.3)."""


def estimate_frame(cloud: GaussianCloud, snap_degrees: float = 5.0, slab: float = 0.2,
                   seed: int = 0) -> FrameEstimate:
    """Guess the capture's up and front directions from the splat distribution.

    1. opacity-weighted PCA of the means (Gaussians with opacity >= 0.1): the axis of largest
       variance is the body's height (up to sign), the second the shoulders' left-right axis, the
       third the front-back depth axis; ``confidence["up"]`` / ``["front"]`` are the relative
       eigenvalue gaps ``1 - l1/l0`` and ``1 - l2/l1`` (0: the axes are interchangeable). When the
       first gap is under 0.5 (a T-pose is as wide as tall), the first two axes are both tried as
       the height with the neck search of step 2; the better profile wins and ``confidence["up"]``
       is the larger of the gap and the difference of the two scores;
    2. up's sign: the neck search of :func:`~.avatar_pivot.find_head_pivot` runs on both ends; the
       end with a head on a neck on shoulders wins, ``confidence["up_sign"]`` = the difference of
       the two scores. When neither end scores (a head-only capture, a scene), the narrower end
       is taken as the head (RMS distance from the long axis in the top vs bottom ``slab``) with
       confidence ``1 - narrow / wide``, halved;
    3. front's sign: :func:`front_cues` about the neck found in 2 (the head reaches forward of the
       neck); ``confidence["front_sign"]`` = |cue sum| / :data:`FRONT_CUE_FULL`, clipped at 1;
       without a neck, the top slab's depth offset from the centre over the depth RMS;
    4. directions within ``snap_degrees`` of a coordinate axis are snapped to it (captures are
       usually axis-aligned, y-down or z-up) and named in ``up_axis`` / ``front_axis``.
    """
    check_cloud(cloud)
    p, w = points_weights(cloud, seed=seed)
    if len(p) < 10:
        raise AvatarError(f"estimate_frame needs at least 10 Gaussians, got {len(p)}")
    c = (w[:, None] * p).sum(0) / w.sum()
    q = p - c
    cov = (w[:, None, None] * q[:, :, None] * q[:, None, :]).sum(0) / w.sum()
    lam, vec = np.linalg.eigh(cov)
    lam, vec = lam[::-1], vec[:, ::-1]
    if lam[0] <= 1e-18:
        raise AvatarError("estimate_frame: the Gaussians' means are all (nearly) at one point")
    up, side, depth = vec[:, 0], vec[:, 1], vec[:, 2]
    info: dict = {}
    up_conf = float(1 - lam[1] / lam[0])
    if up_conf < 0.5:  # as tall as wide (a T-pose, a short bust): the neck profile picks the height axis
        def best(u, sd):
            return max(estimate_pivot(np.stack([q @ (s * sd), q @ (s * u), q @ depth], 1)).confidence
                       for s in (1.0, -1.0)) if len(q) >= 50 else 0.0

        s0, s1 = best(vec[:, 0], vec[:, 1]), best(vec[:, 1], vec[:, 0])
        info["profile_score_axes"] = [s0, s1]
        if s1 > s0:
            up, side = vec[:, 1], vec[:, 0]
        up_conf = max(up_conf, abs(s1 - s0))
    # 2. up's sign from the neck search at both ends (points in a y-up frame: x side, y up, z depth)
    scores, found = {}, {}
    for s in (1.0, -1.0):
        local = np.stack([q @ (s * side), q @ (s * up), q @ depth], 1)  # widths and depth offsets ignore handedness
        if len(local) >= 50:
            est = estimate_pivot(local)
            scores[s], found[s] = est.confidence, (local, est)
        else:
            scores[s] = 0.0
    info["profile_score_up"], info["profile_score_down"] = scores[1.0], scores[-1.0]
    t = q @ up
    perp = q - t[:, None] * up
    top, bottom = _narrow_end(t, perp, w, slab)
    narrow_sign = 1.0 if top <= bottom else -1.0
    narrow_conf = float(1 - min(top, bottom) / max(top, bottom)) if np.isfinite(max(top, bottom)) and max(top, bottom) > 0 else 0.0
    if max(scores.values()) > 0:
        sign = 1.0 if scores[1.0] >= scores[-1.0] else -1.0
        up_sign_conf = abs(scores[1.0] - scores[-1.0])
        info["up_sign_from"] = "neck profile"
    else:
        sign, up_sign_conf = narrow_sign, 0.5 * narrow_conf
        info["up_sign_from"] = "narrower end"
    up = sign * up
    side = sign * side
    # 3. front's sign
    if scores[sign] > 0:
        local, est = found[sign]
        cues = front_cues(local, est.pivot, est.info["head_height"], est.info["neck_depth"])
        info["front_cues"] = cues
        front_sign = 1.0 if cues["sum"] >= 0 else -1.0
        front_conf = float(min(abs(cues["sum"]) / FRONT_CUE_FULL, 1.0))
    else:
        tt = q @ up
        head = tt >= np.quantile(tt, 1 - slab)
        d = q @ depth
        offset = float(np.average(d[head], weights=w[head]) - np.average(d, weights=w))
        front_sign = 1.0 if offset >= 0 else -1.0
        front_conf = float(min(abs(offset) / float(np.sqrt(max(lam[2], 1e-30))), 1.0))
        info["front_cues"] = {"top_offset": offset}
    depth = front_sign * depth
    conf = {"up": up_conf, "front": float(1 - lam[2] / max(lam[1], 1e-30)),
            "up_sign": float(up_sign_conf), "front_sign": front_conf}
    up_s, up_name = _snap(up, snap_degrees)
    fr = depth - (depth @ up_s) * up_s
    fr /= max(np.linalg.norm(fr), 1e-12)
    fr_s, fr_name = _snap(fr, snap_degrees)
    if fr_name is not None and abs(fr_s @ up_s) > 1e-9:  # snapped onto the up axis: keep it unsnapped
        fr_s, fr_name = fr, None
    return FrameEstimate(up_s, fr_s, up_name, fr_name, conf, info)
