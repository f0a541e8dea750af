"""USD grooms (adapters/usd.py writer): BasisCurves with widths and colours as primvars, groom primvars,
guides as a second prim, time samples, metersPerUnit / upAxis conversion and the applied schemas.
Checked with pxr's own API on the written stage, and read back with read_usd_groom / read_strands."""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pxr", reason="usd-core (pxr) is not installed")

from dgh_avatar.adapters.usd import GROOM_API, UsdCurvesError, read_usd_groom, write_usd_curves  # noqa: E402


@pytest.fixture
def groom():
    rng = np.random.default_rng(4)
    T, S, V, G = 3, 8, 6, 2
    return dict(strands=(rng.normal(size=(T, S, V, 3)) * 0.1 + [0, 1.6, 0]).astype(np.float32),
                guides=(rng.normal(size=(T, G, V, 3)) * 0.1 + [0, 1.6, 0]).astype(np.float32),
                widths=rng.uniform(4e-5, 1e-4, S).astype(np.float32), colors=rng.uniform(size=(S, 3)).astype(np.float32),
                root_uv=rng.uniform(size=(S, 2)).astype(np.float32), group_ids=(np.arange(S) % 3).astype(np.int32),
                strand_ids=(10 + np.arange(S)).astype(np.int32))


@pytest.mark.parametrize("units,up", [("m", "Y"), ("cm", "Y"), ("cm", "Z"), ("mm", "Z")])
def test_groom_round_trip(tmp_path, groom, units, up):
    g = groom
    p = write_usd_curves(tmp_path / "g.usdc", g["strands"], fps=25.0, widths=g["widths"], colors=g["colors"],
                         start_frame=3, guides=g["guides"], root_uv=g["root_uv"], group_ids=g["group_ids"],
                         strand_ids=g["strand_ids"], units=units, up=up)
    r = read_usd_groom(p)
    assert list(r.curves) == ["strands", "guides"] and GROOM_API in r.applied_schemas
    assert r.meters_per_unit == {"m": 1.0, "cm": 0.01, "mm": 0.001}[units] and r.up_axis == up
    np.testing.assert_array_equal(r.time_codes, [3, 4, 5]) and r.fps == 25.0
    s, q = r.curves["strands"], r.curves["guides"]
    assert not s.guide and q.guide
    np.testing.assert_allclose(s.frames(), g["strands"], rtol=0, atol=1e-6)
    np.testing.assert_allclose(q.frames(), g["guides"], rtol=0, atol=1e-6)
    if units == "m" and up == "Y":  # nothing converted: float32 bits
        np.testing.assert_array_equal(s.frames(), g["strands"])
        np.testing.assert_array_equal(s.widths, g["widths"])
    else:
        np.testing.assert_allclose(s.widths, g["widths"], rtol=2e-7)
    np.testing.assert_array_equal(s.colors, g["colors"])
    np.testing.assert_array_equal(s.root_uv, g["root_uv"])
    np.testing.assert_array_equal(s.group_ids, g["group_ids"])
    np.testing.assert_array_equal(s.ids, g["strand_ids"])
    np.testing.assert_allclose(q.widths, np.full(2, g["widths"].mean()), rtol=1e-6)


def test_stage_layout(tmp_path, groom):
    """What engines bind: default prim, kind, schemas, primvars with their interpolations, units."""
    from pxr import Usd, UsdGeom

    g = groom
    p = write_usd_curves(tmp_path / "g.usda", g["strands"], widths=g["widths"], colors=g["colors"],
                         guides=g["guides"], root_uv=g["root_uv"], group_ids=1, units="cm", up="Z")
    stage = Usd.Stage.Open(str(p))
    root = stage.GetDefaultPrim()
    assert root.GetName() == "hair" and Usd.ModelAPI(root).GetKind() == "component"
    assert "GroomAPI" in root.GetMetadata("apiSchemas").GetAddedOrExplicitItems()
    assert UsdGeom.GetStageMetersPerUnit(stage) == 0.01 and UsdGeom.GetStageUpAxis(stage) == "Z"
    curves = UsdGeom.BasisCurves(root.GetChild("strands"))
    pv = UsdGeom.PrimvarsAPI(curves.GetPrim())
    interp = {n: str(pv.GetPrimvar(n).GetInterpolation()) for n in
              ("widths", "displayColor", "groom_guide", "groom_group_id", "groom_root_uv")}
    assert interp == {"widths": "uniform", "displayColor": "uniform", "groom_guide": "constant",
                      "groom_group_id": "uniform", "groom_root_uv": "uniform"}
    assert str(pv.GetPrimvar("groom_root_uv").GetTypeName()) == "texCoord2f[]"
    np.testing.assert_allclose(np.asarray(curves.GetWidthsAttr().Get()), g["widths"] * 100.0, rtol=1e-6)
    assert list(pv.GetPrimvar("groom_group_id").Get()) == [1] * 8
    # positions in centimetres, z up: the project's y (up) is the file's z
    p0 = np.asarray(curves.GetPointsAttr().Get(Usd.TimeCode(0)))[0]
    x, y, z = g["strands"][0, 0, 0].astype(np.float64)
    np.testing.assert_allclose(p0, [100 * x, -100 * z, 100 * y], rtol=1e-6, atol=1e-4)
    guides = UsdGeom.PrimvarsAPI(root.GetChild("guides"))
    assert list(guides.GetPrimvar("groom_guide").Get()) == [1]
    # the project's strand reader takes the first BasisCurves (the strands) of the file
    from dgh_avatar.adapters.strands import read_strands

    h = read_strands(p, scale=0.01, up="+z")
    np.testing.assert_allclose(h.strands[0], g["strands"][0, 0], atol=1e-6)


def test_schemas_can_be_turned_off_and_bad_input(tmp_path, groom):
    p = write_usd_curves(tmp_path / "plain.usda", groom["strands"][0], groom_api=False)
    r = read_usd_groom(p)
    assert r.applied_schemas == [] and len(r.time_codes) == 0 and list(r.curves) == ["strands"]
    with pytest.raises(UsdCurvesError, match="units"):
        write_usd_curves(tmp_path / "b.usda", groom["strands"], units="ft")
    with pytest.raises(UsdCurvesError, match="up must be"):
        write_usd_curves(tmp_path / "b.usda", groom["strands"], up="X")
    with pytest.raises(UsdCurvesError, match="root_uv"):
        write_usd_curves(tmp_path / "b.usda", groom["strands"], root_uv=np.zeros((3, 2)))
    with pytest.raises(UsdCurvesError, match="guides have 1 frames"):
        write_usd_curves(tmp_path / "b.usda", groom["strands"], guides=groom["guides"][:1])
    with pytest.raises(UsdCurvesError, match=">= 0"):
        write_usd_curves(tmp_path / "b.usda", groom["strands"], group_ids=-1)
    assert not (tmp_path / "b.usda").exists()
