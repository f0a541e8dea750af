"""The geometry dataset writer mixing motion kinds (GeometryDatasetConfig.motion_mix)."""
import numpy as np
import pytest

from dgh_avatar.data.geometry import (
    GeometryDataset,
    GeometryDatasetError,
    preset_config,
    sequence_motion,
    sequence_seed,
    shard_name,
    write_geometry_dataset,
)
from dgh_avatar.motion import motion_of_kind, random_motion
from dgh_avatar.sim import SimConfig

MIX = {"spline": 0.2, "stop_and_go": 0.2, "shake_stop": 0.2, "nod_stop": 0.2, "slow_turn": 0.2}


def _tiny(**kw):
    base = dict(style="short", num_strands=30, num_vertices=8, num_sequences=6, frames=20, voxel_size=0.012,
                sim=SimConfig(settle_frames=10))
    base.update(kw)
    return preset_config("toy", **base)


def test_mixed_dataset_holds_the_drawn_motions(tmp_path):
    cfg = _tiny(motion_mix=MIX)
    write_geometry_dataset(tmp_path / "ds", cfg, progress=False)
    ds = GeometryDataset(tmp_path / "ds")
    kinds = []
    for i in ds.sequences("all"):
        kind, motion = sequence_motion(cfg, i, ds.load(i).pivot)
        with np.load(tmp_path / "ds" / shard_name(i)) as z:
            assert str(z["motion_kind"]) == kind
        expected = motion_of_kind(kind, cfg.frames, cfg.fps, seed=sequence_seed(cfg.seed, i), pivot=motion.pivot)
        np.testing.assert_allclose(ds.load(i).rotvecs, expected.rotvecs)
        kinds.append(kind)
    assert len(set(kinds)) >= 3  # 6 sequences over 5 equally likely kinds


def test_default_is_splines_and_keeps_the_fingerprint():
    cfg = _tiny()
    assert "motion_mix" not in cfg.to_dict()
    kind, m = sequence_motion(cfg, 2, np.array([0.0, 1.5, 0.0]))
    assert kind == "spline"
    np.testing.assert_array_equal(m.rotvecs, random_motion(cfg.frames, cfg.fps, seed=sequence_seed(cfg.seed, 2)).rotvecs)
    assert _tiny(motion_mix=MIX).to_dict()["motion_mix"] == MIX


def test_bad_mix_is_refused():
    with pytest.raises(GeometryDatasetError, match="unknown motion kinds"):
        _tiny(motion_mix={"spline": 1.0, "wobble": 1.0})
    with pytest.raises(GeometryDatasetError, match="shares"):
        _tiny(motion_mix={"spline": 0.0})
