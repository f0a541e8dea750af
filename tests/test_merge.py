"""Merged scenes: merge_scene / split_layers lossless, SH unification, PLY round trip with the layer id."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from dgh_avatar.adapters.merge import INTERNAL_EXTRAS, export_cloud, merge_scene, split_layers, unify_sh_degree
from dgh_avatar.adapters.ply import read_ply, write_ply
from dgh_avatar.gaussians import LAYER_KEY, GaussianCloud


def cloud(n, degree, seed, extras=None, normals=False) -> GaussianCloud:
    g = torch.Generator().manual_seed(seed)
    k = (degree + 1) ** 2
    return GaussianCloud(torch.randn(n, 3, generator=g), torch.randn(n, 4, generator=g),
                         torch.randn(n, 3, generator=g) - 4, torch.randn(n, generator=g),
                         torch.randn(n, k, 3, generator=g), dict(extras or {}),
                         torch.randn(n, 3, generator=g) if normals else None)


@pytest.fixture
def scene():
    body = cloud(30, 0, 0, {"head_weight": np.linspace(0, 1, 30, dtype=np.float32)})
    hair = cloud(20, 1, 1, {"strand": np.repeat(np.arange(5, dtype=np.int32), 4) + 1,
                            "segment": np.tile(np.arange(4, dtype=np.int32), 5) + 1})
    beard = cloud(7, 2, 2)
    return body, {"hair": hair, "beard": beard}


def assert_same(a: GaussianCloud, b: GaussianCloud) -> None:
    for f in ("means", "quats", "log_scales", "logit_opacities", "sh"):
        assert torch.equal(getattr(a, f), getattr(b, f)), f
    assert (a.normals is None) == (b.normals is None)
    if a.normals is not None:
        assert torch.equal(a.normals, b.normals)
    assert list(a.extras) == list(b.extras)
    for k in a.extras:
        np.testing.assert_array_equal(a.extras[k], b.extras[k])
        assert a.extras[k].dtype == b.extras[k].dtype, k


def test_merge_then_split_is_lossless(scene):
    body, layers = scene
    merged, ids = merge_scene(body, layers)
    assert ids == {"body": 0, "hair": 1, "beard": 2}
    assert len(merged) == 57 and merged.sh_degree == 2
    assert merged.extras[LAYER_KEY].dtype == np.int32
    np.testing.assert_array_equal(np.bincount(merged.extras[LAYER_KEY]), [30, 20, 7])
    parts = split_layers(merged, ids, drop_filled=True)
    assert list(parts) == ["body", "hair", "beard"]
    assert_same(parts["body"], body.with_sh_degree(2))
    assert_same(parts["hair"], layers["hair"].with_sh_degree(2))
    assert_same(parts["beard"], layers["beard"])
    # without names: integer keys, the concat-filled extras kept
    by_id = split_layers(merged)
    assert sorted(by_id) == [0, 1, 2]
    assert set(by_id[2].extras) == {"head_weight", "strand", "segment"}
    assert (by_id[2].extras["strand"] == 0).all()


def test_sh_degree_unification_keeps_colour(scene):
    from dgh_avatar.sh import sh_to_rgb

    body, layers = scene
    merged, _ = merge_scene(body, layers)
    d = torch.nn.functional.normalize(torch.randn(30, 3), dim=-1)
    torch.testing.assert_close(sh_to_rgb(merged.sh[:30], d), sh_to_rgb(body.sh, d))
    low, _ = merge_scene(body, layers, sh_degree=0)  # explicit truncation
    assert low.sh_degree == 0
    u = unify_sh_degree({"a": body, "b": layers["hair"]})
    assert {c.sh_degree for c in u.values()} == {1}
    with pytest.raises(ValueError):
        unify_sh_degree({"a": body}, sh_degree=4)


def test_merged_frame_ply_round_trip_lossless(tmp_path, scene):
    body, layers = scene
    merged, ids = merge_scene(body, layers)
    path = tmp_path / "frame.ply"
    write_ply(path, merged)
    back = read_ply(path)
    assert back.normals is None or torch.equal(back.normals, torch.zeros(len(merged), 3))
    back = GaussianCloud(back.means, back.quats, back.log_scales, back.logit_opacities, back.sh, back.extras, None)
    assert_same(back, merged)
    parts = split_layers(back, ids, drop_filled=True)
    assert_same(parts["hair"], layers["hair"].with_sh_degree(2))
    # the export-ready frame keeps the layer id and drops the SDK's internal extras
    out = export_cloud(merged)
    assert list(out.extras) == [LAYER_KEY]
    write_ply(tmp_path / "export.ply", out)
    assert list(read_ply(tmp_path / "export.ply").extras) == [LAYER_KEY]
    assert set(export_cloud(merged, keep=("strand",)).extras) == {LAYER_KEY, "strand"}
    assert set(INTERNAL_EXTRAS) == {"head_weight", "strand", "segment"}


def test_merge_and_split_errors(scene):
    body, layers = scene
    with pytest.raises(ValueError, match="used twice"):
        merge_scene(body, {"body": layers["hair"]})
    with pytest.raises(ValueError, match="nothing to merge"):
        merge_scene(None, {})
    with pytest.raises(ValueError, match="not a GaussianCloud"):
        merge_scene(body, {"hair": np.zeros((3, 3))})
    merged, ids = merge_scene(body, layers)
    with pytest.raises(ValueError, match="already has"):
        merge_scene(merged, {})
    with pytest.raises(ValueError, match="distinct"):
        merge_scene(body, layers, layer_ids={"body": 0, "hair": 1, "beard": 1})
    with pytest.raises(ValueError, match="not a merged scene"):
        split_layers(body)
    with pytest.raises(ValueError, match="not in names"):
        split_layers(merged, {"body": 0, "hair": 1})
    only, ids2 = merge_scene(None, {"hair": layers["hair"]})
    assert ids2 == {"hair": 0} and len(only) == 20
