"""Strand ground-truth renderer: coverage, occlusion, Kajiya-Kay highlights, self-shadowing, determinism."""
import math

import numpy as np
import pytest
import torch

from dgh_avatar import Camera
from dgh_avatar.render.strands import (HairShading, LightRig, StrandRenderSettings, _hair_shadow_volume, _LightSpace,
                                       _trilinear, render_strands, sphere_mesh, strand_colors)


def axis_camera(W=64, H=64, f=64.0, z=1.0):
    """At (0, 0, z) looking down -z (world +x right, +y up in the image)."""
    return Camera.look_at([0, 0, z], [0, 0, 0], width=W, height=H, fov_y_deg=2 * math.degrees(math.atan(H / 2 / f)))


def line_strands(y_values, x0=-0.4, x1=0.4, z=0.0, V=12):
    x = np.linspace(x0, x1, V)
    return np.stack([np.stack([x, np.full(V, y), np.full(V, z)], -1) for y in y_values]).astype(np.float32)


def arcs(n=30, radius=0.3, V=48, rotate_deg=0.0):
    """Half circles in the image plane (x-y), slightly different radii: a band of hair."""
    th = np.linspace(0, np.pi, V) + math.radians(rotate_deg)
    out = []
    for i in range(n):
        r = radius + 0.002 * i
        out.append(np.stack([r * np.cos(th), r * np.sin(th) - 0.1, np.zeros(V)], -1))
    return np.asarray(out, np.float32)


def scalp_groom(S=400, V=16, centre=(0.0, 0.0, 0.0), radius=0.1, length=0.22, seed=0):
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(4 * S, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d = d[d[:, 1] > 0.1][:S]
    c = np.asarray(centre)
    pts = [c + radius * 1.02 * d]
    direction = d.copy()
    for _ in range(V - 1):
        direction = direction + np.array([0.0, -0.3, 0.0])
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        q = pts[-1] + length / (V - 1) * direction
        r = q - c
        n = np.linalg.norm(r, axis=1, keepdims=True)
        pts.append(np.where(n < radius * 1.03, c + r / n * radius * 1.03, q))
    return np.stack(pts, 1).astype(np.float32)


def test_shapes_ranges_and_determinism():
    P = scalp_groom(300)
    body = sphere_mesh((0.0, 0.0, 0.0), 0.1)
    cam = Camera.orbit([0, 0, 0], 0.8, 30, 15, width=48, height=40, fov_y_deg=40)
    a = render_strands(P, cam, body=body)
    b = render_strands(P, cam, body=body)
    assert a.rgb.shape == (40, 48, 3) and a.mask.shape == (40, 48) and a.depth.shape == (40, 48)
    for x, y in zip(a, b):
        assert np.array_equal(x, y)
    assert a.rgb.min() >= 0 and a.rgb.max() <= 1
    assert 0 <= a.mask.min() and a.mask.max() <= 1 and a.mask.max() == 1
    assert (a.mask + a.body_mask <= 1 + 1e-6).all()
    assert a.body_mask.sum() > 0
    assert ((a.depth > 0) == ((a.mask + a.body_mask) > 0)).all()


def test_mask_is_the_pixel_coverage_of_a_ribbon():
    # a horizontal strand 2 px wide: each image column it crosses is covered by ~2 pixels' worth
    cam = axis_camera(W=64, H=64, f=64.0, z=1.0)
    st = StrandRenderSettings(supersample=4, hair=HairShading(width=0.0, min_width_px=2.0))
    r = render_strands(line_strands([0.0103]), cam, settings=st)
    cols = r.mask[:, 10:54].sum(0)
    assert np.allclose(cols, 2.0, atol=0.26)
    rows = np.nonzero(r.mask[:, 32])[0]
    assert rows.min() >= 30 and rows.max() <= 33  # centred on v = 32 - 64 * 0.0103 = 31.34
    # uncovered pixels are exactly the background; partly covered ones are a blend
    bg = np.asarray(st.background, np.float32)
    assert np.allclose(r.rgb[r.mask == 0], bg)
    assert ((r.mask > 0) & (r.mask < 1)).any()


def test_body_occludes_hair_behind_it_and_holdout_keeps_the_occlusion():
    cam = axis_camera(W=64, H=64, f=64.0, z=1.0)
    body = sphere_mesh((0.0, 0.0, 0.0), 0.15, rings=24, segments=32)
    behind = line_strands([0.0, 0.02], z=-0.3)
    front = line_strands([0.0, 0.02], z=0.3)
    rb = render_strands(behind, cam, body=body)
    rf = render_strands(front, cam, body=body)
    inside = np.zeros((64, 64), bool)
    inside[28:36, 26:38] = True  # well inside the sphere's silhouette (radius ~ 9.7 px at the centre)
    band = rf.mask > 0.5
    assert band[inside].any()
    assert rb.mask[inside & band].max() == 0.0  # hidden behind the body
    assert rb.mask[:, 13:20].max() > 0.5  # but visible beside it (x = 12..52 px, sphere 22..42)
    assert (rf.mask[inside & band] > 0.5).all()  # in front: drawn over the body
    # the sphere's silhouette: area ~ pi r^2 with r = f R / sqrt(d^2 - R^2)
    r_px = 64 * 0.15 / math.sqrt(1 - 0.15**2)
    area = rb.body_mask.sum() + (rb.mask * (rb.body_mask > 0)).sum()
    assert area == pytest.approx(math.pi * r_px**2, rel=0.06)
    hold = render_strands(behind, cam, body=body, settings=StrandRenderSettings(body_mode="holdout"))
    assert np.allclose(hold.rgb[inside & ~band], 1.0)  # body drawn as the background
    assert hold.mask[inside & band].max() == 0.0  # ... still occluding the hair


def _highlight_position(P, cam, lights):
    hair = HairShading(diffuse=0.0, secondary_strength=0.0, primary_strength=1.0, primary_shift=0.0,
                       shadow_absorption=0.0, width=0.0, min_width_px=1.5, color_variation=0.0, hue_variation=0.0)
    st = StrandRenderSettings(supersample=2, srgb=False, background=(0.0, 0.0, 0.0), lights=lights, hair=hair)
    r = render_strands(P, cam, colors=np.full((len(P), 3), 0.5), settings=st)
    lum = r.rgb.mean(-1) * (r.mask > 0.5)
    thr = np.quantile(lum[lum > 0], 0.97)
    ys, xs = np.nonzero(lum >= thr)
    return np.array([xs.mean(), ys.mean()]), r


def test_specular_highlight_moves_along_the_arc_with_the_light():
    P = arcs()
    cam = axis_camera(W=96, H=96, f=96.0, z=1.2)
    base = LightRig(key_direction=(0.6, 0.3, 0.75), key_color=(1, 1, 1), ambient=(0, 0, 0))
    p0, r0 = _highlight_position(P, cam, base)
    assert r0.rgb.max() > 0.3  # there is a highlight
    other = LightRig(key_direction=(-0.6, 0.3, 0.75), key_color=(1, 1, 1), ambient=(0, 0, 0))
    p1, _ = _highlight_position(P, cam, other)
    assert np.linalg.norm(p1 - p0) > 10  # same strands and camera, light moved -> highlight moved


@pytest.mark.parametrize("eye,light", [((0.0, 0.0, 1.5), (0.6, 0.3, 0.75)), ((0.0, 0.0, 1.5), (-0.2, 0.8, 0.5)),
                                       ((0.9, 0.0, 1.2), (0.6, 0.3, 0.75))])
def test_specular_peak_is_where_the_tangent_is_perpendicular_to_the_half_vector(eye, light):
    # Kajiya-Kay: the primary lobe peaks where T . H = 0. Sweep a short straight strand's angle in
    # the plane z = 0 and find the brightest one; the three cases differ in light or view, and so
    # in the predicted angle: the highlight follows light, view and tangent.
    cam = Camera.look_at(eye, [0, 0, 0], width=64, height=64, fov_y_deg=2 * math.degrees(math.atan(0.5)))
    L = np.asarray(light) / np.linalg.norm(light)
    H = L + np.asarray(eye) / np.linalg.norm(eye)
    H /= np.linalg.norm(H)
    predicted = math.degrees(math.atan2(-H[0], H[1])) % 180.0
    lights = LightRig(key_direction=tuple(L), key_color=(1, 1, 1), ambient=(0, 0, 0))
    hair = HairShading(diffuse=0.0, secondary_strength=0.0, primary_strength=1.0, primary_shift=0.0,
                       primary_exponent=40.0, shadow_absorption=0.0, width=0.0, min_width_px=1.5,
                       color_variation=0.0, hue_variation=0.0)
    st = StrandRenderSettings(supersample=2, srgb=False, background=(0, 0, 0), lights=lights, hair=hair)
    angles = np.arange(0.0, 180.0, 5.0)
    peak = []
    for a in angles:
        t = np.array([math.cos(math.radians(a)), math.sin(math.radians(a)), 0.0])
        P = (np.linspace(-0.05, 0.05, 8)[:, None] * t)[None].astype(np.float32)
        r = render_strands(P, cam, colors=[[0.5, 0.5, 0.5]], settings=st)
        peak.append(r.rgb.mean(-1)[r.mask > 0.5].max())
    best = angles[int(np.argmax(peak))]
    assert min(abs(best - predicted), 180 - abs(best - predicted)) <= 5.0, (best, predicted)
    assert max(peak) > 5 * min(peak)  # the highlight depends strongly on the tangent


def test_self_shadowing_darkens_hair_below_hair():
    # light from straight above: a dense sheet of strands shadows what is below it
    sheet = np.concatenate([line_strands([0.1], z=z) for z in np.linspace(-0.1, 0.1, 300)])
    ls = _LightSpace((0.0, 1.0, 0.0))
    pl = ls(sheet.astype(np.float64))
    seg = np.linalg.norm(np.diff(sheet, axis=1), axis=-1)
    T, lo, cell = _hair_shadow_volume(pl, seg, 5e-4, 32, 0.55)  # optical depth 0.55 per full coverage
    below = ls(np.array([[0.0, 0.0, 0.0], [0.1, 0.02, 0.05]]))
    above = ls(np.array([[0.0, 0.2, 0.0], [0.1, 0.18, 0.05]]))
    tb = _trilinear(T, (below - lo) / cell - 0.5)
    ta = _trilinear(T, (above - lo) / cell - 0.5)
    assert (ta > 0.98).all() and (tb < 0.75).all()  # coverage 300 x 0.5 mm / 0.2 m = 0.75
    # in a render: the same hair is darker with shadows than without
    P = scalp_groom(500)
    cam = Camera.orbit([0, -0.05, 0], 0.8, 20, 10, width=64, height=64, fov_y_deg=40)
    lit = render_strands(P, cam, settings=StrandRenderSettings(hair=HairShading(shadow_absorption=0.0)))
    shd = render_strands(P, cam)
    m = lit.mask > 0.9
    assert shd.rgb[m].mean() < lit.rgb[m].mean() - 0.01


def test_per_strand_colour_variation_is_fixed_by_the_seed():
    base = np.tile([[0.3, 0.2, 0.1]], (50, 1))
    a = strand_colors(base, HairShading(), 0)
    b = strand_colors(base, HairShading(), 0)
    c = strand_colors(base, HairShading(), 1)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert a.std(0).min() > 0.005
    assert np.allclose(strand_colors(base, HairShading(color_variation=0, hue_variation=0), 0), base)


def test_input_errors():
    cam = axis_camera()
    with pytest.raises(ValueError, match="points"):
        render_strands(np.zeros((3, 1, 3)), cam)
    with pytest.raises(ValueError, match="colours"):
        render_strands(line_strands([0.0, 0.1]), cam, colors=np.ones((3, 3)))
    with pytest.raises(ValueError, match="body_mode"):
        render_strands(line_strands([0.0]), cam, settings=StrandRenderSettings(body_mode="ghost"))
