"""``dgh dataset appearance --geometry`` on a dataset simulated against a voxelized avatar (no mesh).

Known answers: the body mesh made from the collider (data/appearance_body.py) lies on the
collider's zero level at every pose (|SDF| within a voxel at the posed vertices, the head part
turning with the head, the torso still), and the renders show the body: with it the images differ
from ``--body-mode none`` where the body is, the hair in front of it is unchanged.
"""
from __future__ import annotations

import argparse
import json

import numpy as np
import pytest


@pytest.fixture(scope="module")
def voxel_dataset(tmp_path_factory):
    from dgh_avatar.adapters.avatar import fit_groom_to_head, prepare_avatar
    from dgh_avatar.data import geometry
    from dgh_avatar.toy import make_groom, toy_body_gaussians

    d = tmp_path_factory.mktemp("voxel_appearance")
    pa = prepare_avatar(toy_body_gaussians(count=6000, seed=0), up="+y", front="+z", scale=1.0, pivot=(0.0, 1.5, 0.0),
                        voxel_size=0.01)
    groom = fit_groom_to_head(make_groom("straight", 30, 6, seed=0), pa, pivot=pa.pivot).groom
    cfg = geometry.preset_config("toy", num_strands=30, num_vertices=6, num_sequences=3, frames=4, test_fraction=0.34)
    geometry.write_geometry_dataset(d / "geo", cfg, groom=groom, body=pa.collider, workers=1, progress=False)
    return d, pa


def test_collider_mesh_follows_the_collider(voxel_dataset):
    from dgh_avatar.data.appearance_body import collider_body_mesh
    from dgh_avatar.data.geometry import GeometryDataset
    from dgh_avatar.motion import HeadPose

    d, pa = voxel_dataset
    col = GeometryDataset(d / "geo").body()
    assert not hasattr(col, "vertices")  # a collider, no mesh: what broke --geometry before
    mesh = collider_body_mesh(col)
    h = float(pa.grid.size.max())
    head = mesh.head_weights == 1.0
    assert head.any() and (~head).any()
    for pose in (HeadPose.identity(col.pivot), HeadPose.from_euler(yaw=35.0, pitch=-15.0, pivot=col.pivot)):
        v = mesh.posed_vertices(pose)
        sdf = col.sdf(v, pose)
        # on the surface (a few head vertices at the neck dip into the static torso part when turned)
        assert np.quantile(np.abs(sdf), 0.99) < h, np.quantile(np.abs(sdf), 0.99)
    turned = mesh.posed_vertices(HeadPose.from_euler(yaw=35.0, pivot=col.pivot))
    np.testing.assert_array_equal(turned[~head], mesh.vertices[~head])  # the torso stays
    assert np.abs(turned[head] - mesh.vertices[head]).max() > 0.02  # the head turns


def test_cli_appearance_from_a_voxelized_avatar_dataset(voxel_dataset, tmp_path):
    from dgh_avatar.commands.dataset import add_appearance_parser
    from dgh_avatar.data.appearance import AppearanceDataset

    d, _ = voxel_dataset
    parser = argparse.ArgumentParser()
    ds = parser.add_subparsers(dest="command").add_parser("dataset").add_subparsers(dest="sub")
    add_appearance_parser(ds)
    imgs = {}
    for mode in ("shaded", "none"):
        args = parser.parse_args(["dataset", "appearance", "--out", str(tmp_path / mode), "--preset", "toy",
                                  "--geometry", str(d / "geo"), "--resolution", "32", "--frames", "1",
                                  "--test-frames", "1", "--supersample", "1", "--body-mode", mode,
                                  "--json", str(tmp_path / f"{mode}.json")])
        assert args.func(args) == 0
        ds_ = AppearanceDataset(tmp_path / mode)
        imgs[mode] = np.stack([ds_[i].image for i in range(len(ds_))])
        if mode == "shaded":  # the body's coverage is recorded too
            assert np.mean([ds_[i].body_mask.mean() for i in range(len(ds_))]) > 0.05
    man = json.loads((tmp_path / "shaded" / "manifest.json").read_text())
    assert man["body"]
    diff = np.abs(imgs["shaded"].astype(np.float64) - imgs["none"].astype(np.float64)).max(-1)  # [N, H, W]
    # the body is drawn: a good share of the pixels changes (the toy bust fills much of the frame)
    assert (diff > 0.05).mean() > 0.05
