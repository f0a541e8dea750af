"""Geometry dataset: write, read, split, rigid baseline, resume after a kill, reader validation, CLI."""
import json
import os

import numpy as np
import pytest

from dgh_avatar.data.geometry import (
    GeometryDataset,
    GeometryDatasetError,
    npz_array_header,
    preset_config,
    shard_name,
    split_sequences,
    write_geometry_dataset,
)
from dgh_avatar.sim import SimConfig


def _tiny(**kw):
    base = dict(style="short", num_strands=40, num_vertices=8, num_sequences=3, frames=6, voxel_size=0.012,
                sim=SimConfig(settle_frames=15))
    base.update(kw)
    return preset_config("toy", **base)


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("geo") / "ds"
    summary = write_geometry_dataset(root, _tiny(), progress=False)
    return root, summary


def test_split_is_deterministic_and_disjoint():
    s = split_sequences(100, 0.1, seed=0)
    assert len(s["test"]) == 10 and len(s["train"]) == 90
    assert not set(s["test"]) & set(s["train"])
    assert s == split_sequences(100, 0.1, seed=0) and s != split_sequences(100, 0.1, seed=1)
    assert len(split_sequences(3, 0.1, 0)["test"]) == 1  # at least one test sequence


def test_write_and_read(tiny_dataset):
    root, summary = tiny_dataset
    assert summary["written"] == 3 and summary["skipped"] == 0
    man = json.loads((root / "manifest.json").read_text())
    assert man["complete"] and man["format"].startswith("dgh-geometry-dataset")
    assert man["groom"]["hash"] and man["versions"]["numba"]
    ds = GeometryDataset(root)
    assert len(ds) == 3
    assert sorted(ds.sequences("train") + ds.sequences("test")) == [0, 1, 2]
    seq = ds.load(ds.sequences("test")[0])
    assert seq.split == "test"
    assert seq.positions.shape == (6, 40, 8, 3) and seq.positions.dtype == np.float32
    assert seq.rotvecs.shape == (6, 3) and seq.head_matrices.shape == (6, 4, 4)
    np.testing.assert_allclose(seq.head_matrices, seq.motion().matrices(), atol=1e-6)
    # every sequence starts from the settled groom at the first pose
    np.testing.assert_allclose(seq.positions[0], seq.motion()[0].apply(ds.settled), atol=1e-5)
    # rigid baseline: the canonical groom attached to the head
    rig = ds.rigid(seq.seq_id)
    assert rig.shape == seq.positions.shape
    np.testing.assert_allclose(rig[:, :, 0], seq.positions[:, :, 0], atol=1e-5)  # roots agree
    assert ds.groom().num_strands == 40
    assert ds.collider().head is not None
    assert ds.body().num_vertices > 0


def test_resume_after_a_killed_run(tiny_dataset, tmp_path):
    src, _ = tiny_dataset
    import shutil

    root = tmp_path / "ds"
    shutil.copytree(src, root)
    keep = root / shard_name(0)
    before = {i: np.load(root / shard_name(i))["positions"] for i in range(3)}
    mtime = keep.stat().st_mtime_ns
    (root / shard_name(1)).unlink()  # never written
    (root / shard_name(2)).write_bytes((src / shard_name(2)).read_bytes()[:1000])  # torn (not atomic)
    (root / "sequences" / ".seq_00001.npz.abc.tmp.npz").write_bytes(b"partial")  # temp of a killed writer
    man = json.loads((root / "manifest.json").read_text())
    man["complete"] = False
    (root / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(GeometryDatasetError, match="seq_00001"):
        GeometryDataset(root)  # incomplete: the missing shard is named
    summary = write_geometry_dataset(root, _tiny(), progress=False)
    assert summary["written"] == 2 and summary["skipped"] == 1
    assert keep.stat().st_mtime_ns == mtime  # the finished shard was kept
    assert not list((root / "sequences").glob(".*tmp*"))
    ds = GeometryDataset(root)
    assert ds.complete
    for i in range(3):  # deterministic: the redone shards equal the originals
        assert np.array_equal(ds.load(i).positions, before[i])


def test_other_settings_are_refused(tiny_dataset, tmp_path):
    src, _ = tiny_dataset
    import shutil

    root = tmp_path / "ds"
    shutil.copytree(src, root)
    with pytest.raises(GeometryDatasetError, match="other settings"):
        write_geometry_dataset(root, _tiny(frames=7), progress=False)


def test_reader_validation_names_the_file(tiny_dataset, tmp_path):
    src, _ = tiny_dataset
    import shutil

    with pytest.raises(GeometryDatasetError, match="manifest"):
        GeometryDataset(tmp_path)
    root = tmp_path / "ds"
    shutil.copytree(src, root)
    # a shard with the wrong shape
    bad = root / shard_name(1)
    with np.load(bad) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["positions"] = arrays["positions"][:, :5]
    with open(bad, "wb") as f:
        np.savez(f, **arrays)
    ds = GeometryDataset(root)
    with pytest.raises(GeometryDatasetError, match="seq_00001.npz"):
        ds.load(1)
    assert npz_array_header(bad, "positions")[0] == (6, 5, 8, 3)
    # a damaged shard
    (root / shard_name(2)).write_bytes(b"not a zip file")
    with pytest.raises(GeometryDatasetError, match="seq_00002.npz"):
        ds.load(2)
    with pytest.raises(GeometryDatasetError, match="no sequence 7"):
        ds.load(7)
    (root / "canonical.npz").unlink()
    with pytest.raises(GeometryDatasetError, match="canonical.npz"):
        GeometryDataset(root)


def test_cli_simulate_and_dataset_geometry(tmp_path):
    from dgh_avatar.cli import main

    out = tmp_path / "seq.npz"
    js = tmp_path / "sim.json"
    rc = main(["simulate", "--style", "short", "--strands", "30", "--vertices", "8", "--frames", "5",
               "--voxel-size", "0.012", "--settle-frames", "5", "--out", str(out), "--json", str(js),
               "--preview", str(tmp_path / "p.png"), "--quiet", "--seed", "3"])
    assert rc == 0
    rep = json.loads(js.read_text())
    assert rep["frames"] == 5 and rep["strands"] == 30 and rep["max_length_error"] < 0.01
    assert (tmp_path / "p.png").stat().st_size > 0
    with np.load(out) as z:
        assert z["positions"].shape == (5, 30, 8, 3)
    rc = main(["dataset", "geometry", "--style", "short", "--strands", "20", "--vertices", "6",
               "--sequences", "2", "--frames", "4", "--out", str(tmp_path / "ds"), "--quiet",
               "--json", str(tmp_path / "ds.json")])
    assert rc == 0
    summ = json.loads((tmp_path / "ds.json").read_text())
    assert summ["sequences"] == 2 and summ["written"] == 2
    assert len(GeometryDataset(tmp_path / "ds")) == 2
    # rerun: nothing to do
    rc = main(["dataset", "geometry", "--style", "short", "--strands", "20", "--vertices", "6",
               "--sequences", "2", "--frames", "4", "--out", str(tmp_path / "ds"), "--quiet",
               "--json", str(tmp_path / "ds2.json")])
    assert rc == 0 and json.loads((tmp_path / "ds2.json").read_text())["skipped"] == 2
    # --first-sequence: a folder that extends "ds" with sequences 2 and 3 of the same groom
    rc = main(["dataset", "geometry", "--style", "short", "--strands", "20", "--vertices", "6",
               "--sequences", "2", "--frames", "4", "--first-sequence", "2", "--test-fraction", "0",
               "--out", str(tmp_path / "more"), "--quiet"])
    more = GeometryDataset(tmp_path / "more")
    assert rc == 0 and more.sequences("train") == [2, 3]
    assert more.manifest["groom"]["hash"] == GeometryDataset(tmp_path / "ds").manifest["groom"]["hash"]


@pytest.mark.slow
def test_workers_in_spawned_processes(tmp_path):
    """Two spawned workers write the same shards as one process."""
    a = write_geometry_dataset(tmp_path / "one", _tiny(num_sequences=2), workers=1, progress=False)
    b = write_geometry_dataset(tmp_path / "two", _tiny(num_sequences=2), workers=2, progress=False)
    assert a["written"] == b["written"] == 2
    for i in range(2):
        assert np.array_equal(GeometryDataset(tmp_path / "one").load(i).positions,
                              GeometryDataset(tmp_path / "two").load(i).positions)
    assert os.path.exists(tmp_path / "two" / "manifest.json")


def test_first_sequence_extends_a_dataset_with_new_motions_of_the_same_groom(tiny_dataset, tmp_path):
    from dgh_avatar.data.geometry import sequence_seed

    src, _ = tiny_dataset
    a = GeometryDataset(src)
    assert "first_sequence" not in a.manifest["config"]  # omitted at 0: older manifests keep their fingerprint
    more = tmp_path / "more"
    write_geometry_dataset(more, _tiny(num_sequences=2, first_sequence=3, test_fraction=0.0), progress=False)
    b = GeometryDataset(more)
    assert b.sequences("all") == [3, 4] and b.sequences("train") == [3, 4] and b.sequences("test") == []
    assert b.manifest["config"]["first_sequence"] == 3
    assert [e["seed"] for e in b.manifest["sequences"]] == [sequence_seed(0, 3), sequence_seed(0, 4)]
    assert (more / shard_name(3)).exists() and not (more / shard_name(0)).exists()
    np.testing.assert_array_equal(b.settled, a.settled)  # same groom, settled the same way
    np.testing.assert_array_equal(b.canonical, a.canonical)
    # new motions (a motion is a function of its seed): none repeats one of the first folder's
    assert not {e["seed"] for e in a.manifest["sequences"]} & {e["seed"] for e in b.manifest["sequences"]}
    # the same ids as in one bigger dataset: sequence 4 is that dataset's sequence 4
    big = tmp_path / "big"
    write_geometry_dataset(big, _tiny(num_sequences=5), progress=False)
    c = GeometryDataset(big)
    np.testing.assert_array_equal(c.load(4).rotvecs, b.load(4).rotvecs)
    np.testing.assert_allclose(c.load(4).positions, b.load(4).positions, atol=1e-6)
    # splits with an offset: the same permutation, shifted
    assert split_sequences(10, 0.2, 0, first=30) == {k: [i + 30 for i in v] for k, v in split_sequences(10, 0.2, 0).items()}
    with pytest.raises(GeometryDatasetError, match="first_sequence"):
        _tiny(first_sequence=-1)
