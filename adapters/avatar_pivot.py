"""Neck pivot and units of an avatar in the project frame (y up, faces +z), each with a confidence.

Convention:
    Everything here works on the **width profile**: the avatar is cut into horizontal slices and
    each slice's left-right width (2..98 % quantiles of x, then a running median over 5 slices)
    is measured. A head is a bump at the top
    of that profile, the neck the narrowest slices under it, the shoulders a much wider part under
    the neck. The profile is read **from the crown down**, so whatever is below the shoulders (a
    plinth, a full body, legs, a scene floor) cannot move the neck.

    Every estimate comes with a confidence in 0..1 built from plain ratios (stated in each
    docstring), so that a caller can refuse to guess: :func:`dgh_avatar.adapters.avatar.prepare_avatar`
    stops below its thresholds with the best candidate as a suggestion.
"""
from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np

from dgh_avatar.gaussians import GaussianCloud

from .avatar_frames import AvatarError, check_cloud, points_weights

PROFILE_BINS = 160
"""Height slices of the width profile (1.1 cm on a 1.7 m body, 4.4 mm on a 0.7 m bust)."""
TYPICAL_HEAD_HEIGHT = 0.22
"""Neck joint to crown of an adult head, metres (the toy avatar: 1.72 - 1.50)."""
HEAD_HEIGHT_OK = (0.15, 0.32)
"""Neck-to-crown heights (metres) taken as fully plausible by :func:`estimate_scale`; the
plausibility falls to 0 at :data:`HEAD_HEIGHT_LIMITS` (log scale)."""
HEAD_HEIGHT_LIMITS = (0.09, 0.50)
HEAD_WIDTH_OK = (0.11, 0.30)
"""Head widths (metres, ear to ear, hair included) taken as fully plausible; 0 at the limits."""
HEAD_WIDTH_LIMITS = (0.07, 0.45)
UNITS = ((1.0, "metres"), (0.01, "centimetres"), (0.001, "millimetres"), (0.0254, "inches"), (0.1, "decimetres"))
"""The units :func:`estimate_scale` tries, metres per unit."""


class WidthProfile(NamedTuple):
    edges: np.ndarray  # [B + 1] slice boundaries (y)
    width: np.ndarray  # [B] left-right width, NaN where a slice has too few points
    depth: np.ndarray  # [B] front-back extent (z)
    idx: np.ndarray  # [N] slice of every point


class PivotEstimate(NamedTuple):
    pivot: np.ndarray | None  # [3] neck joint (None when the profile has no candidate at all)
    confidence: float  # 0..1, see find_head_pivot
    info: dict  # widths, the score terms, the neck slices, the runner-up


class ScaleEstimate(NamedTuple):
    scale: float  # metres per capture unit
    how: str  # "metres", "centimetres", ... or "head height H normalised to 0.22 m"
    confidence: float  # 0..1, see estimate_scale


def width_profile(p: np.ndarray, bins: int = PROFILE_BINS) -> WidthProfile:
    """Slices of y between the 0.1 and 99.9 % height quantiles (floaters ignored)."""
    y = p[:, 1]
    lo, hi = np.quantile(y, [0.001, 0.999])
    if not hi > lo:
        raise AvatarError("the avatar has no height (all Gaussians at one level)")
    edges = np.linspace(lo, hi, bins + 1)
    idx = np.clip(np.searchsorted(edges, y, side="right") - 1, 0, bins - 1)
    inside = (y >= lo) & (y <= hi)
    order = np.argsort(np.where(inside, idx, bins), kind="stable")
    counts = np.bincount(idx[inside], minlength=bins)
    starts = np.concatenate([[0], np.cumsum(counts)])
    min_count = max(5, len(p) // (bins * 20))
    width, depth = np.full(bins, np.nan), np.full(bins, np.nan)
    for b in range(bins):
        if counts[b] >= min_count:
            q = p[order[starts[b]:starts[b + 1]]]
            xl, xh = np.quantile(q[:, 0], [0.02, 0.98])
            zl, zh = np.quantile(q[:, 2], [0.02, 0.98])
            width[b], depth[b] = xh - xl, zh - zl
    return WidthProfile(edges, _running_median(width), _running_median(depth), np.where(inside, idx, -1))


def _running_median(v: np.ndarray, k: int = 5) -> np.ndarray:
    """Median over ``k`` neighbouring slices (NaN-aware): the quantiles of a sparse slice are noisy,
    and one spuriously narrow slice would otherwise be taken for the neck."""
    pad = np.pad(v, k // 2, constant_values=np.nan)
    win = np.lib.stride_tricks.sliding_window_view(pad, k)
    out = np.full_like(v, np.nan)
    ok = np.isfinite(v) & (np.isfinite(win).sum(1) > 0)
    with np.errstate(all="ignore"):
        out[ok] = np.nanmedian(win[ok], axis=1)
    return out


def _ramp(x: float, zero: float, one: float) -> float:
    return float(np.clip((x - zero) / (one - zero), 0.0, 1.0))


def _neck_scores(prof: WidthProfile) -> list[dict]:
    """Score every local minimum of the width as a neck (see :func:`find_head_pivot`)."""
    w = prof.width
    valid = np.nonzero(np.isfinite(w))[0]
    if len(valid) < 10:
        return []
    wv = w[valid]
    yc = 0.5 * (prof.edges[valid] + prof.edges[valid + 1])
    crown = float(prof.edges[-1])
    out = []
    for i in range(2, len(valid) - 3):
        wn = wv[i]
        if wn > wv[max(i - 2, 0):i + 3].min():
            continue  # not a local minimum
        above = wv[i + 1:]
        wh = float(above.max())
        hh = crown - yc[i]
        if wh <= 0 or hh <= 0:
            continue
        below = wv[:i][yc[:i] >= yc[i] - hh]
        ws = float(below.max()) if len(below) else 0.0
        # deepest valley between the candidate and the crown (a second neck above: this one is lower down)
        run_l = np.maximum.accumulate(above)
        run_r = np.maximum.accumulate(above[::-1])[::-1]
        valley = float((np.minimum(run_l, run_r) - above).max() / wh)
        terms = {"narrowing": _ramp(1 - wn / wh, 0.05, 0.25),  # neck >= 25 % narrower than the head
                 "shoulders": _ramp(ws / wh, 1.1, 1.6),  # shoulders >= 1.6 x the head, within a head height
                 "aspect": min(_ramp(hh / wh, 0.6, 1.0), 1 - _ramp(hh / wh, 2.2, 3.0)),  # crown-neck / head width
                 "single_head": 1 - _ramp(valley, 0.04, 0.16)}  # no deeper neck above this one
        out.append({"i": i, "slice": int(valid[i]), "score": float(np.prod(list(terms.values()))), "terms": terms,
                    "neck_width": float(wn), "head_width": wh, "shoulder_width": ws, "head_height": float(hh)})
    return out


def estimate_pivot(p: np.ndarray, bins: int = PROFILE_BINS, plateau: float = 0.1) -> PivotEstimate:
    """The neck joint of y-up points ``[N, 3]`` (see :func:`find_head_pivot`); never raises on a
    bad profile: ``confidence`` says how much it looks like a head on a neck on shoulders."""
    if len(p) < 50:
        raise AvatarError(f"find_head_pivot needs at least 50 Gaussians, got {len(p)}")
    prof = width_profile(p, bins)
    cands = _neck_scores(prof)
    if not cands:
        return PivotEstimate(None, 0.0, {"reason": "too few populated height slices", "profile": _profile_dict(prof)})
    best = max(cands, key=lambda c: (round(c["score"], 2), c["slice"]))  # near-ties: the higher one
    k = best["slice"]
    w = prof.width
    wn, wh = best["neck_width"], best["head_width"]
    # the neck plateau: contiguous slices around k within `plateau` of the head-neck difference
    limit = wn + plateau * (wh - wn)
    lo = hi = k
    while lo - 1 >= 0 and np.isfinite(w[lo - 1]) and w[lo - 1] <= limit:
        lo -= 1
    while hi + 1 < len(w) and np.isfinite(w[hi + 1]) and w[hi + 1] <= limit:
        hi += 1
    neck = np.arange(lo, hi + 1)
    neck = neck[np.isfinite(w[neck])]
    yb = 0.5 * (prof.edges[neck] + prof.edges[neck + 1])
    sel = np.isin(prof.idx, neck)
    # depth from the plateau's shallowest slices: a chin reaching below the joint would pull it forward
    d = prof.depth[neck]
    low = np.isin(prof.idx, neck[d <= 1.05 * d.min()])
    zlo, zhi = np.quantile(p[low, 2], [0.02, 0.98])
    pivot = np.array([float(np.median(p[sel, 0])), float(np.median(yb)), 0.5 * (zlo + zhi)])
    far = [c for c in cands if abs(c["slice"] - k) * (prof.edges[1] - prof.edges[0]) > best["head_height"] / 3]
    runner = max(far, key=lambda c: c["score"]) if far else None
    info = {"neck_width": wn, "head_width": wh, "shoulder_width": best["shoulder_width"],
            "head_height": best["head_height"], "neck_slices": [float(yb.min()), float(yb.max())],
            "neck_depth": float(zhi - zlo), "crown": float(prof.edges[-1]), "terms": best["terms"],
            "runner_up": None if runner is None else {"y": float(0.5 * (prof.edges[runner["slice"]] + prof.edges[runner["slice"] + 1])),
                                                      "score": runner["score"]},
            "profile": _profile_dict(prof)}
    return PivotEstimate(pivot, best["score"], info)


def _profile_dict(prof: WidthProfile) -> dict:
    return {"y": (0.5 * (prof.edges[:-1] + prof.edges[1:])).tolist(),
            "width": [None if not np.isfinite(v) else float(v) for v in prof.width]}


def find_head_pivot(cloud: GaussianCloud, pivot: Sequence[float] | None = None, bins: int = PROFILE_BINS,
                    return_info: bool = False, min_confidence: float = 0.2):
    """The neck joint (head pivot) of a canonical (y up, faces +z) avatar.

    An explicit ``pivot`` is checked and returned unchanged. Otherwise the width profile (module
    docstring) is read from the crown down; every local minimum of the width is a neck candidate
    scored by four ratios, each mapped linearly to 0..1 and multiplied:

    - narrowing: ``1 - neck / head width`` (0 at 5 %, 1 from 25 %),
    - shoulders: the widest slice within one head height under the neck ``/ head width`` (0 at
      1.1, 1 from 1.6),
    - aspect: crown-to-neck height ``/ head width`` (1 in 1.0..2.2, 0 below 0.6 and above 3),
    - single head: no valley deeper than 4 % of the head width between the candidate and the crown
      (0 from 16 %): the neck of a bust on a plinth is above the bust's foot, not at it.

    The best candidate (ties: the higher) gives the neck plateau (contiguous slices within 10 % of
    the head-neck width difference from its width); the pivot is the plateau's median height, the
    median x and the middle of the depth range there. ``confidence`` is the score. Raises
    :class:`AvatarError` below ``min_confidence``, naming the best candidate (then pass ``pivot``).
    ``return_info`` also returns the widths, the terms, the runner-up, the profile and
    ``confidence``.
    """
    if pivot is not None:
        pv = np.asarray(pivot, np.float64).reshape(-1)
        if pv.shape != (3,) or not np.isfinite(pv).all():
            raise AvatarError(f"pivot must be 3 finite numbers, got {pivot!r}")
        return (pv, {"given": True, "confidence": 1.0}) if return_info else pv
    check_cloud(cloud)
    p, _ = points_weights(cloud)
    est = estimate_pivot(p, bins)
    if est.pivot is None or est.confidence < min_confidence:
        hint = "" if est.pivot is None else (f"; the best neck candidate is at {np.round(est.pivot, 4).tolist()} "
                                             f"(confidence {est.confidence:.2f}, terms "
                                             + ", ".join(f"{k} {v:.2f}" for k, v in est.info["terms"].items()) + ")")
        raise AvatarError.naming("find_head_pivot: no head on a neck on shoulders in the width profile" + hint,
                                 "check {up}/{front} or pass {pivot}", up="up", front="front", pivot="pivot=(x, y, z)")
    info = dict(est.info, confidence=est.confidence)
    return (est.pivot, info) if return_info else est.pivot


def _plausibility(x: float, ok: tuple[float, float], limits: tuple[float, float]) -> float:
    """1 inside ``ok``, falling linearly in log(x) to 0 at ``limits``."""
    if not x > 0:
        return 0.0
    lx = np.log(x)
    lo = _ramp(lx, np.log(limits[0]), np.log(ok[0]))
    hi = 1 - _ramp(lx, np.log(ok[1]), np.log(limits[1]))
    return float(min(lo, hi))


def estimate_scale(cloud: GaussianCloud, pivot: Sequence[float], head_width: float | None = None) -> ScaleEstimate:
    """Capture units -> metres from the head of a y-up cloud: its height (neck pivot to the 99.9 %
    height quantile) and width (``head_width``, else the 2..98 % x range above the pivot).

    Each unit of :data:`UNITS` gets a plausibility: the product of the head height's (1 in
    :data:`HEAD_HEIGHT_OK`, 0 at :data:`HEAD_HEIGHT_LIMITS`, linear in log scale between) and the
    head width's (:data:`HEAD_WIDTH_OK`, :data:`HEAD_WIDTH_LIMITS`). The most plausible unit wins;
    ``confidence`` = its plausibility minus the runner-up's (two units that both fit, e.g. inches
    and centimetres for a small head, are a guess). When no unit is plausible the scale makes the
    head :data:`TYPICAL_HEAD_HEIGHT` tall and the confidence is 0: pass the scale.
    """
    p, _ = points_weights(cloud)
    pv = np.asarray(pivot, np.float64)
    hh = float(np.quantile(p[:, 1], 0.999) - float(pv[1]))
    if not hh > 0:
        raise AvatarError(f"estimate_scale: the pivot is above the top of the avatar (head height {hh:.4g})")
    if head_width is None:
        xs = p[p[:, 1] > pv[1], 0]
        head_width = float(np.subtract(*np.quantile(xs, [0.98, 0.02]))) if len(xs) >= 10 else np.nan
    scores = []
    for s, how in UNITS:
        ph = _plausibility(hh * s, HEAD_HEIGHT_OK, HEAD_HEIGHT_LIMITS)
        pw = _plausibility(head_width * s, HEAD_WIDTH_OK, HEAD_WIDTH_LIMITS) if np.isfinite(head_width) else ph
        scores.append((ph * pw, s, how))
    scores.sort(key=lambda t: -t[0])
    (best, s, how), second = scores[0], scores[1][0]
    if best <= 0:
        return ScaleEstimate(TYPICAL_HEAD_HEIGHT / hh, f"head height {hh:.4g} normalised to {TYPICAL_HEAD_HEIGHT} m", 0.0)
    return ScaleEstimate(s, how, float(best - second))


def crop_upper_body(cloud: GaussianCloud, pivot: Sequence[float], below: float = 0.5,
                    radius: float | None = None) -> GaussianCloud:
    """Keep the Gaussians at most ``below`` metres under the pivot (canonical frame) and, with
    ``radius``, at most that far horizontally from the vertical axis through the pivot."""
    check_cloud(cloud)
    pv = np.asarray(pivot, np.float64)
    m = cloud.means.detach().cpu().numpy()
    keep = m[:, 1] >= pv[1] - below
    if radius is not None:
        keep &= np.hypot(m[:, 0] - pv[0], m[:, 2] - pv[2]) <= radius
    if not keep.any():
        raise AvatarError(f"crop_upper_body: no Gaussian within {below} m below the pivot {pv.tolist()}")
    return cloud.select(keep)
