"""Alembic grooms (adapters/alembic.py): Unreal's groom attributes with their scopes, animated samples,
units / up-axis conventions, guides and strands as groups, and the read_strands / write_strands dispatch.

The attribute layout is checked with alembic3d's own property API (names, POD types, scopes), independently
of the project's reader. Every test skips when alembic3d is not installed."""
from __future__ import annotations

import numpy as np
import pytest

from dgh_avatar.adapters import alembic as abcmod

pytestmark = pytest.mark.skipif(not abcmod.alembic_available(),
                                reason="alembic3d is not installed (pip install alembic3d)")


def _groom_arrays(T=3, S=12, V=7, G=3, seed=0):
    rng = np.random.default_rng(seed)
    return dict(
        strands=(rng.normal(size=(T, S, V, 3)) * 0.1 + [0, 1.6, 0]).astype(np.float32),
        guides=(rng.normal(size=(T, G, V, 3)) * 0.1 + [0, 1.6, 0]).astype(np.float32),
        widths=rng.uniform(4e-5, 1.2e-4, S).astype(np.float32),
        colors=rng.uniform(0, 1, (S, 3)).astype(np.float32),
        root_uv=rng.uniform(0, 1, (S, 2)).astype(np.float32),
        group_ids=(np.arange(S) % 2).astype(np.int32),
        strand_ids=(100 + np.arange(S)).astype(np.int32),
    )


@pytest.mark.parametrize("units,up", [("cm", "Y"), ("m", "Y"), ("mm", "Z"), ("cm", "Z")])
def test_round_trip_animated(tmp_path, units, up):
    a = _groom_arrays()
    p = abcmod.write_alembic_groom(tmp_path / "g.abc", a["strands"], guides=a["guides"], widths=a["widths"],
                                   colors=a["colors"], root_uv=a["root_uv"], group_ids=a["group_ids"],
                                   strand_ids=a["strand_ids"], fps=24.0, start_frame=10, units=units, up=up)
    g = abcmod.read_alembic_groom(p)
    assert list(g.curves) == ["strands", "guides"]
    assert g.version == (1, 5) and g.tool == "dgh-avatar" and g.declared
    assert g.meters_per_unit == abcmod.UNITS[units] and g.up_axis == up
    assert g.fps == pytest.approx(24.0) and np.allclose(g.times, (10 + np.arange(3)) / 24.0)
    s, q = g.curves["strands"], g.curves["guides"]
    assert not s.guide and q.guide
    np.testing.assert_allclose(s.frames(), a["strands"], rtol=0, atol=1e-6)  # metres
    np.testing.assert_allclose(q.frames(), a["guides"], rtol=0, atol=1e-6)
    np.testing.assert_array_equal(s.colors, a["colors"])
    np.testing.assert_array_equal(s.root_uv, a["root_uv"])
    np.testing.assert_array_equal(s.group_ids, a["group_ids"])
    np.testing.assert_array_equal(s.ids, a["strand_ids"])
    np.testing.assert_array_equal(q.ids, np.arange(3))
    if units == "m":  # no unit conversion: the float32 widths come back bit for bit
        np.testing.assert_array_equal(s.widths, a["widths"])
    else:  # x100 / x1000 then back in float32: one rounding each way
        np.testing.assert_allclose(s.widths, a["widths"], rtol=2e-7, atol=0)
    assert q.widths == pytest.approx(np.full(3, a["widths"].mean()), rel=1e-6)


def test_file_layout_matches_unreal_spec(tmp_path):
    """Names, types and scopes as Unreal's 'Alembic for Grooms' tables give them, and centimetres / y up."""
    from alembic3d import Abc, AbcGeom

    a = _groom_arrays(T=2)
    p = abcmod.write_alembic_groom(tmp_path / "g.abc", a["strands"], guides=a["guides"], widths=a["widths"],
                                   colors=a["colors"], root_uv=a["root_uv"], name="my hair")
    top = Abc.IArchive(str(p)).getTop()
    (xobj,) = top.children
    assert xobj.getName() == "my_hair" and AbcGeom.IXform.matches(xobj.getMetaData())
    props = AbcGeom.IXform(xobj, Abc.WrapExistingFlag.kWrapExisting).getSchema().getUserProperties()
    heads = {props.getPropertyHeader(i).getName(): props.getPropertyHeader(i) for i in range(props.getNumProperties())}
    for nm in ("groom_version_major", "groom_version_minor"):
        assert heads[nm].isScalar() and str(heads[nm].getDataType()) == "int16_t"
    assert Abc.IInt16Property(props, "groom_version_major").getValue() == 1
    assert [c.getName() for c in xobj.children] == ["strands", "guides"]
    want = {"groom_guide": ("kInt32POD", 1, "kUniformScope"), "groom_group_id": ("kInt32POD", 1, "kUniformScope"),
            "groom_id": ("kInt32POD", 1, "kUniformScope"), "groom_width": ("kFloat32POD", 1, "kUniformScope"),
            "groom_color": ("kFloat32POD", 3, "kVertexScope"), "groom_root_uv": ("kFloat32POD", 2, "kUniformScope")}
    curves = AbcGeom.ICurves(xobj.children[0], Abc.WrapExistingFlag.kWrapExisting)
    schema = curves.getSchema()
    arb = schema.getArbGeomParams()
    got = {}
    for i in range(arb.getNumProperties()):
        h = arb.getPropertyHeader(i)
        got[h.getName()] = (str(h.getDataType().getPod()), int(h.getDataType().getExtent()),
                            {"uni": "kUniformScope", "vtx": "kVertexScope", "con": "kConstantScope"}[h.getMetaData().get("geoScope")])
    assert got == want
    assert schema.getNumSamples() == 2
    smp = schema.getValue(Abc.ISampleSelector(float(schema.getTimeSampling().getSampleTime(1))))
    assert str(smp.getType()) == "kLinear" and str(smp.getWrap()) == "kNonPeriodic"
    pos = np.array(memoryview(smp.getPositions()))
    np.testing.assert_allclose(pos, a["strands"][1].reshape(-1, 3) * 100.0, rtol=1e-6, atol=1e-5)  # centimetres
    np.testing.assert_array_equal(np.array(memoryview(smp.getCurvesNumVertices())), np.full(12, 7))
    wp = schema.getWidthsParam()
    assert str(wp.getScope()) == "kVertexScope"
    w = np.array(memoryview(wp.getExpandedValue().getVals()))
    np.testing.assert_allclose(w, np.repeat(a["widths"], 7) * 100.0, rtol=1e-6)
    guide = AbcGeom.IInt32GeomParam(arb, "groom_guide")
    assert (np.array(memoryview(guide.getExpandedValue().getVals())) == 0).all()
    gcurves = AbcGeom.ICurves(xobj.children[1], Abc.WrapExistingFlag.kWrapExisting)
    garb = gcurves.getSchema().getArbGeomParams()
    assert (np.array(memoryview(AbcGeom.IInt32GeomParam(garb, "groom_guide").getExpandedValue().getVals())) == 1).all()


def test_z_up_is_a_proper_rotation(tmp_path):
    from alembic3d import Abc, AbcGeom

    pts = np.array([[[0.0, 0.0, 0.0], [0.0, 0.1, 0.0], [0.0, 0.1, 0.2]]], np.float32)  # up 10 cm, forward 20 cm
    p = abcmod.write_alembic_groom(tmp_path / "z.abc", pts, units="m", up="Z")
    (xobj,) = Abc.IArchive(str(p)).getTop().children
    schema = AbcGeom.ICurves(xobj.children[0], Abc.WrapExistingFlag.kWrapExisting).getSchema()
    pos = np.array(memoryview(schema.getValue().getPositions()))
    np.testing.assert_allclose(pos, [[0, 0, 0], [0, 0, 0.1], [0, -0.2, 0.1]], atol=1e-7)  # z up, face -y


def test_variable_vertex_counts_and_strand_dispatch(tmp_path):
    from dgh_avatar.adapters.strands import read_strands, strands_info, write_strands
    from dgh_avatar.groom import Groom

    rng = np.random.default_rng(3)
    strands = [np.cumsum(rng.normal(size=(n, 3)) * 0.01, 0).astype(np.float32) for n in (2, 5, 9, 3)]
    g = Groom(strands, colors=rng.uniform(size=(4, 3)), thickness=[5e-5, 6e-5, 7e-5, 8e-5], name="var",
              extras={"root_uv": rng.uniform(size=(4, 2)).astype(np.float32), "group_id": np.array([0, 0, 1, 1])})
    p = write_strands(tmp_path / "var.abc", g)
    h = read_strands(p)
    assert h.vertex_counts.tolist() == [2, 5, 9, 3]
    for s0, s1 in zip(g.strands, h.strands):  # write_strands converts no units: the same bits come back
        np.testing.assert_array_equal(s1, s0)
    np.testing.assert_array_equal(h.colors, g.colors)
    np.testing.assert_array_equal(h.thickness, g.thickness)
    np.testing.assert_array_equal(h.extras["root_uv"], g.extras["root_uv"])
    np.testing.assert_array_equal(h.extras["group_id"], [0, 0, 1, 1])
    info = strands_info(p)
    assert info["format"] == "abc" and info["header"]["meters_per_unit"] == 1.0 and info["header"]["units_declared"]
    # Unreal's centimetres through the module's own writer: read back in metres
    cm = abcmod.write_groom_abc(tmp_path / "cm.abc", g, units="cm")
    assert strands_info(cm)["header"]["meters_per_unit"] == 0.01
    np.testing.assert_allclose(read_strands(cm).strands[2], g.strands[2], rtol=0, atol=1e-6)
    # read_strands' own unit options apply on top of the metre conversion
    h2 = read_strands(p, scale=1000.0)
    np.testing.assert_allclose(h2.strands[2], g.strands[2] * 1000.0, rtol=1e-5, atol=1e-4)


def test_foreign_file_defaults_to_unreal_convention(tmp_path):
    """A file without the dgh_* properties is read as centimetres, y up (or as the caller says)."""
    from alembic3d import Abc, AbcCoreAbstract, AbcGeom
    import imath

    path = str(tmp_path / "foreign.abc")

    def write():
        arch = Abc.OArchive(path)
        curves = AbcGeom.OCurves(arch.getTop(), "hair")
        pts = np.array([[0, 150, 0], [0, 140, 5], [1, 150, 0], [1, 140, 5]], np.float32)  # cm
        smp = AbcGeom.OCurvesSchemaSample(imath.V3fArrayFromBuffer(pts), imath.IntArrayFromBuffer(np.array([2, 2], np.int32)),
                                          AbcGeom.CurveType.kLinear)
        curves.getSchema().set(smp)

    write()
    g = abcmod.read_alembic_groom(path)
    assert not g.declared and g.meters_per_unit == 0.01 and g.version is None
    s = g.curves["hair"]
    assert not s.guide and s.colors is None and s.root_uv is None
    np.testing.assert_allclose(s.points[0][1], [0, 1.40, 0.05], atol=1e-6)
    np.testing.assert_array_equal(s.widths, [0, 0])  # no widths in the file
    m = abcmod.read_alembic_groom(path, units="m")
    np.testing.assert_allclose(m.curves["hair"].points[0][1], [0, 140, 5], atol=1e-4)


def test_bad_input_names_the_file(tmp_path):
    with pytest.raises(abcmod.AlembicError, match="g.txt.*abc"):
        abcmod.write_alembic_groom(tmp_path / "g.txt", np.zeros((2, 3, 3)))
    with pytest.raises(abcmod.AlembicError, match="non-finite"):
        abcmod.write_alembic_groom(tmp_path / "g.abc", np.full((2, 3, 3), np.nan))
    with pytest.raises(abcmod.AlembicError, match="widths"):
        abcmod.write_alembic_groom(tmp_path / "g.abc", np.zeros((2, 3, 3)), widths=np.ones(5))
    with pytest.raises(abcmod.AlembicError, match="units"):
        abcmod.write_alembic_groom(tmp_path / "g.abc", np.zeros((2, 3, 3)), units="inch")
    assert not (tmp_path / "g.abc").exists()  # nothing half-written
    junk = tmp_path / "junk.abc"
    junk.write_bytes(b"not an alembic archive at all" * 10)
    with pytest.raises(abcmod.AlembicError, match="junk.abc.*not a readable Alembic"):
        abcmod.read_alembic_groom(junk)
    from dgh_avatar.adapters.strands import StrandFormatError, read_strands

    with pytest.raises(StrandFormatError, match="junk.abc"):
        read_strands(junk)
    # damaged streams inside a valid archive: one error naming the file, not alembic3d's RuntimeError
    good = abcmod.write_alembic_groom(tmp_path / "good.abc", np.random.default_rng(0).normal(size=(3, 40, 6, 3)))
    data = bytearray(good.read_bytes())
    rng = np.random.default_rng(1)
    for trial in range(6):
        bad = bytearray(data)
        for i in rng.integers(16, len(bad), 12):
            bad[i] = 0xFF
        p = tmp_path / f"bad{trial}.abc"
        p.write_bytes(bytes(bad))
        try:
            abcmod.read_alembic_groom(p)
        except abcmod.AlembicError as e:
            assert str(e).startswith(str(p))


def test_missing_package_is_one_clear_line(monkeypatch):
    """Without alembic3d the feature says so in one line; nothing else breaks."""
    import builtins

    real = builtins.__import__

    def fake(name, *args, **kw):
        if name == "alembic3d" or name.startswith("alembic3d."):
            raise ImportError("No module named 'alembic3d'")
        return real(name, *args, **kw)

    monkeypatch.setattr(builtins, "__import__", fake)
    assert not abcmod.alembic_available()
    with pytest.raises(abcmod.AlembicUnavailable) as e:
        abcmod.write_alembic_groom("x.abc", np.zeros((2, 3, 3)))
    assert "pip install alembic3d" in str(e.value) and "\n" not in str(e.value)
    assert isinstance(e.value, ImportError)


def test_groom_convert_to_and_from_abc(tmp_path, capsys):
    """dgh groom convert writes Unreal's centimetres (or --abc-units/--abc-up) and reads .abc back to metres."""
    from alembic3d import Abc, AbcGeom

    from dgh_avatar.adapters.strands import read_strands, write_strands
    from dgh_avatar.cli import main
    from dgh_avatar.toy import make_groom

    g = make_groom("wavy", 30, 10, seed=1)
    src = write_strands(tmp_path / "g.npz", g)
    assert main(["groom", "convert", str(src), str(tmp_path / "g.abc")]) == 0
    assert "cm, Y up" in capsys.readouterr().out
    (xobj,) = Abc.IArchive(str(tmp_path / "g.abc")).getTop().children
    pos = np.array(memoryview(AbcGeom.ICurves(xobj.children[0], Abc.WrapExistingFlag.kWrapExisting)
                              .getSchema().getValue().getPositions()))
    np.testing.assert_allclose(pos, g.points.reshape(-1, 3) * 100.0, rtol=1e-6, atol=1e-4)
    assert main(["groom", "convert", str(tmp_path / "g.abc"), str(tmp_path / "back.npz")]) == 0
    np.testing.assert_allclose(read_strands(tmp_path / "back.npz").points, g.points, atol=1e-6)
    assert main(["groom", "convert", str(src), str(tmp_path / "z.abc"), "--abc-units", "mm", "--abc-up", "Z"]) == 0
    np.testing.assert_allclose(read_strands(tmp_path / "z.abc").points, g.points, atol=1e-6)
    assert abcmod.read_alembic_groom(tmp_path / "z.abc").meters_per_unit == 0.001


def test_foreign_parent_transforms_and_cubic_curves(tmp_path):
    """Positions under a scaled, translated parent Xform come back in world space (Alembic's p' = p M);
    cubic curves are read as their control points, with a warning."""
    from alembic3d import Abc, AbcGeom
    import imath

    path = str(tmp_path / "xf.abc")

    def write():
        arch = Abc.OArchive(path)
        xf = AbcGeom.OXform(arch.getTop(), "grp")
        smp = AbcGeom.XformSample()
        smp.setTranslation(imath.V3d(0, 100, 0))  # op order: translate, then scale inside it
        smp.setScale(imath.V3d(2, 2, 2))
        m = smp.getMatrix()
        assert [m[3][j] for j in range(3)] == [0, 100, 0] and m[0][0] == 2  # p' = 2 p + (0, 100, 0)
        xf.getSchema().set(smp)
        curves = AbcGeom.OCurves(xf, "hair")
        pts = np.array([[0, 0, 0], [0, -5, 1], [0, -10, 2], [0, -15, 3]], np.float32)
        curves.getSchema().set(AbcGeom.OCurvesSchemaSample(imath.V3fArrayFromBuffer(pts),
                                                           imath.IntArrayFromBuffer(np.array([4], np.int32)),
                                                           AbcGeom.CurveType.kCubic))

    write()
    with pytest.warns(UserWarning, match="kCubic curves"):
        g = abcmod.read_alembic_groom(path)
    got = g.curves["hair"].points[0]
    np.testing.assert_allclose(got, (np.array([[0, 0, 0], [0, -5, 1], [0, -10, 2], [0, -15, 3]]) * 2 + [0, 100, 0]) * 0.01,
                               atol=1e-6)
