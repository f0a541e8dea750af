"""Strand sequence exports: USD BasisCurves with time samples (round trip, stage metadata) and .npz."""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pxr", reason="usd-core (pxr) is not installed")

from dgh_avatar.adapters.usd import (UsdCurvesError, read_strands_npz_sequence, read_usd_curves,  # noqa: E402
                                     write_strands_npz_sequence, write_usd_curves)


@pytest.fixture
def seq():
    rng = np.random.default_rng(0)
    base = rng.normal(0, 0.1, (6, 5, 3)).astype(np.float32)  # 6 strands x 5 vertices
    t = np.arange(4, dtype=np.float32)[:, None, None, None]
    return (base[None] + 0.01 * t * np.array([1.0, 0.0, 0.0], np.float32)).astype(np.float32)  # [4, 6, 5, 3]


@pytest.mark.parametrize("ext", [".usda", ".usdc", ".usd"])
def test_usd_round_trip_time_samples(tmp_path, seq, ext):
    from pxr import Usd, UsdGeom

    colors = np.random.default_rng(1).random((6, 3)).astype(np.float32)
    path = write_usd_curves(tmp_path / f"hair{ext}", seq, fps=24.0, widths=np.full(6, 8e-5), colors=colors,
                            start_frame=10)
    r = read_usd_curves(path)
    np.testing.assert_array_equal(r.points, seq)  # float32 exact
    np.testing.assert_array_equal(r.time_codes, [10, 11, 12, 13])
    assert r.fps == 24.0 and r.meters_per_unit == 1.0 and r.up_axis == "Y"
    np.testing.assert_array_equal(r.colors, colors)
    np.testing.assert_allclose(r.widths, np.full(6, 8e-5, np.float32))
    stage = Usd.Stage.Open(str(path))
    assert stage.GetStartTimeCode() == 10 and stage.GetEndTimeCode() == 13
    assert stage.GetFramesPerSecond() == 24.0
    curves = UsdGeom.BasisCurves(stage.GetDefaultPrim().GetChild("strands"))
    assert curves.GetTypeAttr().Get() == "linear" and curves.GetWrapAttr().Get() == "nonperiodic"
    assert list(curves.GetCurveVertexCountsAttr().Get()) == [5] * 6
    assert curves.GetWidthsInterpolation() == "uniform"
    assert len(curves.GetPointsAttr().GetTimeSamples()) == 4
    ext_t = np.asarray(curves.GetExtentAttr().Get(Usd.TimeCode(12)))
    np.testing.assert_allclose(ext_t[0], seq[2].reshape(-1, 3).min(0) - 4e-5, atol=1e-6)
    # the format follows the extension
    head = path.read_bytes()[:8]
    assert head.startswith(b"#usda") == (ext == ".usda")
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp files left


def test_usd_single_frame_and_widths(tmp_path, seq):
    r = read_usd_curves(write_usd_curves(tmp_path / "one.usda", seq[0], widths=1e-4, colors=[0.2, 0.1, 0.05]))
    assert r.points.shape == (1, 6, 5, 3) and len(r.time_codes) == 0
    np.testing.assert_array_equal(r.points[0], seq[0])
    assert r.widths.shape == (1,) and r.colors.shape == (1, 3)
    r = read_usd_curves(write_usd_curves(tmp_path / "v.usdc", seq, widths=np.full((6, 5), 5e-5)))
    assert r.widths.shape == (30,) and r.colors is None


def test_usd_bad_input(tmp_path, seq):
    with pytest.raises(UsdCurvesError, match="extension"):
        write_usd_curves(tmp_path / "a.abc", seq)
    bad = seq.copy()
    bad[2, 1, 1, 0] = np.nan
    good = write_usd_curves(tmp_path / "a.usda", seq)
    before = good.read_bytes()
    with pytest.raises(UsdCurvesError, match="non-finite.*frames \\[2\\]"):
        write_usd_curves(good, bad)
    assert good.read_bytes() == before  # the previous file is intact
    with pytest.raises(UsdCurvesError, match="widths"):
        write_usd_curves(tmp_path / "b.usda", seq, widths=np.ones(5))
    with pytest.raises(UsdCurvesError, match="colors"):
        write_usd_curves(tmp_path / "b.usda", seq, colors=np.ones((2, 3)))
    with pytest.raises(UsdCurvesError, match="fps"):
        write_usd_curves(tmp_path / "b.usda", seq, fps=0)
    with pytest.raises(UsdCurvesError, match=r"\[T, S, V, 3\]"):
        write_usd_curves(tmp_path / "b.usda", seq[..., :2])
    with pytest.raises(UsdCurvesError, match="no such file"):
        read_usd_curves(tmp_path / "missing.usda")


def test_npz_sequence_round_trip(tmp_path, seq):
    colors = np.full((6, 3), 0.3, np.float32)
    p = write_strands_npz_sequence(tmp_path / "seq.npz", seq, fps=25.0, colors=colors, thickness=np.full(6, 7e-5))
    s = read_strands_npz_sequence(p)
    np.testing.assert_array_equal(s.positions, seq)
    assert s.fps == 25.0
    np.testing.assert_allclose(s.times, np.arange(4) / 25.0)
    np.testing.assert_array_equal(s.colors, colors)
    assert s.thickness.shape == (6,)
    with pytest.raises(UsdCurvesError, match="npz"):
        write_strands_npz_sequence(tmp_path / "seq.txt", seq)
    with pytest.raises(UsdCurvesError, match="colours"):
        write_strands_npz_sequence(tmp_path / "s2.npz", seq, colors=np.ones((2, 3)))
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(UsdCurvesError, match="positions"):
        read_strands_npz_sequence(tmp_path / "other.npz")


def test_npz_sequence_reader_takes_the_exported_strands_file(tmp_path):
    """`dgh animate` / export_sequence write strands_<layer>.npz with the key 'points'."""
    from dgh_avatar.cli import main

    out = tmp_path / "a"
    assert main(["animate", "--model", "rigid", "--frames", "3", "--strands", "30", "--no-video", "--no-preview",
                 "--body-gaussians", "500", "--out", str(out)]) == 0
    s = read_strands_npz_sequence(out / "strands_hair.npz")
    with np.load(out / "strands_hair.npz") as z:
        np.testing.assert_array_equal(s.positions, z["points"])
    assert s.positions.shape[:2] == (3, 30) and s.fps == 30.0
