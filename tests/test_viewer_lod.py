"""The viewer's hair level of detail (dgh_avatar.viewer.gl_lod) and chunked splat draws (GLSplatRenderer.splat).

- The merged row of a hand-made segment pair is the closed-form moment match (mean, covariance,
  colour, opacity, depth, radius).
- Only consecutive even-odd segment pairs of one strand of a hair layer merge, only when both are
  visible and their means are close enough on screen; the body never merges.
- The viewer frame of the learned (or rigid) toy avatar with the default LOD against the full path,
  same pose and view, four views at 320x180: PSNR >= 42 dB (measured with the shipped learned model:
  52.7 / 49.8 / 49.1 / 44.8 dB; the close-up is the worst, there the merged pairs cover most of the
  hair), and the LOD really draws fewer splats.
- The viewer's quad extent (alpha >= 4/255 instead of 1/255) drops only faint fringes.
- Splitting the draw into flushed chunks leaves the image bit for bit unchanged.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from dgh_avatar.render.reference import DET_MIN, RADIUS_SIGMAS
from dgh_avatar.viewer.gl_lod import merge_strand_pairs
from test_viewer_gl import gl  # noqa: F401  (the headless renderer fixture; skips without EGL)


def row(u, v, cov, rgb, opacity):
    a, b, c = cov
    det = a * c - b * b
    half = 0.5 * (a + c)
    lam = half + np.sqrt(max(half * half - det, 0.01))
    return [u, v, c / det, -b / det, a / det, *rgb, opacity, np.ceil(RADIUS_SIGMAS * np.sqrt(lam))]


def merge(rows, depth, layer, strand, segment, max_pixels=6.0, keep=None):
    rows = np.asarray(rows, np.float32)
    keep = np.ones(len(rows), bool) if keep is None else np.asarray(keep, bool)
    return merge_strand_pairs(rows, np.asarray(depth, np.float32), keep, np.asarray(layer), np.asarray(strand),
                              np.asarray(segment), max_pixels)


def test_merged_pair_is_the_moment_match():
    c1, c2 = (2.0, 0.5, 1.0), (1.0, -0.2, 3.0)
    o1, o2 = 0.8, 0.4
    rows = [row(10.0, 20.0, c1, (1.0, 0.0, 0.0), o1), row(13.0, 24.0, c2, (0.0, 1.0, 0.0), o2)]
    out, depth, index = merge(rows, [2.0, 3.0], [1, 1], [5, 5], [4, 5])
    assert out.shape == (1, 10) and index.tolist() == [0]
    # weights: alpha mass o sqrt(det Sigma)
    m1, m2 = o1 * np.sqrt(c1[0] * c1[2] - c1[1] ** 2), o2 * np.sqrt(c2[0] * c2[2] - c2[1] ** 2)
    w1, w2 = m1 / (m1 + m2), m2 / (m1 + m2)
    mu = w1 * np.array([10.0, 20.0]) + w2 * np.array([13.0, 24.0])
    S = np.zeros((2, 2))
    for w, (a, b, c), m in ((w1, c1, np.array([10.0, 20.0])), (w2, c2, np.array([13.0, 24.0]))):
        d = m - mu
        S += w * (np.array([[a, b], [b, c]]) + np.outer(d, d))
    det = max(np.linalg.det(S), DET_MIN)
    Q = np.linalg.inv(S)
    np.testing.assert_allclose(out[0, :2], mu, rtol=1e-6)
    np.testing.assert_allclose(out[0, 2:5], [Q[0, 0], Q[0, 1], Q[1, 1]], rtol=1e-5)
    np.testing.assert_allclose(out[0, 5:8], [w1, w2, 0.0], rtol=1e-6, atol=1e-7)
    assert out[0, 8] == pytest.approx(o1)  # the pair's peak, not a sum
    lam = np.linalg.eigvalsh(S).max()
    half = 0.5 * np.trace(S)
    assert lam == pytest.approx(half + np.sqrt(half * half - det), rel=1e-6)
    assert out[0, 9] == np.ceil(RADIUS_SIGMAS * np.sqrt(lam))
    assert depth[0] == pytest.approx(w1 * 2.0 + w2 * 3.0, rel=1e-6)


def test_only_close_visible_even_odd_pairs_of_one_hair_strand_merge():
    cov = (1.0, 0.0, 1.0)
    #          body  body  s0:0  s0:1  s0:2  s1:0  s1:1  s1:2  s1:3  s2:0  s2:1  s3:0  s3:1
    layer = [0, 0, 1, 1, 1, 1, 1, 1, 1, 1, 1, 2, 2]
    strand = [0, 0, 0, 0, 0, 1, 1, 1, 1, 2, 2, 3, 3]
    segment = [0, 1, 0, 1, 2, 0, 1, 2, 3, 0, 1, 0, 1]
    u = [0.0, 1, 2, 3, 4, 10, 11, 12, 30, 40, 41, 50, 51]  # s1:2-3 are 18 px apart
    rows = [row(x, 5.0, cov, (0.5, 0.5, 0.5), 0.5) for x in u]
    keep = np.ones(len(rows), bool)
    keep[9] = False  # s2:0 off screen: s2:1 stays alone
    out, _, index = merge(rows, np.arange(len(rows), dtype=np.float32), layer, strand, segment, keep=keep)
    # merged: s0:0-1 (2), s1:0-1 (5); alone: body 0, 1, s0:2 (4), s1:2 (7), s1:3 (8), s2:1 (10);
    # the second hair layer's pair s3:0-1 (11) merges within its layer
    assert index.tolist() == [0, 1, 2, 4, 5, 7, 8, 10, 11]
    merged = np.isin(index, [2, 5, 11])
    np.testing.assert_allclose(out[merged, 0], [2.5, 10.5, 50.5], rtol=1e-6)
    np.testing.assert_array_equal(out[~merged], np.asarray(rows, np.float32)[index[~merged]])
    # a pair straddling two layers or a strand boundary never merges, whatever the spacing
    for lay, st in (([0, 1], [0, 0]), ([1, 1], [0, 1])):
        _, _, index2 = merge(rows[1:3], [0, 1], lay, st, [0, 1], max_pixels=1e9)
        assert index2.tolist() == [0, 1]
    # max_pixels 0 merges nothing
    _, _, index3 = merge(rows, np.zeros(len(rows)), layer, strand, segment, max_pixels=0.0)
    assert len(index3) == len(rows)


def _viewer_frames(lod_pixels, views, size=(320, 180)):
    from dgh_avatar.pretrained import load_demo_avatar
    from dgh_avatar.viewer.app import offscreen_app
    from dgh_avatar.viewer.sources import LiveSource

    avatar = load_demo_avatar("straight", strands=600, body_gaussians=6000)
    src = LiveSource(avatar)
    app = offscreen_app(src, size)
    app.overlay_enabled = False
    images, rows = [], []
    try:
        app.controls.set_head(12.0, -5.0)
        app.render_frame(1 / 30)  # steps the hair once; then the same frame from every view
        frame = app._frame
        src.frame = lambda index=0, pose=None: frame
        for az, el, zoom in views:
            for lp in (0.0, lod_pixels):
                v = app.controls.view
                v.azimuth, v.elevation, v.distance = az, el, app.controls.home.distance * zoom
                app.renderer.lod_pixels = lp
                app._last_key = None
                app.render_frame(0.0)
                images.append(app.read_pixels().astype(np.float64) / 255.0)
                rows.append(app.renderer.prepare(frame.cloud, app.current_camera()).shape[0])
    finally:
        app.release()
    return images, rows


def test_viewer_lod_frame_matches_the_full_path(gl):  # noqa: F811
    from dgh_avatar.viewer.app import DEFAULT_LOD_PIXELS

    views = [(0.0, 10.0, 1.0), (70.0, 10.0, 1.0), (180.0, 25.0, 1.0), (-40.0, 0.0, 0.6)]
    images, rows = _viewer_frames(DEFAULT_LOD_PIXELS, views)
    scores = []
    for i in range(len(views)):
        full, lod = images[2 * i], images[2 * i + 1]
        mse = np.mean((full - lod) ** 2)
        scores.append(np.inf if mse == 0 else 10 * np.log10(1 / mse))
    print("LOD vs full PSNR (dB):", [round(s, 1) for s in scores], "rows full/lod:", rows)
    assert min(scores) >= 42.0
    assert rows[1] < 0.8 * rows[0]  # the framed view really merges (hair is ~40 % of the splats)


def test_extent_alpha_drops_only_the_faint_fringe(gl):  # noqa: F811
    from dgh_avatar.render.reference import ALPHA_MIN
    from dgh_avatar.viewer.app import DEFAULT_EXTENT_ALPHA
    from test_viewer_prepare import camera, random_cloud

    cloud = random_cloud(n=4000, seed=5)
    cam = camera(160, 120)
    data = gl.prepare(cloud, cam)
    before = gl.extent_alpha
    out = {}
    try:
        for e in (ALPHA_MIN, DEFAULT_EXTENT_ALPHA, 0.5):
            gl.extent_alpha = e
            with gl.ctx:
                out[e] = gl._draw(data, cam.width, cam.height)[..., :3].copy()
    finally:
        gl.extent_alpha = before
    err = np.abs(out[DEFAULT_EXTENT_ALPHA] - out[ALPHA_MIN])
    # each pixel loses only the fringes (alpha < 4/255) of the splats over it: measured max 0.025, 50.7 dB on
    # this cloud of large, overlapping, often faint splats (63 dB and more on the avatar, DEFAULT_EXTENT_ALPHA)
    assert err.max() < 0.05 and 10 * np.log10(1 / np.mean(err ** 2)) > 45.0
    assert np.abs(out[0.5] - out[ALPHA_MIN]).max() > 0.1  # a large cutoff visibly changes the image


def test_chunked_draw_is_bitwise_the_single_draw(gl):  # noqa: F811
    from dgh_avatar.viewer.gl import MIN_CHUNK_ROWS
    from test_viewer_prepare import camera, random_cloud

    cloud = random_cloud(n=3 * MIN_CHUNK_ROWS + 123, seed=3)
    before = gl.draw_chunks
    cam = camera(160, 120)
    data = gl.prepare(cloud, cam)
    assert data.shape[0] > 2 * MIN_CHUNK_ROWS
    out = []
    for k in (1, 3, 5):
        gl.draw_chunks = k
        with gl.ctx:
            out.append(gl._draw(data, cam.width, cam.height).copy())
    gl.draw_chunks = before
    assert out[0][..., 3].max() > 0.5  # something was drawn
    np.testing.assert_array_equal(out[0], out[1])
    np.testing.assert_array_equal(out[0], out[2])
