"""Level of detail for the GL viewer's hair: pairs of consecutive segment Gaussians of a strand drawn as one splat.

Mesa's llvmpipe (the CPU GL this viewer meets on machines without a GPU) pays per primitive and per
covered pixel, and a 2k-strand groom is 46k thin segment Gaussians, about 3/4 of the splats of a toy
avatar. Where two neighbouring segments of one strand land close together on screen, the viewer draws
one Gaussian for them: their 2D Gaussians after projection (rows of
:func:`~dgh_avatar.viewer.gl_prepare.prepare_rows`) are replaced by the moment-matched one.

Rules (``merge_strand_pairs``):
    - Candidates: Gaussian ``g`` and ``g + 1`` of the cloud's order in the same hair layer
      (``extras["layer"]`` > 0: the body is never merged), with the same ``extras["strand"]``, ``extras["segment"]`` of ``g`` even and that of ``g + 1`` one more (segments 0-1, 2-3, ...),
      both visible, and their projected means at most ``max_pixels`` apart (image pixels). Anything
      else is drawn as it is. So the merge follows the image size: zooming in draws every segment again.
    - Weights ``w_k`` proportional to ``o_k sqrt(det Sigma_k)`` (a splat's alpha mass). Mean, depth and
      colour: the weighted means; covariance ``sum_k w_k (Sigma_k + d_k d_k^T)``, ``d_k`` the mean's
      offset (the mixture's second moment; the 0.3 px^2 low-pass of each ``Sigma_k`` enters once);
      opacity: the larger of the two (along the strand the pair's peak alpha, not their sum: they
      overlap); radius and conic from the merged covariance with the projection's rules.
    - The merged row sorts at the depth of its weighted mean, ties by the first Gaussian's index.

Accuracy, against the full path on the same pose and view (viewer frames without the overlay, the
shipped learned straight model): 2k strands at 640x360, 3 head poses x 6 views (front, side, back,
above, a close-up at half the distance, a view from twice as far), ``max_pixels`` 6 (the viewer's
default): PSNR min / mean 47.3 / 52.6 dB (every pair merged regardless of spacing: 42.2 / 49.8); the
framed default view merges every pair, 66k -> 44k splats. ``tests/test_viewer_lod.py`` checks
>= 42 dB on four views at 320x180 (measured 44.8 dB at the worst, a close-up).
"""
from __future__ import annotations

import math

import numba
import numpy as np

from dgh_avatar.render.reference import DET_MIN, RADIUS_SIGMAS


@numba.njit(cache=True)
def _merge_pairs(rows, depth, keep, layer, strand, segment, max_d2, out_rows, out_depth, out_index):
    N = rows.shape[0]
    n = 0
    g = 0
    while g < N:
        if (g + 1 < N and keep[g] and keep[g + 1] and layer[g] > 0 and layer[g + 1] == layer[g] and strand[g + 1] == strand[g]
                and segment[g] % 2 == 0 and segment[g + 1] == segment[g] + 1):
            du = float(rows[g, 0]) - float(rows[g + 1, 0])
            dv = float(rows[g, 1]) - float(rows[g + 1, 1])
            if du * du + dv * dv <= max_d2:
                # covariances of the two splats from their conics (A, B, C) = inverse of (a, b; b, c)
                m1 = 0.0
                m2 = 0.0
                a1 = b1 = c1 = a2 = b2 = c2 = 0.0
                for k in range(2):
                    h = g + k
                    A, B, C = float(rows[h, 2]), float(rows[h, 3]), float(rows[h, 4])
                    dc = max(A * C - B * B, 1e-30)
                    a, b, c = C / dc, -B / dc, A / dc
                    m = float(rows[h, 8]) * math.sqrt(max(a * c - b * b, 0.0))
                    if k == 0:
                        a1, b1, c1, m1 = a, b, c, m
                    else:
                        a2, b2, c2, m2 = a, b, c, m
                ms = m1 + m2
                w1 = m1 / ms if ms > 0 else 0.5
                w2 = 1.0 - w1
                u = w1 * rows[g, 0] + w2 * rows[g + 1, 0]
                v = w1 * rows[g, 1] + w2 * rows[g + 1, 1]
                # d_1 = mu_1 - mu = w2 (mu_1 - mu_2), d_2 = -w1 (mu_1 - mu_2): sum w_k d_k d_k^T = w1 w2 D D^T
                s = w1 * w2
                ca = w1 * a1 + w2 * a2 + s * du * du
                cb = w1 * b1 + w2 * b2 + s * du * dv
                cc = w1 * c1 + w2 * c2 + s * dv * dv
                det = max(ca * cc - cb * cb, DET_MIN)
                half = 0.5 * (ca + cc)
                lam = half + math.sqrt(max(half * half - det, 0.01))
                out_rows[n, 0], out_rows[n, 1] = u, v
                out_rows[n, 2], out_rows[n, 3], out_rows[n, 4] = cc / det, -cb / det, ca / det
                for ch in range(5, 8):
                    out_rows[n, ch] = w1 * rows[g, ch] + w2 * rows[g + 1, ch]
                out_rows[n, 8] = max(rows[g, 8], rows[g + 1, 8])
                out_rows[n, 9] = math.ceil(RADIUS_SIGMAS * math.sqrt(lam))
                out_depth[n] = w1 * depth[g] + w2 * depth[g + 1]
                out_index[n] = g
                n += 1
                g += 2
                continue
        if keep[g]:
            for ch in range(10):
                out_rows[n, ch] = rows[g, ch]
            out_depth[n] = depth[g]
            out_index[n] = g
            n += 1
        g += 1
    return n


def merge_strand_pairs(rows: np.ndarray, depth: np.ndarray, keep: np.ndarray, layer: np.ndarray, strand: np.ndarray,
                       segment: np.ndarray, max_pixels: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The visible rows of ``rows [N, 10]`` (cloud order, ``keep [N]`` visible) with mergeable segment
    pairs replaced by one row each (module docstring): ``(rows [M, 10] float32, depth [M] float32,
    index [M] int64)``, ``index`` the cloud index of each row's first Gaussian (for the depth sort's ties)."""
    N = rows.shape[0]
    out_rows = np.empty((N, 10), np.float32)
    out_depth = np.empty(N, np.float32)
    out_index = np.empty(N, np.int64)
    n = _merge_pairs(rows, depth, keep, np.ascontiguousarray(layer, np.int32), np.ascontiguousarray(strand, np.int32), np.ascontiguousarray(segment, np.int32),
                     float(max_pixels) ** 2, out_rows, out_depth, out_index)
    return out_rows[:n], out_depth[:n], out_index[:n]
