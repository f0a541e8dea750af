"""Toy avatar: body mesh and SDF (canonical and posed), body Gaussians, procedural grooms."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from dgh_avatar.body import BodyError, BodyModel, TriangleMeshSDF, cap_boundary_loops, voxel_centers
from dgh_avatar.groom import GroomError
from dgh_avatar.motion import HeadPose
from dgh_avatar.toy import (
    GROOM_STYLES,
    HAIR_MARGIN,
    HEAD_CENTER,
    STYLES,
    make_groom,
    toy_avatar,
    toy_body,
    toy_body_gaussians,
    toy_sdf,
)

POSE = HeadPose.from_euler(yaw=40.0, pitch=20.0, roll=-15.0)


@pytest.fixture(scope="module")
def body() -> BodyModel:
    return toy_body()


@pytest.fixture(scope="module")
def grooms(body) -> dict:
    return {s: make_groom(s, num_strands=200, num_vertices=16, seed=3, body=body) for s in GROOM_STYLES}


def _surface_samples(body, n, seed=0):
    m = body.to_trimesh()
    pts, fi = trimesh.sample.sample_surface(m, n, seed=seed)
    return np.asarray(pts), np.asarray(m.face_normals[fi])


# ---------------------------------------------------------------------- mesh
def test_mesh_closed_and_oriented(body):
    m = body.to_trimesh()
    assert m.is_watertight and m.is_winding_consistent
    assert m.volume > 0  # outward normals
    assert m.euler_number == 2  # one closed genus-0 surface
    assert 5000 < body.num_vertices < 40000
    assert body.faces.dtype == np.int32 and body.vertices.dtype == np.float32
    lo, hi = body.bounds()
    assert 0.38 < hi[0] - lo[0] < 0.46  # across the shoulders
    assert 1.03 < lo[1] < 1.08 and 1.70 < hi[1] < 1.74  # waist .. top of the head


def test_toy_body_is_cached_and_read_only(body):
    assert toy_body() is body
    with pytest.raises(ValueError):
        body.vertices[0, 0] = 1.0


def test_parts_are_closed(body):
    parts = body.part_meshes()
    assert set(parts) == {"head", "torso"}
    for v, f in parts.values():
        m = trimesh.Trimesh(v, f, process=False)
        assert m.is_watertight and m.is_winding_consistent and m.volume > 0


def test_cap_boundary_loops_closes_a_cut_sphere():
    s = trimesh.creation.icosphere(3)
    keep = s.vertices[s.faces].mean(1)[:, 1] > 0.2
    used = np.unique(s.faces[keep])
    remap = np.full(len(s.vertices), -1)
    remap[used] = np.arange(used.size)
    v, f = cap_boundary_loops(s.vertices[used], remap[s.faces[keep]])
    m = trimesh.Trimesh(v, f, process=False)
    assert m.is_watertight and m.is_winding_consistent and m.volume > 0


# ---------------------------------------------------------------------- SDF, canonical
def test_sdf_matches_analytic_near_surface(body):
    pts, n = _surface_samples(body, 5000)
    off = np.random.default_rng(0).uniform(-0.005, 0.005, len(pts))
    q = pts + off[:, None] * n
    d_mesh = body.sdf(q)
    assert np.abs(d_mesh - off).max() < 2e-4  # exact distance along the face normal
    assert np.abs(d_mesh - toy_sdf(q)).max() < 2.5e-3  # marching cubes vs the analytic shape


def test_sdf_sign_agrees_with_analytic_away_from_surface(body):
    lo, hi = body.bounds(padding=0.1)
    p = np.random.default_rng(1).uniform(lo, hi, (20000, 3))
    a = toy_sdf(p)
    d = body.sdf(p)
    far = np.abs(a) > 0.01
    assert far.sum() > 15000
    assert (np.sign(d[far]) == np.sign(a[far])).all()
    # 1-Lipschitz in both directions around the mesh: the mesh SDF is within a few mm of the analytic one
    # where the analytic one is exact (outside, off the smooth-union blends) and never wrong by much
    assert np.abs(d - a).max() < 0.05


def test_sdf_known_points(body):
    head = np.array([HEAD_CENTER])
    d = body.sdf(head)
    assert d.shape == (1,) and d.dtype == np.float32
    assert -0.08 < d[0] < -0.07  # ~the smallest head half axis
    front = np.array([[0.0, 1.6, 0.6]])
    assert 0.4 < body.sdf(front)[0] < 0.55
    chest = np.array([[0.0, 1.25, 0.0]])
    assert body.sdf(chest)[0] < -0.08
    # batch shape kept
    assert body.sdf(np.zeros((4, 5, 3))).shape == (4, 5)


def test_sdf_gradient_is_unit_and_outward(body):
    pts, n = _surface_samples(body, 2000, seed=2)
    q = pts + 0.01 * n
    d, g = body.sdf_and_normal(q)
    assert np.allclose(np.linalg.norm(g, axis=1), 1.0, atol=1e-5)
    # finite-difference check of the gradient
    eps = 1e-4
    fd = np.stack([(body.sdf(q + eps * e) - body.sdf(q - eps * e)) / (2 * eps) for e in np.eye(3)], 1)
    assert np.median(np.abs(fd - g).sum(1)) < 1e-2
    assert ((g * n).sum(1) > 0.5).mean() > 0.99


def test_sdf_backends_agree(body):
    # numba BVH vs numpy brute force on a coarse toy body (every triangle tested), and vs open3d
    coarse = toy_body(24)
    p = np.random.default_rng(3).uniform(*coarse.bounds(padding=0.05), (200, 3))
    pts, n = _surface_samples(coarse, 200, seed=4)
    p = np.concatenate([p, pts + 1e-3 * n, pts - 1e-3 * n, pts])
    ref = TriangleMeshSDF(coarse.vertices, coarse.faces, backend="reference").query(p)
    fast = TriangleMeshSDF(coarse.vertices, coarse.faces, backend="numba").query(p)
    assert np.abs(ref[0] - fast[0]).max() < 1e-9
    assert np.abs(ref[1] - fast[1]).max() < 1e-6
    try:
        import open3d  # noqa: F401
    except ImportError:
        return
    p = np.random.default_rng(5).uniform(*body.bounds(padding=0.05), (2000, 3))
    o3 = TriangleMeshSDF(body.vertices, body.faces, backend="open3d").query(p)[0]
    assert np.abs(o3 - body.sdf(p)).max() < 1e-5  # float32 inside open3d


def test_sdf_grid_layout(body):
    lo, hi = np.array([-0.25, 1.0, -0.15]), np.array([0.25, 1.8, 0.15])
    g = body.sdf_grid(lo, hi, 8)
    assert g.shape == (8, 8, 8) and g.dtype == np.float32
    c = voxel_centers(lo, hi, 8)
    i, j, k = 3, 6, 4
    expect = lo + (np.array([i, j, k]) + 0.5) * (hi - lo) / 8
    assert np.allclose(c[i, j, k], expect)
    assert g[i, j, k] == pytest.approx(body.sdf(expect[None])[0], abs=1e-6)
    # x is the first axis: the grid is symmetric in x (the body is), not in z
    g2 = body.sdf_grid(lo, hi, (6, 10, 4))
    assert g2.shape == (6, 10, 4)


# ---------------------------------------------------------------------- pose
def test_posed_vertices(body):
    v0 = body.posed_vertices(HeadPose.identity())
    assert np.allclose(v0, body.vertices, atol=1e-6)
    v = body.posed_vertices(POSE)
    torso = body.head_weights == 0
    head = body.head_weights == 1
    assert torso.sum() > 1000 and head.sum() > 1000
    assert np.array_equal(v[torso], body.vertices[torso])
    assert np.allclose(v[head], POSE.apply(body.vertices[head].astype(np.float64)), atol=1e-5)


def test_head_weights(body):
    y = body.vertices[:, 1]
    w = body.head_weights
    assert w[np.argmax(y)] == 1.0  # top of the head
    assert (w[y < 1.40] == 0).all()  # shoulders, chest, waist
    assert (w[y > 1.56] == 1).all()
    mid = (y > 1.47) & (y < 1.51)
    assert ((w[mid] > 0.1) & (w[mid] < 0.9)).all()


def test_posed_sdf_follows_the_head(body):
    inside = np.array([[0.0, 1.64, 0.02], [0.03, 1.68, -0.03], [-0.04, 1.6, 0.04]])
    d0 = body.sdf(inside)
    assert (d0 < -0.01).all()
    moved = POSE.apply(inside)
    d1 = body.sdf(moved, POSE)
    assert np.allclose(d1, d0, atol=1e-5)
    assert (body.sdf(moved) != d1).any()  # the canonical SDF does not know the head moved
    # a point on the head surface moves with it
    top = body.vertices[np.argmax(body.vertices[:, 1])][None].astype(np.float64)
    assert abs(body.sdf(POSE.apply(top), POSE)[0]) < 1e-5


def test_posed_sdf_torso_unchanged(body):
    rng = np.random.default_rng(5)
    p = rng.uniform([-0.3, 1.0, -0.2], [0.3, 1.38, 0.2], (3000, 3))
    assert np.allclose(body.sdf(p, POSE), body.sdf(p), atol=1e-6)


def test_posed_sdf_at_identity_is_exact_outside(body):
    p = np.random.default_rng(6).uniform(*body.bounds(padding=0.08), (5000, 3))
    d = body.sdf(p)
    dp = body.sdf(p, HeadPose.identity())
    assert np.abs(dp - d)[d > 0].max() < 1e-6
    assert (np.sign(dp) == np.sign(d)).all()


def test_posed_sdf_gradient_rotates(body):
    pts, n = _surface_samples(body, 500, seed=7)
    on_head = pts[:, 1] > 1.6
    q = pts[on_head] + 0.01 * n[on_head]
    _, g0 = body.sdf_and_normal(q)
    d1, g1 = body.sdf_and_normal(POSE.apply(q), POSE)
    assert np.allclose(d1, 0.01, atol=1e-4)
    assert np.allclose(g1, g0 @ POSE.rotation.T, atol=1e-4)


# ---------------------------------------------------------------------- files and errors
def test_save_load_round_trip(body, tmp_path):
    path = tmp_path / "body.npz"
    body.save(path)
    b2 = BodyModel.load(path)
    assert np.array_equal(b2.vertices, body.vertices) and np.array_equal(b2.faces, body.faces)
    assert np.array_equal(b2.head_weights, body.head_weights) and np.allclose(b2.pivot, body.pivot)
    assert b2.name == body.name
    p = np.array([[0.0, 1.7, 0.1], [0.1, 1.3, 0.2]])
    assert np.allclose(b2.sdf(p, POSE), body.sdf(p, POSE))
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(BodyError):
        BodyModel.load(tmp_path / "bad.npz")


def test_from_mesh_checks():
    box = trimesh.creation.box((0.4, 1.0, 0.3))
    box.vertices += [0, 1.2, 0]
    b = BodyModel.from_mesh(box.vertices, box.faces[:, ::-1])  # inward faces are flipped
    assert b.sdf(np.array([[0.0, 1.2, 0.0]]))[0] == pytest.approx(-0.15, abs=1e-6)
    with pytest.raises(BodyError, match="watertight"):
        BodyModel.from_mesh(box.vertices, box.faces[:-1])
    with pytest.raises(BodyError):
        BodyModel(box.vertices, box.faces, (0, 1.5, 0), np.ones(3))


# ---------------------------------------------------------------------- scalp
def test_scalp_region(body):
    idx = body.scalp_vertices()
    assert idx.size > 300
    v = body.vertices[idx]
    assert (body.head_weights[idx] == 1).all()
    assert np.argmax(body.vertices[:, 1]) in idx  # crown
    c = np.asarray(HEAD_CENTER)
    side = (np.abs(v[:, 0]) > 0.06) & (np.abs(v[:, 2] - c[2]) < 0.03)
    assert side.sum() > 10 and (v[side, 1] > c[1] + 0.01).all()  # above the ears
    face = (v[:, 2] > 0.06) & (np.abs(v[:, 0]) < 0.03)
    assert (v[face, 1] > 1.66).all()  # above the forehead
    assert v[:, 1].min() < 1.59  # down to the nape at the back
    assert body.scalp_faces().size > 500


# ---------------------------------------------------------------------- body Gaussians
def test_body_gaussians(body):
    g = toy_body_gaussians(body, count=4000, seed=1)
    assert len(g) == 4000 and g.sh_degree == 0
    m = g.means.numpy()
    assert np.abs(body.sdf(m)).max() < 1e-5  # on the surface
    s = g.scales().numpy()
    assert (s[:, 2] < 0.2 * s[:, :2].min(1)).all()  # flat discs
    # the disc normal (third local axis) is along the surface normal
    nrm = g.rotations().numpy()[:, :, 2]
    assert (np.abs((nrm * body.sdf_grad(m)).sum(1)) > 0.8).mean() > 0.97
    o = g.opacities().numpy()
    assert o.min() >= 0.89 and o.max() <= 0.991
    w = g.extras["head_weight"]
    assert w.dtype == np.float32 and w.shape == (4000,) and w.min() >= 0 and w.max() <= 1
    assert (w[m[:, 1] > 1.56] > 0.99).all() and (w[m[:, 1] < 1.40] == 0).all()
    col = g.base_colors().numpy()
    face = (m[:, 1] > 1.55) & (m[:, 1] < 1.62) & (m[:, 2] > 0.05)
    torso = m[:, 1] < 1.35
    assert (col[face, 0] > col[face, 2] + 0.1).mean() > 0.9  # skin
    assert (col[torso, 2] > col[torso, 0] + 0.1).all()  # shirt


def test_body_gaussians_sh_degree_and_seed(body):
    a = toy_body_gaussians(body, count=500, seed=0, sh_degree=2)
    assert a.sh.shape == (500, 9, 3) and float(a.sh[:, 1:].abs().max()) == 0.0
    b = toy_body_gaussians(body, count=500, seed=0)
    assert np.array_equal(a.means.numpy(), b.means.numpy())
    c = toy_body_gaussians(body, count=500, seed=1)
    assert not np.array_equal(a.means.numpy(), c.means.numpy())


# ---------------------------------------------------------------------- grooms
def _turning_angle(P: np.ndarray) -> float:
    t = np.diff(P, axis=1)
    t /= np.linalg.norm(t, axis=-1, keepdims=True)
    return float(np.arccos(np.clip((t[:, 1:] * t[:, :-1]).sum(-1), -1, 1)).mean())


@pytest.mark.parametrize("style", GROOM_STYLES)
def test_groom_style(body, grooms, style):
    g = grooms[style]
    P = g.points
    assert P.shape == (200, 16, 3) and P.dtype == np.float32
    assert g.colors.shape == (200, 3) and np.all((g.colors >= 0) & (g.colors <= 1))
    assert np.allclose(g.thickness.mean(), 7e-5, rtol=0.15)
    d = body.sdf(P)
    assert (d >= 0).all()  # no vertex inside the body
    assert (d[:, 1:] >= HAIR_MARGIN * 0.95).all()
    assert (np.abs(d[:, 0]) < 2e-3).all()  # roots on the scalp
    scalp = body.scalp_mask()
    near = body.vertices[scalp]
    from scipy.spatial import cKDTree

    assert (cKDTree(near).query(P[:, 0])[0] < 0.012).all()  # ... on its scalp part
    c = np.asarray(HEAD_CENTER)
    side = (np.abs(P[:, 0, 0]) > 0.06) & (np.abs(P[:, 0, 2] - c[2]) < 0.03)
    assert (P[side, 0, 1] > c[1] + 0.01).all()  # above the ears
    L = g.strand_lengths()
    assert np.allclose(L, STYLES[style].length, rtol=0.03)


@pytest.mark.parametrize("style", GROOM_STYLES)
def test_groom_determinism(body, grooms, style):
    again = make_groom(style, num_strands=200, num_vertices=16, seed=3, body=body)
    assert np.array_equal(again.points, grooms[style].points)
    assert np.array_equal(again.colors, grooms[style].colors)
    other = make_groom(style, num_strands=200, num_vertices=16, seed=4, body=body)
    assert not np.allclose(other.points, grooms[style].points)


def test_groom_shapes_differ(grooms, body):
    straight = _turning_angle(grooms["straight"].points)
    curly = _turning_angle(grooms["curly"].points)
    wavy = _turning_angle(grooms["wavy"].points)
    assert curly > 4 * straight and wavy > straight
    # straight hair reaches the shoulders, short hair stays on the head
    assert grooms["straight"].points[:, -1, 1].min() < 1.40
    assert grooms["short"].points[:, :, 1].min() > 1.5
    assert np.abs(body.sdf(grooms["short"].points)).max() < 0.05


def test_ponytail_converges(grooms):
    P = grooms["ponytail"].points
    roots, tips = P[:, 0], P[:, -1]
    root_width = np.ptp(roots[:, 0])
    assert root_width > 0.1
    assert np.ptp(tips[:, 0]) < 0.4 * root_width  # the tail is narrower than the head
    assert np.linalg.norm(tips[:, [0, 2]] - tips[:, [0, 2]].mean(0), axis=1).max() < 0.05
    assert (tips[:, 2] < -0.05).all() and (tips[:, 1] < 1.55).all()  # hanging behind the head


def test_groom_options(body):
    g = make_groom("short", num_strands=50, num_vertices=8, length=0.1, seed=0, body=body)
    assert g.points.shape == (50, 8, 3)
    assert np.allclose(g.strand_lengths(), 0.1, rtol=0.03)
    with pytest.raises(GroomError, match="unknown groom style"):
        make_groom("mohawk")
    with pytest.raises(GroomError):
        make_groom("short", num_strands=0)
    with pytest.raises(GroomError):
        make_groom("short", num_vertices=1)


def test_toy_avatar(body):
    a = toy_avatar(seed=0, body_gaussians=1000, style="short", num_strands=40)
    assert a.body is body and len(a.body_gaussians) == 1000 and a.groom.num_strands == 40
