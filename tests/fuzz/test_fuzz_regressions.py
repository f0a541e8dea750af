"""Regression cases of the bugs the reader fuzzing found, as small hand-made files (in-process, fast).

Each case raised something other than the reader's own error naming the file (or asked for terabytes)
before its fix.
"""
from __future__ import annotations

import io
import json
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from seeds import make_seeds  # noqa: E402

from dgh_avatar.adapters.strands import StrandFormatError, read_strands, write_strands  # noqa: E402
from dgh_avatar.adapters.usd import UsdCurvesError, read_strands_npz_sequence, read_usd_curves  # noqa: E402
from dgh_avatar.io_utils import read_npz  # noqa: E402
from dgh_avatar.motion import HeadMotion, MotionError, random_motion  # noqa: E402


def _npz_bytes(arrays: dict, raw: dict | None = None, compress=False) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED) as zf:
        for k, a in arrays.items():
            b = io.BytesIO()
            np.save(b, a, allow_pickle=True)
            zf.writestr(k + ".npy", b.getvalue())
        for k, b in (raw or {}).items():
            zf.writestr(k + ".npy", b)
    return buf.getvalue()


def _lying_header(a: np.ndarray, shape: str) -> bytes:
    """An .npy whose header declares ``shape`` for the data of ``a`` (a valid zip CRC around it)."""
    b = io.BytesIO()
    np.save(b, a)
    raw = b.getvalue()
    return raw.replace(f"'shape': {a.shape!r}".encode(), f"'shape': {shape}".encode().ljust(len(f"'shape': {a.shape!r}")))


def _raises(exc, path: Path, fn, *args):
    with pytest.raises(exc) as ei:
        fn(path, *args)
    assert str(path) in str(ei.value), str(ei.value)
    return ei.value


# ---------------------------------------------------------------------- npz (read_npz and its readers)
def test_npz_header_declaring_terabytes_is_refused_without_allocating(tmp_path):
    p = tmp_path / "g.npz"
    pts = np.zeros((4, 3), np.float32)
    p.write_bytes(_npz_bytes({"counts": np.array([2, 2])}, {"points": _lying_header(pts, "(1099511627776, 3)")}))
    e = _raises(StrandFormatError, p, read_strands)
    assert "declares shape [1099511627776, 3]" in str(e)
    m = tmp_path / "m.npz"
    m.write_bytes(_npz_bytes({}, {"rotvecs": _lying_header(np.zeros((2, 3)), "(4294967296, 3)")}))
    _raises(MotionError, m, HeadMotion.load)


def test_npz_damage_is_one_named_error(tmp_path):
    good = _npz_bytes({"rotvecs": np.zeros((3, 3)), "fps": np.float64(30)})
    cases = {
        "crc": good[:60] + bytes([good[60] ^ 0xFF]) + good[61:],  # BadZipFile (CRC) before
        "truncated": good[: len(good) // 2],  # BadZipFile
        "object": _npz_bytes({"rotvecs": np.array([{"a": 1}], dtype=object)}),  # ValueError (pickle)
        "header": _npz_bytes({}, {"rotvecs": b"\x93NUMPY\x01\x00\x10\x00{'descr': '<f8',\n"}),  # TokenError
    }
    for name, data in cases.items():
        p = tmp_path / f"{name}.npz"
        p.write_bytes(data)
        _raises(MotionError, p, HeadMotion.load)
        _raises(ValueError, p, read_npz)


def test_npz_compression_method_unknown(tmp_path):
    data = bytearray(_npz_bytes({"rotvecs": np.zeros((3, 3))}))
    i = data.find(b"PK\x03\x04")
    data[i + 8] = 99  # local header compression method: NotImplementedError in zipfile before
    j = data.find(b"PK\x01\x02")
    data[j + 10] = 99
    p = tmp_path / "m.npz"
    p.write_bytes(bytes(data))
    _raises(MotionError, p, HeadMotion.load)


def test_npz_with_an_unsupported_zip_version(tmp_path):
    """Found by the long run: zipfile.ZipFile() itself raised NotImplementedError('zip file version 10.9')."""
    data = bytearray(_npz_bytes({"points": np.zeros((4, 3), np.float32), "counts": np.array([2, 2])}))
    j = data.find(b"PK\x01\x02")
    data[j + 6] = 109  # central directory: version needed to extract = 10.9
    p = tmp_path / "g.npz"
    p.write_bytes(bytes(data))
    _raises(StrandFormatError, p, read_strands)
    _raises(MotionError, p, HeadMotion.load)


def test_read_npz_matches_np_load(tmp_path):
    arrays = {"a": np.arange(6.0).reshape(2, 3), "f": np.asfortranarray(np.arange(6).reshape(2, 3)),
              "s": np.float64(3.5), "e": np.zeros((0, 3), np.float32), "t": np.array("text")}
    for compress in (False, True):
        p = tmp_path / f"x{compress}.npz"
        (np.savez_compressed if compress else np.savez)(p, **arrays)
        got = read_npz(p)
        with np.load(p) as ref:
            assert sorted(got.files) == sorted(ref.files)
            for k in ref.files:
                assert got[k].dtype == ref[k].dtype and np.array_equal(got[k], ref[k])


def test_motion_fps_that_is_not_a_scalar(tmp_path):
    m = random_motion(3)
    p = tmp_path / "m.npz"
    np.savez(p, rotvecs=m.rotvecs, translations=m.translations, pivot=m.pivot, fps=np.array([30.0, 30.0]))
    _raises(MotionError, p, HeadMotion.load)  # TypeError before


def test_strand_sequence_malformed_values(tmp_path):
    pts = np.zeros((2, 3, 4, 3), np.float32)
    pts[..., 1] = np.arange(4)
    for name, extra in (("fps", {"fps": np.array([24.0, 24.0])}), ("colors", {"fps": 24.0, "colors": np.zeros(5)}),
                        ("times", {"fps": 24.0, "times": np.zeros(7)})):
        p = tmp_path / f"{name}.npz"
        np.savez(p, positions=pts, **extra)
        _raises(UsdCurvesError, p, read_strands_npz_sequence)


# ---------------------------------------------------------------------- strand PLY, USD
def test_ascii_strand_ply_with_a_property_declared_twice(tmp_path):
    seeds = make_seeds(tmp_path / "s", ["strands_ply_ascii"])
    p = seeds["strands_ply_ascii"][0]
    text = p.read_text().replace("property float z\n", "property float z\nproperty float z\n", 1)
    q = tmp_path / "dup.ply"
    q.write_text(text)
    e = _raises(StrandFormatError, q, read_strands)  # numpy's "field 'z' occurs more than once" before
    assert "declared twice" in str(e)


def test_usd_with_invalid_utf8_names_the_file(tmp_path):
    seeds = make_seeds(tmp_path / "s", ["strands_usda", "usd_curves"])
    for src, fn, exc in ((seeds["strands_usda"][0], read_strands, StrandFormatError),
                         (seeds["usd_curves"][0], read_usd_curves, UsdCurvesError)):
        data = src.read_bytes().replace(b"int[] curveVertexCounts", b"\xff\xfet[] curveVertexCounts", 1)
        p = tmp_path / f"bad_{src.name}"
        p.write_bytes(data)
        _raises(exc, p, fn)  # UnicodeDecodeError from str(Tf.ErrorException) / a raw ErrorException before


def test_usd_crate_with_a_huge_section_count_fails_fast(tmp_path):
    """Found by the long run (strands_usdc case 526): one bit of the SPECS count (16.7M specs in a 69-byte
    section) kept usd-core busy for 99 s; the section counts are now bounded by their sizes first."""
    import struct

    seeds = make_seeds(tmp_path / "s", ["strands_usdc"])
    data = bytearray(seeds["strands_usdc"][0].read_bytes())
    (toc,) = struct.unpack_from("<q", data, 16)
    (n,) = struct.unpack_from("<q", data, toc)
    specs = next(struct.unpack_from("<16sqq", data, toc + 8 + 32 * k) for k in range(n)
                 if struct.unpack_from("<16s", data, toc + 8 + 32 * k)[0].rstrip(b"\0") == b"SPECS")
    data[specs[1] + 3] ^= 1
    p = tmp_path / "huge.usdc"
    p.write_bytes(bytes(data))
    e = _raises(StrandFormatError, p, read_strands)
    assert "SPECS declares" in str(e)
    q = tmp_path / "huge_curves.usdc"
    q.write_bytes(bytes(data))
    _raises(UsdCurvesError, q, read_usd_curves)


def test_usd_curves_without_points(tmp_path):
    """Found by the long run (usd_curves case 4500): a renamed points attribute made the error message
    itself raise IndexError (a 0-d sample has no shape[0])."""
    seeds = make_seeds(tmp_path / "s", ["usd_curves"])
    p = tmp_path / "nopoints.usda"
    p.write_text(seeds["usd_curves"][0].read_text().replace("points.timeSamples", "pmints.timeSamples"))
    _raises(UsdCurvesError, p, read_usd_curves)


def test_usd_curves_with_nan_points(tmp_path):
    seeds = make_seeds(tmp_path / "s", ["usd_curves"])
    text = seeds["usd_curves"][0].read_text()
    i = text.index("points.timeSamples")
    j = text.index("(", text.index("[", i))
    p = tmp_path / "nan.usda"
    p.write_text(text[: j + 1] + "nan" + text[text.index(",", j):])
    _raises(UsdCurvesError, p, read_usd_curves)


# ---------------------------------------------------------------------- checkpoints
@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    return make_seeds(tmp_path_factory.mktemp("ck"), ["checkpoint_stage1", "checkpoint_appearance"])


def _edited(src: Path, dst: Path, edit) -> Path:
    ck = torch.load(src, weights_only=True)
    edit(ck)
    torch.save(ck, dst)
    return dst


def test_damaged_stage1_checkpoints_name_the_file(checkpoints, tmp_path):
    from dgh_avatar.models.checkpoint import CheckpointError, build_model, load_checkpoint

    src = checkpoints["checkpoint_stage1"][0]

    def nan_weight(ck):
        t = next(iter(ck["model"].values()))
        t.view(-1)[0] = float("nan")

    edits = {
        "mlp_text": lambda ck: ck["config"].__setitem__("mlp_hidden", ["", 8]),  # int('') ValueError
        "grid_res": lambda ck: ck["meta"]["grid"].__setitem__("resolution", [16, -1e308, 16]),  # VolumeError
        "grid_min": lambda ck: ck["meta"]["grid"].__setitem__("min", []),  # reshape ValueError
        "res_mismatch": lambda ck: ck["meta"]["grid"].__setitem__("resolution", 32),  # ValueError in the model
        "version": lambda ck: ck.__setitem__("version", "x"),  # int('x')
        "model_list": lambda ck: ck.__setitem__("model", [1, 2]),
        "nan_weight": nan_weight,  # loaded silently before: NaN hair
        # fuzz case checkpoint_stage1:121: RuntimeError "Boolean value of Tensor ... is ambiguous" in validate()
        "tensor_lr": lambda ck: ck["config"].__setitem__("lr", torch.zeros(2)),
        "tensor_in_volume": lambda ck: ck["config"]["volume"].__setitem__("resolution", torch.tensor(16)),
        # fuzz case checkpoint_stage1:4061: 2 ** -1e308 == 0.0, ZeroDivisionError "float modulo" in validate()
        "levels_tiny": lambda ck: ck["config"].__setitem__("unet_levels", -1e308),
        # fuzz case checkpoint_stage1:7166 (a timeout): 2 ** 10**30 in validate() computes for ever
        "levels_huge": lambda ck: ck["config"].__setitem__("unet_levels", 10**30),
    }
    for name, edit in edits.items():
        p = _edited(src, tmp_path / f"{name}.pt", edit)
        _raises(CheckpointError, p, lambda q: build_model(load_checkpoint(q)))


def test_damaged_appearance_checkpoints_name_the_file(checkpoints, tmp_path):
    from dgh_avatar.models.checkpoint import (AppearanceCheckpointError, build_appearance_from_checkpoint,
                                              load_appearance_checkpoint)

    src = checkpoints["checkpoint_appearance"][0]
    edits = {
        "grid_min": lambda ck: ck["meta"]["grid"].__setitem__("min", [1e308, 1.3, -0.25]),
        "grid_ragged": lambda ck: ck["meta"]["grid"].__setitem__("min", [[1, 2], 3, 4]),
        "res_inf": lambda ck: ck["meta"]["grid"].__setitem__("resolution", float("inf")),  # OverflowError
        "tensor_in_config": lambda ck: ck["config"].__setitem__(next(iter(ck["config"])), torch.zeros(2)),
        # fuzz cases checkpoint_appearance:2252 / 1616 (timeouts): 2 ** unet_levels in validate() for ever
        "levels_huge": lambda ck: ck["config"].__setitem__("unet_levels", 10**30),
        "levels_2_63": lambda ck: ck["config"].__setitem__("unet_levels", 2**63),
    }
    for name, edit in edits.items():
        p = _edited(src, tmp_path / f"{name}.pt", edit)
        _raises(AppearanceCheckpointError, p, lambda q: build_appearance_from_checkpoint(load_appearance_checkpoint(q)))


def test_checkpoint_whose_zip_end_record_claims_several_disks(checkpoints, tmp_path):
    """Fuzz case checkpoint_appearance:5906: zipfile.is_zipfile itself raised BadZipFile ("zipfiles that span
    multiple disks are not supported") on a ZIP64 end-of-directory locator naming 2 disks."""
    import struct

    from dgh_avatar.models.checkpoint import (AppearanceCheckpointError, CheckpointError, load_appearance_checkpoint,
                                              load_checkpoint)

    data = Path(checkpoints["checkpoint_appearance"][0]).read_bytes()
    assert data[-22:-18] == b"PK\x05\x06"  # the end-of-central-directory record, no comment
    locator = struct.pack("<4sIQI", b"PK\x06\x07", 0, 0, 2)  # ZIP64 locator: 2 disks
    p = tmp_path / "disks.pt"
    p.write_bytes(data[:-22] + locator + data[-22:])
    _raises(AppearanceCheckpointError, p, load_appearance_checkpoint)
    _raises(CheckpointError, p, load_checkpoint)


# ---------------------------------------------------------------------- dataset folders
@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    return make_seeds(tmp_path_factory.mktemp("ds"), ["geometry_dataset", "appearance_dataset"])


def _copy(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


def test_damaged_geometry_dataset_names_the_file(datasets, tmp_path):
    from dgh_avatar.data.geometry import GeometryDataset, GeometryDatasetError

    src = datasets["geometry_dataset"][0]

    def read_all(root):
        ds = GeometryDataset(root)
        for i in ds.sequences():
            ds.load(i)
        ds.groom()

    def manifest_edit(root, edit):
        m = json.loads((root / "manifest.json").read_text())
        (root / "manifest.json").write_text(json.dumps(edit(m)))
        return root / "manifest.json"

    cases = {
        "null": lambda r: manifest_edit(r, lambda m: None),  # AttributeError before
        "unknown_setting": lambda r: manifest_edit(r, lambda m: {**m, "config": {**m["config"], "a": 1}}),  # unnamed
        "sequences_text": lambda r: manifest_edit(r, lambda m: {**m, "sequences": [{"id": "x", "file": 3}]}),
        "sim_text": lambda r: manifest_edit(r, lambda m: {**m, "config": {**m["config"], "sim": {"damping": "x"}}}),
    }
    for name, make in cases.items():
        root = _copy(src, tmp_path / name)
        bad = make(root)
        with pytest.raises(GeometryDatasetError) as ei:
            read_all(root)
        assert str(bad) in str(ei.value), str(ei.value)
    # a shard whose fps is negative (MotionError before) and one whose header asks for 48 GiB
    root = _copy(src, tmp_path / "shard")
    shard = sorted(root.glob("sequences/seq_*.npz"))[0]
    z = dict(np.load(shard))
    np.savez(shard, **{**z, "fps": np.float64(-1.0)})
    with pytest.raises(GeometryDatasetError, match=str(shard)):
        read_all(root)
    np.savez(shard, **z)
    raw = zipfile.ZipFile(shard).read("positions.npy")
    hdr = raw[:raw.index(b"}") + 1]
    shp = hdr[hdr.index(b"'shape': ("): hdr.index(b")", hdr.index(b"'shape'")) + 1]
    members = {n: zipfile.ZipFile(shard).read(n) for n in zipfile.ZipFile(shard).namelist()}
    members["positions.npy"] = raw.replace(shp, b"'shape': (12884901888,)".ljust(len(shp)), 1)
    with zipfile.ZipFile(shard, "w") as zf:
        for n, b in members.items():
            zf.writestr(n, b)
    with pytest.raises(GeometryDatasetError, match=str(shard)):
        read_all(root)


def test_damaged_appearance_dataset_names_the_file(datasets, tmp_path):
    from dgh_avatar.data.appearance import AppearanceDataset, AppearanceDatasetError

    src = datasets["appearance_dataset"][0]
    cases = {
        "cameras_dict": ("train/cameras.json", lambda b: json.dumps({"per_frame": False, "cameras": [{"K": {}}]}).encode()),
        "cameras_null": ("train/cameras.json", lambda b: b"null"),
        "manifest_utf8": ("manifest.json", lambda b: b[:10] + b"\xff\x80" + b[12:]),  # UnicodeDecodeError before
        "splits_null": ("manifest.json", lambda b: json.dumps({**json.loads(b), "splits": None}).encode()),
    }
    for name, (rel, edit) in cases.items():
        root = _copy(src, tmp_path / name)
        f = root / rel
        f.write_bytes(edit(f.read_bytes()))
        with pytest.raises(AppearanceDatasetError) as ei:
            ds = AppearanceDataset(root, "train")
            ds[0]
        assert str(f) in str(ei.value), str(ei.value)


def test_write_strands_npz_is_still_read(tmp_path):
    """The npz groom reader (now through read_npz) reads what the writer writes, variable counts kept."""
    from dgh_avatar.groom import Groom

    g = Groom([np.zeros((2, 3)) + [0, 0, 0], np.arange(9.0).reshape(3, 3)], name="two")
    p = write_strands(tmp_path / "g.npz", g)
    back = read_strands(p)
    assert [len(s) for s in back.strands] == [2, 3] and np.array_equal(back.strands[1], g.strands[1])
