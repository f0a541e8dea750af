"""SuperSplat compressed PLY writer (adapters/compressed_ply.py) and the layered sequence layout.

The format is decoded here a second time, independently of the project's reader: plyfile reads the
elements, and the bit fields are unpacked with numpy from the format's definition (SuperSplat's
compressed PLY: chunks of 256 splats, 11/10/11 positions and log scales in the chunk boxes, 2-bit index +
3 x 10-bit smallest-three quaternions, RGBA8 colour with chunk colour bounds, uint8 SH in [-4, 4])."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from plyfile import PlyData

from dgh_avatar.adapters.compressed_ply import (CompressedPlyError, LAYERED_LAYOUT, export_layered_sequence,
                                                 morton_order, read_layered_sequence, write_compressed_ply)
from dgh_avatar.adapters.ply import read_ply, write_ply
from dgh_avatar.gaussians import GaussianCloud

C0 = 0.28209479177387814


def random_cloud(n=700, degree=3, seed=0, extras=True):
    rng = np.random.default_rng(seed)
    k = (degree + 1) ** 2
    ex = {"layer": (np.arange(n) % 3).astype(np.int32)} if extras else {}
    return GaussianCloud(rng.normal(size=(n, 3)) * 0.3, rng.normal(size=(n, 4)), rng.uniform(-7, -2, (n, 3)),
                         rng.normal(size=n) * 2, rng.uniform(-1.5, 1.5, (n, k, 3)), ex)


def independent_decode(path):
    """Decode a compressed PLY with plyfile + numpy, following the format definition (not adapters/ply.py)."""
    ply = PlyData.read(str(path))
    names = [e.name for e in ply.elements]
    chunk, vert = ply["chunk"].data, ply["vertex"].data
    n = len(vert)
    ci = np.arange(n) // 256

    def field(v, shift, bits):
        return ((v.astype(np.uint64) >> shift) & ((1 << bits) - 1)).astype(np.float64) / ((1 << bits) - 1)

    def box(lo, hi, t):
        a, b = chunk[lo].astype(np.float64)[ci], chunk[hi].astype(np.float64)[ci]
        return a + (b - a) * t

    pp = vert["packed_position"]
    means = np.stack([box("min_x", "max_x", field(pp, 21, 11)), box("min_y", "max_y", field(pp, 11, 10)),
                      box("min_z", "max_z", field(pp, 0, 11))], 1)
    ps = vert["packed_scale"]
    logs = np.stack([box("min_scale_x", "max_scale_x", field(ps, 21, 11)),
                     box("min_scale_y", "max_scale_y", field(ps, 11, 10)),
                     box("min_scale_z", "max_scale_z", field(ps, 0, 11))], 1)
    pr = vert["packed_rotation"].astype(np.uint64)
    idx = (pr >> 30).astype(int)
    three = np.stack([(field(pr, s, 10) - 0.5) * 2 / math.sqrt(2) for s in (20, 10, 0)], 1)
    quats = np.zeros((n, 4))
    for r in range(n):  # slow and plain on purpose: the other three fill the slots around the largest
        others = [j for j in range(4) if j != idx[r]]
        quats[r, others] = three[r]
        quats[r, idx[r]] = math.sqrt(max(0.0, 1.0 - float((three[r] ** 2).sum())))
    pc = vert["packed_color"]
    rgb = np.stack([box(f"min_{c}", f"max_{c}", field(pc, s, 8)) for c, s in zip("rgb", (24, 16, 8))], 1)
    alpha = field(pc, 0, 8)
    rest = None
    if "sh" in names:
        sh = ply["sh"].data
        b = np.stack([sh[f"f_rest_{i}"] for i in range(len(sh.dtype.names))], 1).astype(np.float64)
        u = np.where(b == 0, 0.0, np.where(b == 255, 1.0, (b + 0.5) / 256.0))
        rest = (u - 0.5) * 8.0  # channel-major
    return dict(names=names, vertex_props=list(vert.dtype.names), chunk=chunk, means=means, log_scales=logs,
                quats=quats, rgb=rgb, alpha=alpha, rest=rest, n=n)


def test_independent_decoding_matches_the_input(tmp_path):
    c = random_cloud()
    res = write_compressed_ply(tmp_path / "c.ply", c)
    d = independent_decode(res.path)
    o = res.order
    assert sorted(o.tolist()) == list(range(len(c)))
    # exactly the three elements PlayCanvas/SuperSplat accept, properties in their order, extras dropped
    assert d["names"] == ["chunk", "vertex", "sh"]
    assert d["vertex_props"] == ["packed_position", "packed_rotation", "packed_scale", "packed_color"]
    assert len(d["chunk"]) == 3 and res.count == 700 and res.bytes == (tmp_path / "c.ply").stat().st_size
    ci = np.arange(700) // 256
    ch = d["chunk"]
    ext = np.stack([ch["max_x"] - ch["min_x"], ch["max_y"] - ch["min_y"], ch["max_z"] - ch["min_z"]], 1)[ci]
    # half a quantisation level (+ float32 slack) per axis: 11/10/11 bits over the chunk box
    step = ext / np.array([2047, 1023, 2047])
    means = c.means.numpy()[o]
    assert (np.abs(d["means"] - means) <= 0.5 * step + 1e-6).all()
    sext = np.stack([ch["max_scale_x"] - ch["min_scale_x"], ch["max_scale_y"] - ch["min_scale_y"],
                     ch["max_scale_z"] - ch["min_scale_z"]], 1)[ci]
    assert (np.abs(d["log_scales"] - c.log_scales.numpy()[o]) <= 0.5 * sext / np.array([2047, 1023, 2047]) + 1e-5).all()
    q = c.unit_quats().numpy()[o]
    dots = np.abs((d["quats"] * q).sum(1))
    assert dots.min() > 1 - 2e-5  # same rotation up to sign; 10 bits per component
    rgb = c.sh[:, 0].numpy()[o] * C0 + 0.5
    cext = np.stack([ch["max_r"] - ch["min_r"], ch["max_g"] - ch["min_g"], ch["max_b"] - ch["min_b"]], 1)[ci]
    assert (np.abs(d["rgb"] - rgb) <= 0.5 * cext / 255 + 1e-6).all()
    alpha = torch.sigmoid(c.logit_opacities).numpy()[o]
    assert np.abs(d["alpha"] - alpha).max() <= 0.5 / 255 + 1e-7
    rest = c.sh[:, 1:].numpy()[o].transpose(0, 2, 1).reshape(700, 45)  # channel-major like f_rest
    assert np.abs(d["rest"] - rest).max() <= 1 / 32 + 1e-6  # 8/256 steps, floor quantisation
    # the project's reader decodes the same numbers as the independent reading
    r = read_ply(res.path)
    np.testing.assert_allclose(r.means.numpy(), d["means"], atol=1e-6)
    np.testing.assert_allclose(r.log_scales.numpy(), d["log_scales"], atol=1e-5)
    np.testing.assert_allclose(np.abs((r.unit_quats().numpy() * d["quats"]).sum(1)), 1.0, atol=1e-6)
    np.testing.assert_allclose(r.sh[:, 0].numpy() * C0 + 0.5, d["rgb"], atol=1e-5)
    np.testing.assert_allclose(r.sh[:, 1:].numpy().transpose(0, 2, 1).reshape(700, 45), d["rest"], atol=1e-6)


def test_chunks_are_spatially_compact():
    """Morton order: chunks of a spread cloud cover far less than the whole box (finer steps)."""
    rng = np.random.default_rng(1)
    m = rng.uniform(-1, 1, (4096, 3))
    o = morton_order(m)
    assert sorted(o.tolist()) == list(range(4096))
    per_chunk = m[o].reshape(16, 256, 3)
    vol = np.prod(per_chunk.max(1) - per_chunk.min(1), axis=1)
    assert vol.mean() < 0.25 * 8.0  # whole box volume is 8; 16 z-order cells are 1/16 each (plus spill)


def test_keep_extras_sh_degree_and_order(tmp_path):
    c = random_cloud(n=300, degree=2)
    res = write_compressed_ply(tmp_path / "k.ply", c, extras="keep", sh_degree=1, sort="none")
    np.testing.assert_array_equal(res.order, np.arange(300))
    r = read_ply(res.path)
    assert r.sh_degree == 1 and r.extras["layer"].tolist() == c.extras["layer"].tolist()
    d = independent_decode(res.path)
    assert d["vertex_props"][4:] == ["layer"] and d["rest"].shape == (300, 9)
    r0 = write_compressed_ply(tmp_path / "z.ply", c, sh_degree=0)
    assert independent_decode(r0.path)["names"] == ["chunk", "vertex"] and read_ply(r0.path).sh_degree == 0


def test_degenerate_and_bad_clouds(tmp_path):
    # all splats at one point with one scale: zero-size chunk boxes decode to the exact values
    n = 10
    c = GaussianCloud(np.tile([0.1, 0.2, 0.3], (n, 1)), np.tile([0.0, 0.0, 1.0, 0.0], (n, 1)), np.full((n, 3), -5.0),
                      np.zeros(n), np.zeros((n, 1, 3)))
    r = read_ply(write_compressed_ply(tmp_path / "d.ply", c).path)
    np.testing.assert_allclose(r.means.numpy(), c.means.numpy(), atol=1e-7)
    np.testing.assert_allclose(r.log_scales.numpy(), -5.0, atol=1e-6)
    np.testing.assert_allclose(np.abs(r.quats.numpy()[:, 2]), 1.0, atol=1e-6)
    bad = random_cloud(n=20)
    bad.means[3, 1] = float("nan")
    with pytest.raises(CompressedPlyError, match=r"b\.ply.*1 splats have NaN"):
        write_compressed_ply(tmp_path / "b.ply", bad)
    assert not (tmp_path / "b.ply").exists()
    with pytest.raises(CompressedPlyError, match="sh_degree"):
        write_compressed_ply(tmp_path / "b.ply", c, sh_degree=4)
    empty = write_compressed_ply(tmp_path / "e.ply", GaussianCloud.empty())
    assert len(read_ply(empty.path)) == 0


def _toy_avatar(strands=120, body=3000, sh=1):
    from dgh_avatar.layer import LayeredAvatar, RigidHairLayer
    from dgh_avatar.toy import make_groom, toy_body, toy_body_gaussians

    b = toy_body()
    return LayeredAvatar(toy_body_gaussians(b, body, seed=0),
                         {"hair": RigidHairLayer(make_groom("straight", strands, 12, seed=0, body=b), sh_degree=sh)})


def _render(cloud):
    from dgh_avatar.camera import Camera
    from dgh_avatar.render.rasterize import render_cloud

    cam = Camera.orbit([0.0, 1.45, 0.0], 1.0, 30.0, 8.0, width=128, height=128, fov_y_deg=40)
    with torch.no_grad():
        return render_cloud(cloud, cam, background=(1.0, 1.0, 1.0), return_depth=False).rgb


def test_compressed_render_psnr(tmp_path):
    """A compressed PLY read back renders within the stated error of the original: >= 50 dB on this toy
    scene (57.6 dB measured; the demo sequence: see benchmarks/bench_compressed_ply.py). The merged cloud
    keeps its ``layer`` extra, so body and hair splats are chunked apart."""
    from dgh_avatar.metrics import psnr
    from dgh_avatar.motion import HeadPose

    avatar = _toy_avatar()
    cloud = avatar.frame(HeadPose.from_euler(yaw=20.0))
    cloud.extras = {"layer": cloud.extras["layer"]}
    write_ply(tmp_path / "ref.ply", cloud)
    res = write_compressed_ply(tmp_path / "c.ply", cloud)
    ref, got = read_ply(tmp_path / "ref.ply"), read_ply(res.path)
    p = psnr(_render(got), _render(ref))
    assert p >= 50.0, p
    assert (tmp_path / "ref.ply").stat().st_size / res.bytes > 4.2  # SH 1: 132 vs ~25 bytes a splat


def test_layered_sequence_round_trip(tmp_path):
    """Uncompressed layered files rebuild every merged frame exactly as LayeredAvatar.step made it
    (body skinned again from body.ply + the head pose); compressed ones within the PSNR bound."""
    from dgh_avatar.metrics import psnr
    from dgh_avatar.motion import random_motion

    avatar = _toy_avatar()
    motion = random_motion(3, fps=25, seed=2)
    seen = []
    rec = export_layered_sequence(avatar, motion, tmp_path / "raw", compress=False,
                                  on_frame=lambda i, c, f: seen.append(c))
    man = json.loads((tmp_path / "raw" / "manifest.json").read_text())
    assert man["layout"] == LAYERED_LAYOUT and man["frames"][2] == {"hair": "hair_00002.ply"}  # uncompressed
    assert man["body_skinning"] == "body_skin.npz" and man["layers"] == {"body": 0, "hair": 1}
    assert rec.files[0].name == "body.ply" and len(rec.files) == 4
    seq = read_layered_sequence(tmp_path / "raw")
    assert seq.num_frames == 3 and seq.fps == 25 and seq.layers == {0: "body", 1: "hair"}
    for i, want in enumerate(seen):
        got = seq.frame(i)
        np.testing.assert_array_equal(got.extras["layer"], want.extras["layer"])
        np.testing.assert_allclose(got.means.numpy(), want.means.numpy(), atol=1e-6)
        np.testing.assert_allclose(got.quats.numpy(), want.quats.numpy(), atol=1e-6)
        np.testing.assert_allclose(got.sh.numpy(), want.sh.numpy(), atol=1e-5)
        np.testing.assert_array_equal(got.log_scales.numpy(), want.log_scales.numpy())
    crec = export_layered_sequence(avatar, motion, tmp_path / "comp", compress=True)
    assert [f.name for f in crec.files] == ["body.compressed.ply"] + [f"hair_{i:05d}.compressed.ply" for i in range(3)]
    cseq = read_layered_sequence(tmp_path / "comp")
    for i in (0, 2):
        assert psnr(_render(cseq.frame(i)), _render(seen[i])) >= 45.0


def test_layered_sequence_bad_folders(tmp_path):
    with pytest.raises(CompressedPlyError, match="no manifest.json"):
        read_layered_sequence(tmp_path)
    (tmp_path / "manifest.json").write_text(json.dumps({"frames": ["a.ply"]}))
    with pytest.raises(CompressedPlyError, match="not a layered sequence"):
        read_layered_sequence(tmp_path)
    (tmp_path / "manifest.json").write_text(json.dumps({"layout": "layered", "layers": {"body": 0, "hair": 1},
                                                        "frames": [{"hair": "hair_00000.ply"}]}))
    with pytest.raises(CompressedPlyError, match=r"hair_00000\.ply: missing \(frame 0"):
        read_layered_sequence(tmp_path)


def test_viewer_opens_layered_folders(tmp_path):
    """dgh view's sequence source (viewer/sources.py) plays a layered folder frame by frame."""
    from dgh_avatar.motion import random_motion
    from dgh_avatar.viewer.sources import open_source

    avatar = _toy_avatar(strands=40, body=500, sh=0)
    export_layered_sequence(avatar, random_motion(2, seed=1), tmp_path, compress=True)
    src = open_source(tmp_path)
    assert src.num_frames == 2 and src.layers == {0: "body", 1: "hair"}
    want = read_layered_sequence(tmp_path).frame(1)
    got = src.frame(1).cloud
    np.testing.assert_array_equal(got.means.numpy(), want.means.numpy())
    assert (got.extras["layer"] == 1).sum() == 40 * 11


def test_dgh_animate_compress_and_abc(tmp_path):
    """dgh animate --compress writes the layered compressed layout (no frame_*.ply) that reads back;
    --abc adds hair.abc with the strands of every frame."""
    from dgh_avatar.cli import main

    out = tmp_path / "anim"
    args = ["animate", "--model", "rigid", "--frames", "2", "--body-gaussians", "600", "--no-video", "--no-preview",
            "--compress", "--out", str(out)]
    from dgh_avatar.adapters.alembic import alembic_available

    if alembic_available():
        args.append("--abc")
    assert main(args) == 0
    assert not list(out.glob("frame_*.ply")) and (out / "body.compressed.ply").is_file()
    seq = read_layered_sequence(out)
    assert seq.num_frames == 2 and len(seq.frame(1)) == json.loads((out / "manifest.json").read_text())["gaussians_per_frame"]
    rep = json.loads((out / "report.json").read_text())
    assert rep["frames"] == 2
    if alembic_available():
        from dgh_avatar.adapters.alembic import read_alembic_groom

        with np.load(out / "strands_hair.npz") as z:
            pts = z["points"]
        g = read_alembic_groom(out / "hair.abc")
        np.testing.assert_allclose(g.curves["strands"].frames(), pts, atol=1e-6)
        assert rep["outputs"]["abc"] == str(out / "hair.abc")


def test_dgh_render_reads_layered_folders(tmp_path):
    """dgh render (commands/render.py) renders every frame of a layered folder, as rebuilt by the reader."""
    from PIL import Image

    from dgh_avatar.cli import main
    from dgh_avatar.motion import random_motion

    avatar = _toy_avatar(strands=40, body=500, sh=0)
    export_layered_sequence(avatar, random_motion(2, seed=1), tmp_path / "seq", compress=True)
    assert main(["render", str(tmp_path / "seq"), "--out", str(tmp_path / "r.png"), "--resolution", "48"]) == 0
    pngs = sorted((tmp_path / "r").glob("*.png"))
    assert len(pngs) == 2
    a, b = (np.asarray(Image.open(p), np.float32) for p in pngs)
    assert a.shape[:2] == (48, 48) and (a < 250).any()  # something drawn on the white background


def test_layered_static_body_has_no_skinning(tmp_path):
    """A body without head weights is stored once and shown unchanged in every frame."""
    from dgh_avatar.layer import HEAD_WEIGHT_KEY, LayeredAvatar
    from dgh_avatar.motion import random_motion

    a = _toy_avatar(strands=30, body=400, sh=0)
    body = a.body
    still = GaussianCloud(body.means, body.quats, body.log_scales, body.logit_opacities, body.sh,
                          {k: v for k, v in body.extras.items() if k != HEAD_WEIGHT_KEY})
    avatar = LayeredAvatar(still, a.layers)
    seen = []
    export_layered_sequence(avatar, random_motion(2, seed=3), tmp_path, compress=False,
                            on_frame=lambda i, c, f: seen.append(c))
    assert json.loads((tmp_path / "manifest.json").read_text())["body_skinning"] is None
    assert not (tmp_path / "body_skin.npz").exists()
    seq = read_layered_sequence(tmp_path)
    for i in range(2):
        np.testing.assert_array_equal(seq.frame(i).means.numpy(), seen[i].means.numpy())
