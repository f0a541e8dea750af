"""Strand file adapters: round trips, the real files from other tools, unit/axis options, bad input."""
from __future__ import annotations

import json
import re
import struct
from pathlib import Path

import numpy as np
import pytest

from dgh_avatar.adapters.strands import (
    STRAND_EXTENSIONS,
    STRAND_WRITE_EXTENSIONS,
    StrandFormatError,
    read_strands,
    strands_info,
    write_strands,
)
from dgh_avatar.groom import Groom

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
STEM = "hair_ct2hair_bangs_100"
REAL = {
    "data": f"{STEM}.data",
    "hair": f"{STEM}.hair",
    "bin": f"{STEM}.bin",
    "ply_binary": f"{STEM}_strands_binary.ply",
    "ply_ascii": f"{STEM}_strands_ascii.ply",
}


def _real(key: str) -> Path:
    p = DATA / REAL[key]
    if not p.exists():
        pytest.skip(f"real strand file {p} not found (the shared data folder ../shared/data is absent)")
    return p


def _groom(seed: int = 0, S: int = 7) -> Groom:
    rng = np.random.default_rng(seed)
    counts = rng.integers(2, 12, S)
    strands = [rng.normal(size=(n, 3)).astype(np.float32) * 0.1 for n in counts]
    colors = rng.uniform(0, 1, (S, 3)).astype(np.float32)
    thickness = rng.uniform(5e-5, 1e-4, S).astype(np.float32)
    return Groom(strands, colors, thickness, name="test groom")


def _assert_same_geometry(a: Groom, b: Groom) -> None:
    np.testing.assert_array_equal(a.vertex_counts, b.vertex_counts)
    for sa, sb in zip(a.strands, b.strands):
        assert sa.dtype == sb.dtype == np.float32
        np.testing.assert_array_equal(sa, sb)


def _expect_error(path: Path, match: str | None = None, **kw) -> StrandFormatError:
    with pytest.raises(StrandFormatError) as ei:
        read_strands(path, **kw)
    msg = str(ei.value)
    assert str(path) in msg, msg
    assert ei.value.path == str(path)
    if match is not None:
        assert re.search(match, msg), msg
    return ei.value


# ---------------------------------------------------------------------------------------- round trips
@pytest.mark.parametrize("ext,kw", [(".data", {}), (".hair", {}), (".bin", {}), (".ply", {}),
                                    (".ply", {"binary": False}), (".npz", {}), (".usda", {})])
def test_round_trip(tmp_path, ext, kw):
    g = _groom()
    p = tmp_path / f"g{ext}"
    assert write_strands(p, g, **kw) == p
    h = read_strands(p)
    _assert_same_geometry(g, h)
    if ext == ".ply":
        assert np.abs(h.colors - g.colors).max() <= 1 / 255 + 1e-7
        np.testing.assert_array_equal(h.thickness, g.thickness)
    elif ext in (".hair", ".npz", ".usda"):
        np.testing.assert_array_equal(h.colors, g.colors)
        np.testing.assert_array_equal(h.thickness, g.thickness)
    if ext == ".npz":
        assert h.name == g.name
    elif ext == ".usda":
        assert h.name == "test_groom"  # the Xform prim above the curves (USD names: [A-Za-z0-9_])
    else:
        assert h.name == "g"
    # atomic write leaves no temporaries behind
    assert sorted(x.name for x in tmp_path.iterdir()) == [p.name]


def test_round_trip_hair_transparency_and_npz_extras(tmp_path):
    g = _groom()
    g = Groom(g.strands, g.colors, g.thickness, g.name, {"transparency": np.linspace(0, 0.5, 7).astype(np.float32)})
    for ext in (".hair", ".npz"):
        h = read_strands(write_strands(tmp_path / f"t{ext}", g))
        np.testing.assert_array_equal(h.extras["transparency"], g.extras["transparency"])


def test_ply_layout_as_written(tmp_path):
    from plyfile import PlyData

    g = _groom()
    p = write_strands(tmp_path / "g.ply", g)
    ply = PlyData.read(str(p))
    assert ply.text is False and ply.byte_order == "<"
    v, s, e = ply["vertex"].data, ply["strand"].data, ply["edge"].data
    assert v.dtype.names[:6] == ("x", "y", "z", "red", "green", "blue")
    assert v["x"].dtype == np.float32 and v["red"].dtype == np.uint8
    assert s["nsegs"].dtype == np.uint16
    np.testing.assert_array_equal(s["nsegs"].astype(int) + 1, g.vertex_counts)
    assert len(e) == g.num_points - g.num_strands
    assert ((e["vertex2"] - e["vertex1"]) == 1).all()


def test_format_override_and_extension_case(tmp_path):
    g = _groom()
    p = tmp_path / "strands.xyz"
    write_strands(p, g, format="hair")
    assert p.read_bytes()[:4] == b"HAIR"
    _assert_same_geometry(g, read_strands(p, format=".hair"))
    q = tmp_path / "UPPER.DATA"
    write_strands(q, g)
    _assert_same_geometry(g, read_strands(q))


def test_extension_tuples():
    assert set(STRAND_EXTENSIONS) == {".data", ".hair", ".bin", ".ply", ".npz", ".usda", ".usdc", ".usd", ".abc"}
    assert set(STRAND_WRITE_EXTENSIONS) == set(STRAND_EXTENSIONS) - {".usdc", ".usd"}


def test_npz_dense_points(tmp_path):
    pts = np.random.default_rng(1).normal(size=(4, 6, 3)).astype(np.float32)
    p = tmp_path / "dense.npz"
    np.savez(p, points=pts)
    g = read_strands(p)
    np.testing.assert_array_equal(g.points, pts)


# ------------------------------------------------------------------------------------------ real files
@pytest.fixture(scope="module")
def real_grooms():
    out = {}
    for key, name in REAL.items():
        p = DATA / name
        if not p.exists():
            pytest.skip(f"real strand file {p} not found (the shared data folder ../shared/data is absent)")
        out[key] = read_strands(p)
    return out


def test_real_files_decode_to_the_same_strands(real_grooms):
    ref = real_grooms["data"]
    assert ref.num_strands == 100
    assert ref.num_points == 1165
    assert ref.vertex_counts.min() == 5 and ref.vertex_counts.max() == 21
    assert round(float(ref.strand_lengths().mean()), 1) == 81.7  # millimetres
    for key in ("hair", "bin", "ply_binary"):
        _assert_same_geometry(ref, real_grooms[key])
    asc = real_grooms["ply_ascii"]
    np.testing.assert_array_equal(asc.vertex_counts, ref.vertex_counts)
    assert np.abs(asc.flat_points() - ref.flat_points()).max() <= 1e-4


def test_real_file_attributes(real_grooms):
    # the strand PLYs carry one colour per strand (replicated on its vertices)
    for key in ("ply_binary", "ply_ascii"):
        c = real_grooms[key].colors
        assert c.shape == (100, 3) and (c >= 0).all() and (c <= 1).all()
        assert np.allclose(np.round(c * 255), c * 255, atol=1e-4)
    # the .hair file has no thickness/colour arrays: its header defaults apply
    h = real_grooms["hair"]
    np.testing.assert_array_equal(h.thickness, np.ones(100, np.float32))
    np.testing.assert_array_equal(h.colors, np.ones((100, 3), np.float32))


def test_real_strands_info():
    info = strands_info(_real("hair"))
    json.dumps(info)
    assert info["format"] == "hair"
    assert info["strands"] == 100 and info["points"] == 1165
    assert info["vertices_per_strand"]["min"] == 5 and info["vertices_per_strand"]["max"] == 21
    assert round(info["mean_length"], 1) == 81.7
    assert info["has_colors"] is False and info["has_thickness"] is False
    assert info["header"]["flags"] == 0b11
    ply = strands_info(_real("ply_binary"))
    assert ply["format"] == "ply" and ply["has_colors"] is True
    lo, hi = np.array(ply["bounds"]["min"]), np.array(ply["bounds"]["max"])
    assert (hi > lo).all()


def test_real_files_convert(tmp_path, real_grooms):
    g = real_grooms["ply_binary"]
    from dgh_avatar.adapters.alembic import alembic_available

    for ext in STRAND_WRITE_EXTENSIONS:  # every format written is read back (the real groom: 5-21 points per strand)
        if ext == ".abc" and not alembic_available():
            continue  # the optional alembic3d package; tests/test_alembic.py says it is skipped
        _assert_same_geometry(g, read_strands(write_strands(tmp_path / f"c{ext}", g)))


# --------------------------------------------------------------------------------- units and axes
def test_scale_to_metres(tmp_path):
    g = _groom()
    p = write_strands(tmp_path / "g.hair", g)
    m = read_strands(p, scale=0.001)
    np.testing.assert_allclose(m.flat_points(), g.flat_points() * 0.001, rtol=1e-6)
    np.testing.assert_allclose(m.thickness, g.thickness * 0.001, rtol=1e-6)
    np.testing.assert_allclose(m.strand_lengths(), g.strand_lengths() * 0.001, rtol=1e-5)


def test_real_file_in_metres():
    g = read_strands(_real("data"), scale=0.001)
    assert round(float(g.strand_lengths().mean()), 4) == 0.0817


def test_up_axis(tmp_path):
    s = np.array([[0, 0, 0], [1, 2, 3]], np.float32)
    p = write_strands(tmp_path / "s.npz", Groom([s]))
    np.testing.assert_allclose(read_strands(p, up="+z").strands[0][1], [1, 3, -2])  # z -> y
    np.testing.assert_allclose(read_strands(p, up="-z").strands[0][1], [1, -3, 2])
    np.testing.assert_allclose(read_strands(p, up="-y").strands[0][1], [1, -2, -3])
    np.testing.assert_array_equal(read_strands(p, up="+y").strands[0], s)
    np.testing.assert_allclose(read_strands(p, up="+x").strands[0][1], [-2, 1, 3])  # x -> y
    np.testing.assert_allclose(read_strands(p, up="-x").strands[0][1], [2, -1, 3])
    with pytest.raises(ValueError):
        read_strands(p, up="up")


def test_real_groom_hangs_along_minus_x():
    # the CT2Hair bangs are not y-up: roots-to-tips run along -x, so up='+x' makes them hang down -y
    g = read_strands(_real("data"), scale=0.001, up="+x")
    d = np.stack([s[-1] - s[0] for s in g.strands]).mean(0)
    assert d[1] < -0.05 and abs(d[0]) < 0.01 and abs(d[2]) < 0.01


def test_up_axis_is_a_rotation(tmp_path):
    g = _groom()
    p = write_strands(tmp_path / "g.npz", g)
    for up in ("+z", "-z", "-y", "+x", "-x"):
        h = read_strands(p, up=up)
        np.testing.assert_allclose(h.strand_lengths(), g.strand_lengths(), rtol=1e-5)
        np.testing.assert_allclose(h.thickness, g.thickness, rtol=1e-6)


def test_transform_after_scale(tmp_path):
    g = _groom()
    p = write_strands(tmp_path / "g.npz", g)
    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 3.0]
    h = read_strands(p, scale=2.0, transform=T)
    np.testing.assert_allclose(h.flat_points(), g.flat_points() * 2.0 + [1, 2, 3], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(h.thickness, g.thickness * 2.0, rtol=1e-6)
    R = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], float)
    h = read_strands(p, transform=R)
    np.testing.assert_allclose(h.flat_points(), g.flat_points() @ R.T, atol=1e-6)
    with pytest.raises(ValueError):
        read_strands(p, transform=np.eye(2))


# ---------------------------------------------------------------------------------------- bad input
def _counted(counts, floats_per_point=3, values=None) -> bytes:
    parts = [struct.pack("<i", len(counts))]
    for i, n in enumerate(counts):
        parts.append(struct.pack("<i", n))
        pts = np.zeros((max(n, 0), floats_per_point), "<f4")
        pts[:, :3] = np.arange(max(n, 0) * 3).reshape(-1, 3) if values is None else values[i]
        parts.append(pts.tobytes())
    return b"".join(parts)


def _hair(S, P, flags=0b11, dseg=0, segments=None, points=None) -> bytes:
    header = b"HAIR" + struct.pack("<4I2f3f", S, P, flags, dseg, 1.0, 0.0, 1.0, 1.0, 1.0) + b"\0" * 88
    seg = b"" if segments is None else np.asarray(segments, "<u2").tobytes()
    pts = np.zeros((P, 3), "<f4") if points is None else np.asarray(points, "<f4")
    return header + seg + pts.tobytes()


def _ply(vertex_count, nsegs, props=("x", "y", "z"), fmt="ascii", rows=None) -> bytes:
    head = ["ply", f"format {fmt} 1.0", f"element vertex {vertex_count}"]
    head += [f"property float {p}" for p in props]
    head += [f"element strand {len(nsegs)}", "property ushort nsegs", "end_header"]
    text = "\n".join(head) + "\n"
    if rows is None:
        rows = [" ".join(["0.5"] * len(props)) for _ in range(vertex_count)]
    return (text + "\n".join(rows + [str(n) for n in nsegs]) + "\n").encode()


def test_unknown_extension(tmp_path):
    p = tmp_path / "g.obj"
    p.write_bytes(b"v 0 0 0\n")
    _expect_error(p, "unknown strand extension")
    with pytest.raises(StrandFormatError, match=re.escape(str(p))):
        write_strands(p, _groom())
    with pytest.raises(StrandFormatError, match=r"written as text: \.usda"):
        write_strands(tmp_path / "g.usdc", _groom())


@pytest.mark.parametrize("ext", STRAND_EXTENSIONS)
def test_empty_file(tmp_path, ext):
    p = tmp_path / f"empty{ext}"
    p.write_bytes(b"")
    _expect_error(p, "empty")


def test_wrong_magic(tmp_path):
    p = tmp_path / "g.hair"
    p.write_bytes(b"HIAR" + _hair(2, 4, segments=[1, 1])[4:])
    _expect_error(p, "magic")


@pytest.mark.parametrize("ext", [".data", ".hair", ".bin", ".ply", ".npz"])
def test_truncated(tmp_path, ext):
    p = tmp_path / f"g{ext}"
    write_strands(p, _groom())
    b = p.read_bytes()
    p.write_bytes(b[: len(b) - 10])
    _expect_error(p)


def test_truncated_ascii_ply(tmp_path):
    p = tmp_path / "g.ply"
    write_strands(p, _groom(), binary=False)
    lines = p.read_text().splitlines()
    p.write_text("\n".join(lines[: len(lines) // 2]) + "\n")
    _expect_error(p)


def test_zero_vertex_strand(tmp_path):
    p = tmp_path / "z.data"
    p.write_bytes(_counted([3, 0, 2]))
    _expect_error(p, "strand 1 has 0 vertices")


def test_truncated_header(tmp_path):
    p = tmp_path / "g.hair"
    p.write_bytes(_hair(2, 4, segments=[1, 1])[:60])
    _expect_error(p, "128-byte")
    q = tmp_path / "g.data"
    q.write_bytes(b"\x01\x00")
    _expect_error(q, "too short")


@pytest.mark.parametrize("fpp,ext", [(3, ".data"), (7, ".bin")])
def test_huge_counts(tmp_path, fpp, ext):
    p = tmp_path / f"huge{ext}"
    p.write_bytes(struct.pack("<i", 2**31 - 1) + _counted([3, 3], fpp)[4:])
    _expect_error(p, "truncated")
    b = bytearray(_counted([3, 3], fpp))
    b[4:8] = struct.pack("<i", 2**31 - 1)  # vertex count of strand 0
    p.write_bytes(bytes(b))
    _expect_error(p, "strand 0")


def test_huge_hair_counts(tmp_path):
    p = tmp_path / "huge.hair"
    p.write_bytes(_hair(2**31 - 1, 4, segments=[1, 1]))
    _expect_error(p, "truncated")
    four = np.zeros((4, 3))  # the file holds 4 points whatever its header says
    p.write_bytes(_hair(2, 0xFFFFFFFF, segments=[1, 1], points=four))
    _expect_error(p, "truncated")
    p.write_bytes(_hair(0xFFFFFFFF, 0xFFFFFFFF, flags=0b10, dseg=0, points=four))  # no segments array
    _expect_error(p, "truncated")


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian"])
def test_huge_ply_counts(tmp_path, fmt):
    p = tmp_path / "huge.ply"
    p.write_bytes(_ply(2**31 - 1, [1], fmt=fmt, rows=["0 0 0", "1 1 1"]))
    _expect_error(p, "truncated")


@pytest.mark.parametrize("ext", [".data", ".bin"])
def test_negative_counts(tmp_path, ext):
    fpp = 3 if ext == ".data" else 7
    p = tmp_path / f"neg{ext}"
    p.write_bytes(struct.pack("<i", -5) + _counted([2], fpp)[4:])
    _expect_error(p, "negative strand count")
    p.write_bytes(_counted([2, -3], fpp))
    _expect_error(p, "strand 1 has a negative")


def test_negative_counts_other_formats(tmp_path):
    p = tmp_path / "neg.npz"
    np.savez(p, points=np.zeros((4, 3), np.float32), counts=np.array([6, -2]))
    _expect_error(p, "negative")
    q = tmp_path / "neg.ply"
    q.write_bytes(_ply(4, [1, 1]).replace(b"element vertex 4", b"element vertex -4"))
    _expect_error(q, "negative")


def test_empty_grooms(tmp_path):
    cases = {
        "e.data": struct.pack("<i", 0),
        "e.bin": struct.pack("<i", 0),
        "e.hair": _hair(0, 0),
        "e.ply": _ply(0, []),
    }
    for name, content in cases.items():
        (tmp_path / name).write_bytes(content)
        _expect_error(tmp_path / name, "0 strands")
    p = tmp_path / "e.npz"
    np.savez(p, points=np.zeros((0, 3), np.float32), counts=np.zeros(0, np.int64))
    _expect_error(p, "0 strands")


@pytest.mark.parametrize("ext", [".data", ".bin", ".hair", ".ply", ".npz"])
def test_one_vertex_strand(tmp_path, ext):
    p = tmp_path / f"one{ext}"
    counts = [3, 2, 1, 4]
    if ext in (".data", ".bin"):
        p.write_bytes(_counted(counts, 3 if ext == ".data" else 7))
    elif ext == ".hair":
        p.write_bytes(_hair(4, 10, segments=np.array(counts) - 1))
    elif ext == ".ply":
        p.write_bytes(_ply(10, np.array(counts) - 1))
    else:
        np.savez(p, points=np.zeros((10, 3), np.float32), counts=np.array(counts))
    _expect_error(p, r"strand 2 has 1 vertex")


@pytest.mark.parametrize("ext", [".data", ".bin", ".hair", ".ply", ".npz"])
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite(tmp_path, ext, bad):
    g = _groom()
    p = tmp_path / f"nan{ext}"
    write_strands(p, g)
    if ext == ".ply":
        from plyfile import PlyData

        ply = PlyData.read(str(p), mmap=False)  # a memory map would alias the file being rewritten
        ply["vertex"].data["y"][g.vertex_counts[:3].sum() + 1] = bad
        ply.write(str(p))
    elif ext == ".npz":
        z = dict(np.load(p))
        z["points"][g.vertex_counts[:3].sum() + 1, 1] = bad
        np.savez(p, **z)
    else:
        # overwrite the y of vertex 1 of strand 3 in place: locate it by its float32 bit pattern
        target = np.float32(g.strands[3][1, 1]).tobytes()
        b = p.read_bytes()
        assert b.count(target) == 1
        p.write_bytes(b.replace(target, np.float32(bad).tobytes()))
    _expect_error(p, "strand 3 has non-finite")


def test_hair_point_count_disagrees_with_segments(tmp_path):
    p = tmp_path / "bad.hair"
    p.write_bytes(_hair(2, 5, segments=[1, 2]))  # consistent: 2 + 3 points
    np.testing.assert_array_equal(read_strands(p).vertex_counts, [2, 3])
    # a header point_count that matches the file size but not the segments sum
    p.write_bytes(_hair(2, 6, segments=[1, 2]))
    _expect_error(p, "point_count 6 disagrees")
    # no segments array: the default segment count must explain the point count
    p.write_bytes(_hair(2, 5, flags=0b10, dseg=1))
    _expect_error(p, "default segments")


def test_hair_without_segments_uses_default(tmp_path):
    p = tmp_path / "d.hair"
    pts = np.arange(18, dtype=np.float32).reshape(6, 3)
    p.write_bytes(_hair(2, 6, flags=0b10, dseg=2, points=pts))
    g = read_strands(p)
    np.testing.assert_array_equal(g.vertex_counts, [3, 3])
    np.testing.assert_array_equal(g.flat_points(), pts)


def test_hair_without_points_flag(tmp_path):
    p = tmp_path / "np.hair"
    p.write_bytes(_hair(2, 0, flags=0b1, segments=[1, 1], points=np.zeros((0, 3))))
    _expect_error(p, "no points array")


def test_trailing_bytes(tmp_path):
    p = tmp_path / "t.data"
    p.write_bytes(_counted([2, 3]) + b"\0\0\0\0")
    _expect_error(p, "unexpected bytes")
    # a .bin file read as .data is caught, not silently misread
    q = tmp_path / "t.bin"
    write_strands(q, _groom())
    with pytest.raises(StrandFormatError, match=re.escape(str(q))):
        read_strands(q, format="data")


def test_ply_vertex_count_mismatch(tmp_path):
    p = tmp_path / "m.ply"
    p.write_bytes(_ply(5, [1, 1]))
    _expect_error(p, r"sum\(nsegs \+ 1\)")


@pytest.mark.parametrize("missing", ["x", "y", "z"])
def test_ply_missing_coordinate(tmp_path, missing):
    p = tmp_path / "m.ply"
    props = tuple(a for a in "xyz" if a != missing)
    p.write_bytes(_ply(4, [1, 1], props=props))
    _expect_error(p, f"lacks property '{missing}'")


def test_ply_without_strand_element(tmp_path):
    p = tmp_path / "gs.ply"
    p.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
                  b"property float z\nend_header\n0 0 0\n1 1 1\n")
    _expect_error(p, "'strand' element")


def test_ply_double_and_float_colours(tmp_path):
    p = tmp_path / "d.ply"
    text = ("ply\nformat ascii 1.0\nelement vertex 3\nproperty double x\nproperty double y\nproperty double z\n"
            "property float r\nproperty float g\nproperty float b\nelement strand 1\nproperty int nsegs\n"
            "end_header\n0 0 0 0.5 0.25 1\n0 1 0 0.5 0.25 1\n0 2 0.5 0.5 0.25 1\n2\n")
    p.write_text(text)
    g = read_strands(p)
    np.testing.assert_array_equal(g.strands[0], [[0, 0, 0], [0, 1, 0], [0, 2, 0.5]])
    np.testing.assert_allclose(g.colors[0], [0.5, 0.25, 1.0])


def test_not_a_file_format(tmp_path):
    p = tmp_path / "junk.npz"
    p.write_bytes(b"this is not a zip archive")
    _expect_error(p, "npz")
    q = tmp_path / "junk.ply"
    q.write_bytes(b"solid ascii stl\n")
    _expect_error(q, "PLY")


# ----------------------------------------------------------------------------------------------- USD
def test_usda(tmp_path):
    g = _groom()
    p = write_strands(tmp_path / "g.usda", g)
    text = p.read_text()
    assert text.startswith("#usda 1.0")
    assert 'uniform token type = "linear"' in text
    assert 'def BasisCurves "strands"' in text
    counts = re.search(r"int\[\] curveVertexCounts = \[([^\]]*)\]", text).group(1)
    assert [int(c) for c in counts.split(",")] == g.vertex_counts.tolist()
    pts = re.search(r"point3f\[\] points = \[(.*?)\]\n", text).group(1)
    vals = np.array([float(x) for x in re.findall(r"[-+0-9.eE]+", pts)], np.float32).reshape(-1, 3)
    np.testing.assert_array_equal(vals, g.flat_points())
    widths = re.search(r"float\[\] widths = \[([^\]]*)\]", text).group(1)
    assert len(widths.split(",")) == g.num_strands
    cols = re.search(r"primvars:displayColor = \[(.*?)\] \(", text).group(1)
    assert cols.count("(") == g.num_strands
    assert text.count("{") == text.count("}")


def test_usda_opens_in_usd(tmp_path):
    pytest.importorskip("pxr", reason="usd-core (pxr) is not installed; the text checks cover .usda")
    from pxr import Usd, UsdGeom

    g = _groom()
    p = write_strands(tmp_path / "g.usda", g)
    stage = Usd.Stage.Open(str(p))
    assert stage is not None
    curves = UsdGeom.BasisCurves(stage.GetPrimAtPath(f"/{stage.GetDefaultPrim().GetName()}/strands"))
    assert list(curves.GetCurveVertexCountsAttr().Get()) == g.vertex_counts.tolist()
    assert len(curves.GetPointsAttr().Get()) == g.num_points


# ------------------------------------------------------------------------------------ PLY variants
def test_ply_big_endian_and_per_vertex_attributes(tmp_path):
    from plyfile import PlyData, PlyElement

    v = np.zeros(5, dtype=[("x", "f8"), ("y", "f8"), ("z", "f8"), ("thickness", "f4"),
                           ("red", "u2"), ("green", "u2"), ("blue", "u2")])
    v["y"] = np.arange(5)
    v["thickness"] = [1, 3, 2, 2, 2]
    v["red"] = 65535
    st = np.array([(1,), (2,)], dtype=[("nsegs", "i4")])
    p = tmp_path / "be.ply"
    PlyData([PlyElement.describe(v, "vertex"), PlyElement.describe(st, "strand")], byte_order=">").write(str(p))
    g = read_strands(p, scale=0.5)
    np.testing.assert_array_equal(g.vertex_counts, [2, 3])
    np.testing.assert_array_equal(g.strands[1][:, 1], [1.0, 1.5, 2.0])
    np.testing.assert_allclose(g.thickness, [1.0, 1.0])  # per-vertex means 2 and 2, times 0.5
    np.testing.assert_array_equal(g.colors, [[1, 0, 0], [1, 0, 0]])
    assert strands_info(p)["has_thickness"] is True


def test_ascii_ply_with_list_property_uses_plyfile(tmp_path):
    p = tmp_path / "l.ply"
    p.write_text("ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
                 "element strand 2\nproperty uchar nsegs\nelement face 1\nproperty list uchar int vertex_indices\n"
                 "end_header\n0 0 0\n0 1 0\n1 0 0\n1 1 0\n1\n1\n3 0 1 2\n")
    g = read_strands(p)
    np.testing.assert_array_equal(g.vertex_counts, [2, 2])
    p.write_text(p.read_text().replace("3 0 1 2\n", "3 0 1\n"))
    _expect_error(p)


def test_ascii_ply_broken_rows(tmp_path):
    base = _ply(4, [1, 1]).decode()
    p = tmp_path / "b.ply"
    p.write_text(base + "7 7 7\n")
    _expect_error(p, "after the last PLY element")
    p.write_text(base.replace("0.5 0.5 0.5\n", "0.5 0.5\n", 1))
    _expect_error(p)
    p.write_text(base.replace("0.5 0.5 0.5\n", "0.5 zz 0.5\n", 1))
    _expect_error(p)
    p.write_text(base.replace("\n1\n1\n", "\n1\n70000\n"))
    _expect_error(p, "nsegs")


def test_error_type():
    e = StrandFormatError("/x/y.hair", "bad")
    assert isinstance(e, ValueError) and str(e) == "/x/y.hair: bad" and e.problem == "bad"
    import pickle

    assert str(pickle.loads(pickle.dumps(e))) == str(e)
    assert str(StrandFormatError("just a message")) == "just a message"


# ------------------------------------------------------------------------------------------- USD in
def _usda(body: str, header: str = 'metersPerUnit = 0.01\n    upAxis = "Z"') -> str:
    return f"""#usda 1.0
(
    {header}
)

def Xform "hair"
{{
    def BasisCurves "curves"
    {{
{body}
    }}
}}
"""


def test_usd_curves_with_per_point_attributes_and_the_stage_metadata(tmp_path):
    p = tmp_path / "cm.usda"
    p.write_text(_usda("""        uniform token type = "linear"
        int[] curveVertexCounts = [2, 3]
        point3f[] points = [(0, 0, 0), (0, 1, 0), (1, 0, 0), (1, 1, 0), (1, 2, 0)]
        float[] widths = [1, 3, 2, 2, 5] (
            interpolation = "vertex"
        )
        color3f[] primvars:displayColor = [(1, 0, 0)] (
            interpolation = "constant"
        )"""))
    g = read_strands(p)
    np.testing.assert_array_equal(g.vertex_counts, [2, 3])
    np.testing.assert_array_equal(g.strands[1], [[1, 0, 0], [1, 1, 0], [1, 2, 0]])
    np.testing.assert_allclose(g.thickness, [2, 3])  # per-point widths averaged per curve
    np.testing.assert_array_equal(g.colors, [[1, 0, 0], [1, 0, 0]])
    info = strands_info(p)
    assert info["format"] == "usd" and info["header"]["metersPerUnit"] == 0.01 and info["header"]["upAxis"] == "Z"
    # positions stay in the file's units: scale and up convert, as for every format
    m = read_strands(p, scale=0.01, up="+z")
    np.testing.assert_allclose(m.strands[1][-1], [0.01, 0.0, -0.02], atol=1e-7)


def test_usd_time_sampled_sequence_reads_its_first_frame(tmp_path):
    from dgh_avatar.adapters.usd import write_usd_curves

    seq = np.random.default_rng(3).normal(size=(4, 5, 6, 3)).astype(np.float32)
    for ext in (".usda", ".usdc"):
        g = read_strands(write_usd_curves(tmp_path / f"seq{ext}", seq, widths=1e-4, start_frame=10))
        np.testing.assert_array_equal(g.points, seq[0])
        np.testing.assert_allclose(g.thickness, 1e-4)
        assert strands_info(tmp_path / f"seq{ext}")["header"]["time_samples"] == 4


def test_usd_cubic_curves_warn_and_bad_usd_files_name_the_problem(tmp_path):
    p = tmp_path / "cubic.usda"
    p.write_text(_usda("""        uniform token type = "cubic"
        uniform token basis = "bspline"
        int[] curveVertexCounts = [4]
        point3f[] points = [(0, 0, 0), (0, 1, 0), (0, 2, 0), (0, 3, 0)]"""))
    with pytest.warns(UserWarning, match="cubic bspline curves; their control points"):
        assert read_strands(p).vertex_counts.tolist() == [4]
    bad = tmp_path / "counts.usda"
    bad.write_text(_usda("""        int[] curveVertexCounts = [2, 3]
        point3f[] points = [(0, 0, 0), (0, 1, 0), (1, 0, 0)]"""))
    _expect_error(bad, "sum to 5 points, 'points' has 3")
    widths = tmp_path / "widths.usda"
    widths.write_text(_usda("""        uniform token type = "linear"
        int[] curveVertexCounts = [2, 2]
        point3f[] points = [(0, 0, 0), (0, 1, 0), (1, 0, 0), (1, 1, 0)]
        float[] widths = [1, 2, 3] (
            interpolation = "vertex"
        )"""))
    _expect_error(widths, "3 widths values with 'vertex' interpolation for 2 curves of 4 points")
    mesh = tmp_path / "mesh.usda"
    mesh.write_text('#usda 1.0\ndef Mesh "m"\n{\n}\n')
    _expect_error(mesh, "no BasisCurves prim")
    junk = tmp_path / "junk.usda"
    junk.write_text("#usda 1.0\n(((( not usd\n")
    _expect_error(junk, "not a readable USD file")
    empty = tmp_path / "nocurves.usda"
    empty.write_text(_usda("""        int[] curveVertexCounts = []
        point3f[] points = []"""))
    _expect_error(empty, "0 curves")


def test_read_strands_with_info_is_read_strands_and_strands_info(tmp_path):
    from dgh_avatar.adapters.strands import read_strands_with_info

    p = write_strands(tmp_path / "g.hair", _groom())
    g, info = read_strands_with_info(p, scale=0.001, up="+z")
    ref = read_strands(p, scale=0.001, up="+z")
    np.testing.assert_array_equal(g.vertex_counts, ref.vertex_counts)
    for a, b in zip(g.strands, ref.strands):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(g.thickness, ref.thickness)
    assert info == strands_info(p)  # in the file's units, whatever scale the groom was read at
