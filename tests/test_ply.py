"""3DGS PLY adapter: Inria layout read/write, compressed (SuperSplat) read, info, and bad input."""
from __future__ import annotations

import json
import math
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from plyfile import PlyData, PlyElement

from dgh_avatar.adapters.ply import PlyError, ply_info, read_compressed_ply, read_ply, write_ply
from dgh_avatar.gaussians import GaussianCloud

C0 = 0.28209479177387814
DATA = Path(__file__).parents[1].parent / "shared" / "data"
DONUT = DATA / "gs_sh0_mipsplatting_donut_45624_nonormals.ply"


# ====================================================================== helpers
def random_cloud(n=40, degree=3, normals=False, extras=True, seed=0) -> GaussianCloud:
    g = torch.Generator().manual_seed(seed)
    k = (degree + 1) ** 2
    means = torch.randn(n, 3, generator=g)
    # values whose bits are easy to lose: -0.0, a denormal, the extremes of float32
    means[0] = torch.tensor([-0.0, 1e-45, 3.4028235e38])
    means[1] = torch.tensor([-3.4028235e38, 1.1754944e-38, 0.1])
    ex = {}
    if extras:
        ex = {"layer": (np.arange(n) % 3).astype(np.int32), "filter_3D": np.linspace(0, 1, n, dtype=np.float32),
              "flag": (np.arange(n) % 2).astype(np.uint8), "id16": np.arange(n, dtype=np.int16) - 7,
              "w64": np.linspace(-1, 1, n, dtype=np.float64) / 3}
    return GaussianCloud(means, torch.randn(n, 4, generator=g) * 2, torch.randn(n, 3, generator=g) - 3,
                         torch.randn(n, generator=g), torch.randn(n, k, 3, generator=g) * 0.3, ex,
                         torch.randn(n, 3, generator=g) if normals else None)


def bits(t) -> np.ndarray:
    a = t.numpy() if isinstance(t, torch.Tensor) else np.asarray(t)
    return np.ascontiguousarray(a, dtype=np.float32).view(np.uint32)


def assert_bit_equal(a: GaussianCloud, b: GaussianCloud, normals: bool = True):
    for f in ("means", "quats", "log_scales", "logit_opacities", "sh"):
        assert np.array_equal(bits(getattr(a, f)), bits(getattr(b, f))), f
    if normals:
        assert (a.normals is None) == (b.normals is None)
        if a.normals is not None:
            assert np.array_equal(bits(a.normals), bits(b.normals))
    assert list(a.extras) == list(b.extras)
    for k in a.extras:
        assert np.array_equal(a.extras[k], b.extras[k]), k
        assert a.extras[k].dtype == b.extras[k].dtype, k


def inria_names(degree: int, normals: bool) -> list[str]:
    k = (degree + 1) ** 2
    return (["x", "y", "z"] + (["nx", "ny", "nz"] if normals else []) + ["f_dc_0", "f_dc_1", "f_dc_2"]
            + [f"f_rest_{i}" for i in range(3 * (k - 1))]
            + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"])


def cloud_columns(c: GaussianCloud) -> dict[str, np.ndarray]:
    """The Inria column of every property, computed independently of the adapter (channel-major f_rest)."""
    k = c.sh.shape[1]
    sh = c.sh.numpy()
    cols = {"x": c.means[:, 0], "y": c.means[:, 1], "z": c.means[:, 2], "opacity": c.logit_opacities}
    cols = {kk: v.numpy() for kk, v in cols.items()}
    if c.normals is not None:
        for i, nm in enumerate(("nx", "ny", "nz")):
            cols[nm] = c.normals[:, i].numpy()
    for ch in range(3):
        cols[f"f_dc_{ch}"] = sh[:, 0, ch]
        for j in range(k - 1):
            cols[f"f_rest_{ch * (k - 1) + j}"] = sh[:, 1 + j, ch]
    for i in range(3):
        cols[f"scale_{i}"] = c.log_scales[:, i].numpy()
    for i in range(4):
        cols[f"rot_{i}"] = c.quats[:, i].numpy()
    cols.update(c.extras)
    return cols


_PLY_NAME = {"f4": "float", "f8": "double", "i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort",
             "i4": "int", "u4": "uint"}


def hand_ply(path: Path, props: list[tuple[str, str]], cols: dict, n: int, fmt: str = "binary_little_endian",
             before: bytes = b"", header_extra: str = "", body_cut: int | None = None) -> Path:
    """A PLY written by hand: ``props`` = [(name, numpy code)], one ``vertex`` element.

    ``header_extra`` goes after the format line (e.g. a preceding element); ``before`` is its data.
    """
    lines = ["ply", f"format {fmt} 1.0"] + ([header_extra] if header_extra else []) + [f"element vertex {n}"]
    lines += [f"property {_PLY_NAME[t]} {nm}" for nm, t in props] + ["end_header"]
    head = ("\n".join(lines) + "\n").encode()
    if fmt == "ascii":
        rows = []
        for i in range(n):
            vals = []
            for nm, t in props:
                v = cols[nm][i]
                vals.append(repr(float(np.float32(v))) if t == "f4" else repr(float(v)) if t == "f8" else str(int(v)))
            rows.append(" ".join(vals))
        body = ("\n".join(rows) + "\n").encode()
    else:
        order = "<" if fmt == "binary_little_endian" else ">"
        arr = np.empty(n, [(nm, order + t) for nm, t in props])
        for nm, _ in props:
            arr[nm] = cols[nm]
        body = arr.tobytes()
    if body_cut is not None:
        body = body[:body_cut]
    path.write_bytes(head + before + body)
    return path


def inria_file(path: Path, c: GaussianCloud, fmt="binary_little_endian", order=None, **kw) -> Path:
    cols = cloud_columns(c)
    names = inria_names(c.sh_degree, c.normals is not None)
    props = [(nm, "f4") for nm in names] + [(nm, a.dtype.str[1:]) for nm, a in c.extras.items()]
    if order is not None:
        props = [props[i] for i in order]
    return hand_ply(path, props, cols, len(c), fmt, **kw)


# ====================================================================== round trips
@pytest.mark.parametrize("degree", [0, 1, 2, 3])
@pytest.mark.parametrize("normals", [False, True])
def test_round_trip_bit_identical(tmp_path, degree, normals):
    c = random_cloud(degree=degree, normals=normals)
    p = tmp_path / "a.ply"
    write_ply(p, c)
    back = read_ply(p)
    assert back.sh_degree == degree and len(back) == len(c)
    assert_bit_equal(c, back, normals=normals)
    if not normals:  # the Inria layout always has normals: zeros when the cloud had none
        assert back.normals is not None and torch.all(back.normals == 0)
    # writing what was read gives the same bytes
    p2 = tmp_path / "b.ply"
    write_ply(p2, back)
    assert p.read_bytes() == p2.read_bytes()


@pytest.mark.parametrize("degree", [0, 3])
def test_ascii_write_round_trip_bit_identical(tmp_path, degree):
    c = random_cloud(degree=degree, normals=True)
    p = tmp_path / "a.ply"
    write_ply(p, c, binary=False)
    assert b"format ascii 1.0" in p.read_bytes()[:100]
    assert_bit_equal(c, read_ply(p))


def test_written_header_is_exactly_inria(tmp_path):
    c = random_cloud(degree=1, extras=False)
    c.extras = {"layer": np.zeros(len(c), np.int32), "filter_3D": np.zeros(len(c), np.float32)}
    p = tmp_path / "a.ply"
    write_ply(p, c)
    head = p.read_bytes().split(b"end_header\n")[0].decode().splitlines()
    expect = ["ply", "format binary_little_endian 1.0", f"element vertex {len(c)}"]
    expect += [f"property float {nm}" for nm in inria_names(1, True)]
    expect += ["property int layer", "property float filter_3D"]
    assert head == expect
    size = len(p.read_bytes()) - len("\n".join(head)) - len("\nend_header\n")
    assert size == len(c) * (4 * 62 - 4 * (45 - 9) + 8)


def test_write_is_read_identically_by_plyfile(tmp_path):
    c = random_cloud(degree=3, normals=True)
    p = tmp_path / "a.ply"
    write_ply(p, c)
    ply = PlyData.read(str(p))
    assert ply.byte_order == "<" and [e.name for e in ply.elements] == ["vertex"]
    v = ply["vertex"].data
    cols = cloud_columns(c)
    assert list(v.dtype.names) == inria_names(3, True) + list(c.extras)
    for nm in v.dtype.names:
        ref = cols[nm]
        assert v[nm].dtype.kind == ref.dtype.kind and v[nm].dtype.itemsize == ref.dtype.itemsize, nm
        if ref.dtype.kind == "f":
            assert np.array_equal(v[nm].view(f"u{ref.dtype.itemsize}"), np.asarray(ref).view(f"u{ref.dtype.itemsize}")), nm
        else:
            assert np.array_equal(v[nm], ref), nm


def test_reads_file_written_by_plyfile(tmp_path):
    c = random_cloud(degree=2, normals=False, extras=False)
    cols = cloud_columns(c)
    names = inria_names(2, False)
    arr = np.empty(len(c), [(nm, "<f4") for nm in names] + [("layer", "<u2")])
    for nm in names:
        arr[nm] = cols[nm]
    arr["layer"] = np.arange(len(c)) * 100
    p = tmp_path / "pf.ply"
    PlyData([PlyElement.describe(arr, "vertex")]).write(str(p))
    back = read_ply(p)
    assert back.normals is None and list(back.extras) == ["layer"] and back.extras["layer"].dtype == np.uint16
    c.extras = {"layer": arr["layer"].copy()}
    assert_bit_equal(c, back)


def test_extra_dtype_mapping(tmp_path):
    c = random_cloud(n=6, degree=0, extras=False)
    c.extras = {"b": np.array([True, False] * 3), "i64": np.arange(6, dtype=np.int64) - 3,
                "u64": np.arange(6, dtype=np.uint64), "h": np.ones(6, np.float16) / 3}
    p = tmp_path / "a.ply"
    write_ply(p, c)
    back = read_ply(p)
    assert back.extras["b"].dtype == np.uint8 and back.extras["b"].tolist() == [1, 0] * 3
    assert back.extras["i64"].dtype == np.int32 and back.extras["i64"].tolist() == list(range(-3, 3))
    assert back.extras["u64"].dtype == np.uint32
    assert back.extras["h"].dtype == np.float32 and back.extras["h"][0] == np.float32(np.float16(1 / 3))


def test_write_errors_and_atomicity(tmp_path):
    p = tmp_path / "a.ply"
    good = random_cloud(n=5, degree=0, extras=False)
    write_ply(p, good)
    before = p.read_bytes()
    for extras, word in [({"big": np.array([0, 0, 0, 0, 2**40], np.int64)}, "range"),
                         ({"rot_4": np.zeros(5, np.float32)}, "clashes"),
                         ({"x": np.zeros(5, np.float32)}, "clashes"),
                         ({"has space": np.zeros(5, np.float32)}, "name"),
                         ({"s": np.array(["a"] * 5)}, "dtype"),
                         ({"c": np.zeros(5, np.complex64)}, "dtype")]:
        bad = GaussianCloud(good.means, good.quats, good.log_scales, good.logit_opacities, good.sh, extras)
        with pytest.raises(PlyError, match=word) as e:
            write_ply(p, bad)
        assert str(p) in str(e.value)
    assert p.read_bytes() == before  # the old file is intact
    assert sorted(x.name for x in tmp_path.iterdir()) == ["a.ply"]  # no temporaries left behind


def test_empty_cloud_round_trip(tmp_path):
    p = tmp_path / "e.ply"
    write_ply(p, GaussianCloud.empty(2))
    back = read_ply(p)
    assert len(back) == 0 and back.sh_degree == 2


# ====================================================================== reading other layouts
def test_property_order_independence(tmp_path):
    c = random_cloud(n=30, degree=3, normals=True)
    props = inria_names(3, True) + list(c.extras)
    rng = np.random.default_rng(1)
    order = rng.permutation(len(props))
    back = read_ply(inria_file(tmp_path / "shuffled.ply", c, order=order))
    # extras come back in file order
    file_order = [props[i] for i in order]
    expect_extras = [nm for nm in file_order if nm in c.extras]
    assert list(back.extras) == expect_extras
    c.extras = {k: c.extras[k] for k in expect_extras}
    assert_bit_equal(c, back)


@pytest.mark.parametrize("fmt", ["binary_big_endian", "ascii"])
def test_big_endian_and_ascii_files(tmp_path, fmt):
    c = random_cloud(n=25, degree=2, normals=False)
    ref = read_ply(inria_file(tmp_path / "le.ply", c))
    back = read_ply(inria_file(tmp_path / f"{fmt}.ply", c, fmt=fmt))
    assert back.normals is None
    assert_bit_equal(ref, back)
    assert_bit_equal(c, back)
    info = ply_info(tmp_path / f"{fmt}.ply")
    assert info["format"] == fmt and info["count"] == 25


@pytest.mark.parametrize("fmt", ["binary_little_endian", "binary_big_endian", "ascii"])
def test_elements_before_and_after_vertex_are_skipped(tmp_path, fmt):
    c = random_cloud(n=8, degree=1, extras=False)
    # a scalar element before the vertex data and a list element after it
    if fmt == "ascii":
        before = b"1 2\n3 4\n"
    else:
        o = "<" if fmt == "binary_little_endian" else ">"
        before = np.array([(1, 2.0), (3, 4.0)], [("a", o + "i2"), ("b", o + "f8")]).tobytes()
    p = inria_file(tmp_path / "x.ply", c, fmt=fmt, before=before,
                   header_extra="element meta 2\nproperty short a\nproperty double b")
    raw = p.read_bytes()
    raw = raw.replace(b"end_header\n", b"element face 1\nproperty list uchar int vertex_indices\nend_header\n")
    raw += b"3 0 1 2\n" if fmt == "ascii" else b"\x03" + b"\x00" * 12
    p.write_bytes(raw)
    assert_bit_equal(c, read_ply(p))


def test_double_properties_are_converted_to_float32(tmp_path):
    c = random_cloud(n=10, degree=1, extras=False)
    cols = {k: v.astype(np.float64) + 1e-9 for k, v in cloud_columns(c).items()}
    names = inria_names(1, False)
    back = read_ply(hand_ply(tmp_path / "d.ply", [(nm, "f8") for nm in names], cols, 10))
    assert back.means.dtype == torch.float32
    np.testing.assert_array_equal(back.means[:, 0].numpy(), cols["x"].astype(np.float32))
    np.testing.assert_array_equal(back.sh[:, 1, 0].numpy(), cols["f_rest_0"].astype(np.float32))


def test_sh_channel_major_mapping(tmp_path):
    # f_rest_i = i: channel c coefficient j+1 must hold c*(K-1)+j
    n, k = 2, 16
    cols = {nm: np.zeros(n, np.float32) for nm in inria_names(3, False)}
    for i in range(45):
        cols[f"f_rest_{i}"][:] = i
    cols["f_dc_1"][:] = -1
    back = read_ply(hand_ply(tmp_path / "m.ply", [(nm, "f4") for nm in inria_names(3, False)], cols, n))
    sh = back.sh[0].numpy()
    assert sh[0].tolist() == [0, -1, 0]
    for c in range(3):
        for j in range(k - 1):
            assert sh[1 + j, c] == c * 15 + j


@pytest.mark.skipif(not DONUT.exists(), reason=f"real-file test data not found at {DONUT} (../shared/data is absent)")
def test_real_mipsplatting_file_matches_plyfile():
    c = read_ply(DONUT)
    assert len(c) == 45624 and c.sh_degree == 0 and c.normals is None and c.extras == {}
    v = PlyData.read(str(DONUT))["vertex"].data
    assert len(v.dtype.names) == 14
    ref = {nm: np.asarray(v[nm]) for nm in v.dtype.names}
    ours = cloud_columns(c)
    assert set(ours) == set(ref)
    for nm, col in ref.items():
        assert np.array_equal(bits(ours[nm]), bits(col)), nm
    norms = c.quats.norm(dim=1)
    assert norms.min() < 0.7 and norms.max() > 2.5  # kept as stored, not normalised
    info = ply_info(DONUT)
    json.dumps(info)
    assert info["count"] == 45624 and info["sh_degree"] == 0 and not info["compressed"]
    assert info["nonfinite_rows"] == 0 and info["extras"] == []
    lo, hi = np.array(info["bounds"]["min"]), np.array(info["bounds"]["max"])
    assert np.all(hi - lo < 0.3) and np.all(hi - lo > 0.05)


# ====================================================================== NaN / Inf
def test_nonfinite_rows_raise_or_drop(tmp_path):
    c = random_cloud(n=20, degree=1, normals=True)
    c.means[3, 1] = float("nan")
    c.sh[7, 2, 0] = float("inf")
    c.logit_opacities[15] = float("-inf")
    c.normals[0, 0] = float("nan")  # normals are not checked
    p = tmp_path / "nan.ply"
    write_ply(p, c)
    with pytest.raises(PlyError) as e:
        read_ply(p)
    msg = str(e.value)
    assert str(p) in msg and "3 of 20" in msg and "3, 7, 15" in msg
    with pytest.warns(RuntimeWarning, match="dropped 3"):
        d = read_ply(p, drop_nonfinite=True)
    assert len(d) == 17 and torch.isfinite(d.means).all()
    keep = [i for i in range(20) if i not in (3, 7, 15)]
    assert_bit_equal(c.select(np.array(keep)), d)
    info = ply_info(p)
    assert info["nonfinite_rows"] == 3 and info["nonfinite_examples"] == [3, 7, 15]
    json.dumps(info)


def test_finite_overflowing_rows_are_not_flagged(tmp_path):
    c = random_cloud(n=4, degree=0, extras=False)
    c.sh[:, 0] = 3.0e38  # the row sum overflows, but every value is finite
    p = tmp_path / "big.ply"
    write_ply(p, c)
    assert len(read_ply(p)) == 4


# ====================================================================== bad input
def _inria_header(n: int, extra_props: str = "", fmt: str = "binary_little_endian", drop=()) -> str:
    props = "".join(f"property float {nm}\n" for nm in inria_names(0, False) if nm not in drop)
    return f"ply\nformat {fmt} 1.0\nelement vertex {n}\n{props}{extra_props}end_header\n"


ROW = 14 * 4


def _bad_cases():
    h = _inria_header
    return {
        "magic": (b"PLX\nformat binary_little_endian 1.0\n", "not a PLY"),
        "empty": (b"", "not a PLY"),
        "binary_garbage": (bytes(range(256)) * 4, "not a PLY"),
        "no_end_header": (b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\n", "end_header"),
        "header_too_large": (b"ply\nformat binary_little_endian 1.0\n" + (b"comment " + b"a" * 1000 + b"\n") * 70
                             + b"end_header\n", "64 KiB"),
        "garbage_line": (b"ply\nformat binary_little_endian 1.0\nhello there\nend_header\n", "unexpected"),
        "bad_format": (b"ply\nformat binary_middle_endian 1.0\nend_header\n", "format"),
        "no_format": (b"ply\nelement vertex 0\nend_header\n", "format"),
        "bad_type": (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float128 x\nend_header\n", "unknown PLY type"),
        "bad_count": (b"ply\nformat ascii 1.0\nelement vertex lots\nend_header\n", "not an integer"),
        "negative_count": (b"ply\nformat ascii 1.0\nelement vertex -3\nend_header\n", "negative"),
        "property_first": (b"ply\nformat ascii 1.0\nproperty float x\nend_header\n", "before any element"),
        "non_ascii": ("ply\nformat ascii 1.0\ncomment caf\u00e9\nend_header\n".encode("utf-8"), "non-ASCII"),
        "no_vertex": (b"ply\nformat binary_little_endian 1.0\nelement face 0\nproperty float x\nend_header\n",
                      "no 'vertex' element"),
        "huge_count": (h(999999999999).encode() + b"\0" * ROW * 3, "999999999999"),
        "truncated": (h(10).encode() + b"\0" * (ROW * 9 + 20), "truncated"),
        "list_property": (h(1, "property list uchar int idx\n").encode() + b"\0" * ROW + b"\0", "list"),
        "missing": (h(1, drop=("rot_3", "scale_1")).encode() + b"\0" * ROW, "scale_1, rot_3"),
        "wrong_type": (h(1, drop=("x",)).replace("property float y", "property int x\nproperty float y").encode()
                       + b"\0" * ROW, "x (int)"),
        "f_rest_count": (h(1, "".join(f"property float f_rest_{i}\n" for i in range(10))).encode()
                         + b"\0" * (ROW + 40), "10 f_rest"),
        "f_rest_gap": (h(1, "".join(f"property float f_rest_{i}\n" for i in range(10) if i != 4)).encode()
                       + b"\0" * (ROW + 36), "f_rest_4"),
        "partial_normals": (h(1, "property float nx\n").encode() + b"\0" * (ROW + 4), "normal"),
        "ascii_truncated": (h(3, fmt="ascii").encode() + b" ".join([b"0.5"] * 30), "truncated"),
        "ascii_huge_count": (h(10**12, fmt="ascii").encode() + b"1 " * 50, "corrupt count"),
        "ascii_bad_value": (h(1, fmt="ascii").encode() + b" ".join([b"0.5"] * 13 + [b"zebra"]) + b"\n", "parse"),
    }


@pytest.mark.parametrize("case", list(_bad_cases()))
def test_bad_input_raises_plyerror_naming_the_file(tmp_path, case):
    data, word = _bad_cases()[case]
    p = tmp_path / f"{case}.ply"
    p.write_bytes(data)
    t = time.perf_counter()
    with pytest.raises(PlyError) as e:
        read_ply(p)
    assert time.perf_counter() - t < 2.0  # no hang, no giant allocation
    assert str(p) in str(e.value)
    assert word in str(e.value), str(e.value)
    with pytest.raises(PlyError):
        ply_info(p)


def test_missing_file_and_directory(tmp_path):
    for p in (tmp_path / "nope.ply", tmp_path):
        with pytest.raises(PlyError) as e:
            read_ply(p)
        assert str(p) in str(e.value)


def test_plyerror_is_valueerror():
    assert issubclass(PlyError, ValueError)


# ====================================================================== compressed PLY
def _pack_unorm(t: np.ndarray, bits: int) -> np.ndarray:
    m = (1 << bits) - 1
    return np.clip(np.floor(np.asarray(t, np.float64) * m + 0.5), 0, m).astype(np.uint32)


def _normalize(v, lo, hi):
    span = hi - lo
    return np.where(span < 1e-5, 0.0, (v - lo) / np.where(span < 1e-5, 1.0, span)).clip(0, 1)


def pack_compressed(path: Path, means, log_scales, quats, opac, f_dc, f_rest=None, chunk_colors=True,
                    extra_vertex=None) -> Path:
    """A SuperSplat compressed PLY, packed by hand (256 splats per chunk)."""
    n = len(means)
    nch = -(-n // 256)
    color = f_dc * C0 + 0.5
    chunks, pos, scl, rot, col = [], np.zeros(n, np.uint32), np.zeros(n, np.uint32), np.zeros(n, np.uint32), np.zeros(n, np.uint32)
    for c in range(nch):
        s = slice(c * 256, min(n, (c + 1) * 256))
        pmin, pmax = means[s].min(0), means[s].max(0)
        smin, smax = log_scales[s].min(0), log_scales[s].max(0)
        cmin, cmax = color[s].min(0), color[s].max(0)
        row = list(pmin) + list(pmax) + list(smin) + list(smax) + (list(cmin) + list(cmax) if chunk_colors else [])
        chunks.append(row)
        tp = _normalize(means[s], pmin, pmax)
        pos[s] = (_pack_unorm(tp[:, 0], 11) << 21) | (_pack_unorm(tp[:, 1], 10) << 11) | _pack_unorm(tp[:, 2], 11)
        ts = _normalize(log_scales[s], smin, smax)
        scl[s] = (_pack_unorm(ts[:, 0], 11) << 21) | (_pack_unorm(ts[:, 1], 10) << 11) | _pack_unorm(ts[:, 2], 11)
        tc = _normalize(color[s], cmin, cmax) if chunk_colors else np.clip(color[s], 0, 1)
        alpha = 1 / (1 + np.exp(-opac[s]))
        col[s] = (_pack_unorm(tc[:, 0], 8) << 24) | (_pack_unorm(tc[:, 1], 8) << 16) | (_pack_unorm(tc[:, 2], 8) << 8) \
            | _pack_unorm(alpha, 8)
    for i in range(n):
        q = quats[i] / np.linalg.norm(quats[i])
        big = int(np.argmax(np.abs(q)))
        if q[big] < 0:
            q = -q
        word = big
        for j in range(4):
            if j != big:
                word = (word << 10) | int(_pack_unorm(q[j] * math.sqrt(2) / 2 + 0.5, 10))
        rot[i] = word
    cnames = ["min_x", "min_y", "min_z", "max_x", "max_y", "max_z", "min_scale_x", "min_scale_y", "min_scale_z",
              "max_scale_x", "max_scale_y", "max_scale_z"]
    if chunk_colors:
        cnames += ["min_r", "min_g", "min_b", "max_r", "max_g", "max_b"]
    extra_vertex = extra_vertex or {}
    head = ["ply", "format binary_little_endian 1.0", "comment hand-packed", f"element chunk {nch}"]
    head += [f"property float {c}" for c in cnames]
    head += [f"element vertex {n}"] + [f"property uint {c}" for c in ("packed_position", "packed_rotation",
                                                                       "packed_scale", "packed_color")]
    head += [f"property {_PLY_NAME[a.dtype.str[1:]]} {k}" for k, a in extra_vertex.items()]
    if f_rest is not None:
        head += [f"element sh {n}"] + [f"property uchar f_rest_{i}" for i in range(f_rest.shape[1])]
    head += ["end_header"]
    vx = np.empty(n, [("p", "<u4"), ("r", "<u4"), ("s", "<u4"), ("c", "<u4")]
                  + [(k, "<" + a.dtype.str[1:]) for k, a in extra_vertex.items()])
    vx["p"], vx["r"], vx["s"], vx["c"] = pos, rot, scl, col
    for k, a in extra_vertex.items():
        vx[k] = a
    body = np.array(chunks, "<f4").tobytes() + vx.tobytes()
    if f_rest is not None:
        body += np.clip(np.trunc((f_rest / 8 + 0.5) * 256), 0, 255).astype(np.uint8).tobytes()
    path.write_bytes(("\n".join(head) + "\n").encode() + body)
    return path


@pytest.mark.parametrize("chunk_colors", [True, False])
@pytest.mark.parametrize("degree", [0, 1, 3])
def test_compressed_dequantisation(tmp_path, chunk_colors, degree):
    rng = np.random.default_rng(degree)
    n = 300  # two chunks, the last one partial
    means = rng.normal(size=(n, 3)) * [1.0, 2.0, 0.5]
    log_scales = rng.uniform(-6, -2, size=(n, 3))
    quats = rng.normal(size=(n, 4))
    opac = rng.uniform(-4, 4, size=n)
    f_dc = rng.uniform(-1.5, 1.5, size=(n, 3))  # colour inside [0, 1]
    k = (degree + 1) ** 2
    f_rest = rng.uniform(-3.9, 3.9, size=(n, 3 * (k - 1))) if degree else None
    layer = (np.arange(n) % 4).astype(np.uint8)
    p = pack_compressed(tmp_path / "c.ply", means, log_scales, quats, opac, f_dc, f_rest, chunk_colors,
                        {"layer": layer})
    for c in (read_compressed_ply(p), read_ply(p)):
        assert len(c) == n and c.sh_degree == degree and c.normals is None
        assert list(c.extras) == ["layer"] and np.array_equal(c.extras["layer"], layer)
        for ch in range(2):
            s = slice(ch * 256, min(n, (ch + 1) * 256))
            span = means[s].max(0) - means[s].min(0)
            tol = span / (2 * np.array([2047, 1023, 2047])) * 1.001 + 1e-6
            assert np.all(np.abs(c.means[s].numpy() - means[s]) <= tol)
            sspan = log_scales[s].max(0) - log_scales[s].min(0)
            stol = sspan / (2 * np.array([2047, 1023, 2047])) * 1.001 + 1e-6
            assert np.all(np.abs(c.log_scales[s].numpy() - log_scales[s]) <= stol)
            color = f_dc[s] * C0 + 0.5
            ctol = ((color.max(0) - color.min(0)) if chunk_colors else 1.0) / 510 * 1.001 + 1e-6
            got_color = c.sh[s, 0].numpy() * C0 + 0.5
            assert np.all(np.abs(got_color - color) <= ctol)
        alpha = 1 / (1 + np.exp(-opac))
        assert np.all(np.abs(c.opacities().numpy() - alpha) <= 0.5 / 255 + 1e-6)
        q = quats / np.linalg.norm(quats, axis=1, keepdims=True)
        got = c.quats.numpy()
        assert np.allclose(np.linalg.norm(got, axis=1), 1, atol=1e-5)
        dots = np.abs((got * q).sum(1))
        assert np.all(dots > 1 - 2e-5)  # same rotation, up to the sign of q
        sign = np.sign((got * q).sum(1))[:, None]
        assert np.all(np.abs(got * sign - q) < 2e-3)
        if degree:
            rest = np.concatenate([c.sh[:, 1:, ch].numpy() for ch in range(3)], 1)  # back to channel-major
            assert np.all(np.abs(rest - f_rest) <= 4 / 256 + 1e-6)
    info = ply_info(p)
    assert info["compressed"] and info["count"] == n and info["sh_degree"] == degree
    json.dumps(info)


def test_compressed_quaternion_order_is_wxyz(tmp_path):
    # one splat per quaternion axis: the largest component lands in the matching slot
    quats = np.eye(4) * 0.9 + 0.1
    n = 4
    p = pack_compressed(tmp_path / "q.ply", np.zeros((n, 3)), np.zeros((n, 3)) - 3, quats, np.zeros(n),
                        np.zeros((n, 3)))
    got = read_compressed_ply(p).quats.numpy()
    assert np.argmax(got, 1).tolist() == [0, 1, 2, 3]
    np.testing.assert_allclose(got, quats / np.linalg.norm(quats, axis=1, keepdims=True), atol=2e-3)


def test_compressed_extreme_alpha_is_finite(tmp_path):
    n = 3
    p = pack_compressed(tmp_path / "a.ply", np.zeros((n, 3)), np.zeros((n, 3)), np.tile([1.0, 0, 0, 0], (n, 1)),
                        np.array([-50.0, 0.0, 50.0]), np.zeros((n, 3)))
    c = read_compressed_ply(p)
    assert torch.isfinite(c.logit_opacities).all()
    assert c.opacities()[0] < 0.003 and c.opacities()[2] > 0.997


def test_compressed_bad_chunk_count(tmp_path):
    n = 10
    p = pack_compressed(tmp_path / "bad.ply", np.zeros((n, 3)), np.zeros((n, 3)), np.tile([1.0, 0, 0, 0], (n, 1)),
                        np.zeros(n), np.zeros((n, 3)))
    raw = p.read_bytes().replace(b"element chunk 1", b"element chunk 2")
    p.write_bytes(raw)
    with pytest.raises(PlyError, match="chunks") as e:
        read_ply(p)
    assert str(p) in str(e.value)


def test_no_unbounded_warnings_on_good_reads(tmp_path):
    p = tmp_path / "a.ply"
    write_ply(p, random_cloud(degree=3))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        read_ply(p)
        ply_info(p)


# ====================================================================== misc
def test_crlf_header(tmp_path):
    c = random_cloud(n=5, degree=0, extras=False)
    p = inria_file(tmp_path / "crlf.ply", c)
    head, body = p.read_bytes().split(b"end_header\n", 1)
    p.write_bytes(head.replace(b"\n", b"\r\n") + b"end_header\r\n" + body)
    assert_bit_equal(c, read_ply(p))


def test_ply_info_keys(tmp_path):
    c = random_cloud(n=12, degree=2)
    p = tmp_path / "i.ply"
    write_ply(p, c)
    info = ply_info(p)
    assert set(info) == {"path", "format", "count", "sh_degree", "compressed", "properties", "bounds",
                         "nonfinite_rows", "nonfinite_examples", "extras"}
    assert info["path"] == str(p) and info["format"] == "binary_little_endian" and info["count"] == 12
    assert info["sh_degree"] == 2 and info["compressed"] is False
    assert info["properties"] == inria_names(2, True) + list(c.extras) and info["extras"] == list(c.extras)
    lo, hi = c.bounds()
    assert info["bounds"] == {"min": [float(v) for v in lo], "max": [float(v) for v in hi]}
    assert json.loads(json.dumps(info)) == info


def test_large_read_is_vectorised(tmp_path):
    c = random_cloud(n=200_000, degree=3, extras=False)
    p = tmp_path / "big.ply"
    t = time.perf_counter()
    write_ply(p, c)
    back = read_ply(p)
    assert time.perf_counter() - t < 10.0  # ~0.2 s here; a per-row loop would take minutes
    assert torch.equal(back.sh, c.sh)
