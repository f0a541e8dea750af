"""Seed files for the fuzz targets, written by the project's own writers (a few KB each).

:func:`make_seeds` writes them under a folder and returns ``{target: [seed paths]}``; the real files of
``../shared/data`` are appended for the targets that name them when that folder exists.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from targets import SHARED, TARGETS


def _cloud(n: int, degree: int, seed: int):
    import torch

    from dgh_avatar.gaussians import GaussianCloud

    g = torch.Generator().manual_seed(seed)
    k = (degree + 1) ** 2
    return GaussianCloud(torch.randn(n, 3, generator=g), torch.randn(n, 4, generator=g), torch.randn(n, 3, generator=g) - 4,
                         torch.randn(n, generator=g), 0.3 * torch.randn(n, k, 3, generator=g),
                         {"layer": (np.arange(n) % 2).astype(np.uint8)})


def _compressed_ply(path: Path, n: int, seed: int) -> Path:
    """A SuperSplat compressed PLY of random packed words (one chunk, colour bounds, degree-1 SH)."""
    rng = np.random.default_rng(seed)
    chunk_names = ["min_x", "min_y", "min_z", "max_x", "max_y", "max_z", "min_scale_x", "min_scale_y",
                   "min_scale_z", "max_scale_x", "max_scale_y", "max_scale_z", "min_r", "min_g", "min_b",
                   "max_r", "max_g", "max_b"]
    lo = np.array([-1, -1, -1, 0, 0, 0, -6, -6, -6, -3, -3, -3, 0, 0, 0, 0.5, 0.5, 0.5], np.float32)
    chunk = lo + np.array([0, 0, 0, 1, 1, 1, 0, 0, 0, 1, 1, 1, 0, 0, 0, 1, 1, 1], np.float32) * 0.5
    words = rng.integers(0, 2**32, size=(n, 4), dtype=np.uint32)
    sh = rng.integers(0, 256, size=(n, 9), dtype=np.uint8)
    head = ["ply", "format binary_little_endian 1.0", "element chunk 1"]
    head += [f"property float {c}" for c in chunk_names]
    head += [f"element vertex {n}"] + [f"property uint {c}" for c in
                                       ("packed_position", "packed_rotation", "packed_scale", "packed_color")]
    head += [f"element sh {n}"] + [f"property uchar f_rest_{i}" for i in range(9)] + ["end_header"]
    path.write_bytes(("\n".join(head) + "\n").encode() + chunk.astype("<f4").tobytes()
                     + words.astype("<u4").tobytes() + sh.tobytes())
    return path


def _groom(seed: int = 0):
    """A few strands of different vertex counts, with colours and thickness."""
    from dgh_avatar.groom import Groom

    rng = np.random.default_rng(seed)
    strands = [np.cumsum(0.01 * rng.standard_normal((v, 3)), 0).astype(np.float32) + [0, 1.6, 0]
               for v in (2, 3, 5, 4)]
    return Groom(strands, rng.uniform(0, 1, (4, 3)).astype(np.float32), np.full(4, 7e-5, np.float32), "seed")


def _strand_frames(T=3, S=3, V=4):
    t = np.linspace(0, 1, T)[:, None, None, None]
    base = np.cumsum(np.full((S, V, 3), 0.01), 1)[None]
    return (base + 0.01 * t).astype(np.float32)


def _checkpoints(d: Path) -> dict[str, list[Path]]:
    import torch

    from dgh_avatar.models.appearance import appearance_preset, build_appearance_model
    from dgh_avatar.models.coarse import CoarseModel
    from dgh_avatar.models.config import preset
    from dgh_avatar.models.fine import FineModel
    from dgh_avatar.models.checkpoint import save_appearance_checkpoint, save_checkpoint
    from dgh_avatar.volume import Grid

    torch.manual_seed(0)
    def grid(res: int) -> Grid:
        return Grid(np.array([-0.25, 1.3, -0.25]), np.array([0.25, 1.8, 0.25]), res)

    out = []
    for kind, cls in (("coarse", CoarseModel), ("fine", FineModel)):
        # narrow: the file format is the same, and a case builds the model (fuzz speed)
        cfg = preset("toy", kind, volume={"resolution": 16}, unet_base=2, feature_channels=4, mlp_hidden=(8, 8),
                     mlp_skips=(1,))
        g = grid(cfg.volume.resolution)
        model = cls(cfg, g)
        out.append(save_checkpoint(d / f"stage1_{kind}.pt", kind=kind, config=cfg.to_dict(),
                                   model=model.state_dict(), step=3, meta={"grid": g.to_dict(), "strands": 3}))
    acfg = appearance_preset("toy", "full")
    g = grid(acfg.volume_resolution)
    am = build_appearance_model(acfg, g)
    app = save_appearance_checkpoint(d / "appearance.pt", config=acfg.to_dict(), model=am.state_dict(), step=2,
                                     meta={"grid": g.to_dict()})
    return {"checkpoint_stage1": out, "checkpoint_appearance": [app]}


def _geometry_dataset(d: Path) -> Path:
    from dgh_avatar.data.geometry import preset_config, write_geometry_dataset
    from dgh_avatar.sim import SimConfig

    cfg = preset_config("toy", style="short", num_strands=6, num_vertices=4, num_sequences=2, frames=3,
                        voxel_size=0.03, test_fraction=0.5, sim=SimConfig(settle_frames=2))
    root = d / "geometry"
    write_geometry_dataset(root, cfg, progress=False)
    return root


def _appearance_dataset(d: Path) -> Path:
    from dgh_avatar.data.appearance import preset_config, write_appearance_dataset

    cfg = preset_config("toy", resolution=8, train_frames=1, test_frames=1, supersample=1,
                        render={"shadow_grid": 4, "shadow_map": 8})
    pts = _strand_frames(T=2, S=4, V=4) + np.array([0, 1.6, 0], np.float32)
    root = d / "appearance"
    write_appearance_dataset(root, pts, pts[::-1].copy(), config=cfg, progress=False)
    return root


def make_seeds(d: Path, targets: list[str] | None = None) -> dict[str, list[Path]]:
    """Write the seeds of ``targets`` (default: all) under ``d``."""
    from dgh_avatar.adapters.bvh import write_bvh_head_motion
    from dgh_avatar.adapters.ply import write_ply
    from dgh_avatar.adapters.strands import write_strands
    from dgh_avatar.adapters.usd import write_strands_npz_sequence, write_usd_curves
    from dgh_avatar.motion import random_motion

    want = set(targets or TARGETS)
    d.mkdir(parents=True, exist_ok=True)
    seeds: dict[str, list[Path]] = {}

    def put(name: str, *paths: Path) -> None:
        if name in want:
            seeds.setdefault(name, []).extend(Path(p) for p in paths)

    if want & {"ply_binary", "ply_info"}:
        write_ply(d / "cloud1.ply", _cloud(6, 1, 0))
        write_ply(d / "cloud0.ply", _cloud(4, 0, 1))
        put("ply_binary", d / "cloud1.ply", d / "cloud0.ply")
        put("ply_info", d / "cloud1.ply")
    if want & {"ply_ascii"}:
        write_ply(d / "cloud_ascii.ply", _cloud(3, 1, 2), binary=False)
        put("ply_ascii", d / "cloud_ascii.ply")
    if want & {"ply_compressed", "ply_info"}:
        _compressed_ply(d / "compressed.ply", 5, 3)
        put("ply_compressed", d / "compressed.ply")
        put("ply_info", d / "compressed.ply")
    g = _groom()
    for name, fname, kw in (("strands_data", "g.data", {}), ("strands_hair", "g.hair", {}),
                            ("strands_bin", "g.bin", {}), ("strands_ply", "g.ply", {}),
                            ("strands_ply_ascii", "g_ascii.ply", {"binary": False}), ("strands_npz", "g.npz", {}),
                            ("strands_usda", "g.usda", {})):
        if name in want:
            put(name, write_strands(d / fname, g, **kw))
    if "strands_usdc" in want:
        put("strands_usdc", write_usd_curves(d / "g.usdc", _strand_frames(T=1)[0]))
    if "usd_curves" in want:
        put("usd_curves", write_usd_curves(d / "seq.usda", _strand_frames(), fps=24.0))
    if "usd_groom" in want:
        f = _strand_frames(T=2, S=3, V=4)
        put("usd_groom", write_usd_curves(d / "groom.usda", f, guides=f[:, :2] + 0.001, root_uv=np.zeros((3, 2)),
                                          group_ids=1, units="cm", up="Z"))
    if "strand_sequence" in want:
        put("strand_sequence", write_strands_npz_sequence(d / "seq.npz", _strand_frames(), fps=24.0,
                                                          colors=np.full((3, 3), 0.5), thickness=np.full(3, 1e-4)))
    if want & {"motion_npz", "bvh"}:
        m = random_motion(5, fps=30.0, seed=1)
        m.save(d / "motion.npz")
        put("motion_npz", d / "motion.npz")
        write_bvh_head_motion(d / "head.bvh", m.slice(0, 3))
        put("bvh", d / "head.bvh")
    if want & {"checkpoint_stage1", "checkpoint_appearance"}:
        for k, v in _checkpoints(d).items():
            put(k, *v)
    if "geometry_dataset" in want:
        put("geometry_dataset", _geometry_dataset(d))
    if "appearance_dataset" in want:
        put("appearance_dataset", _appearance_dataset(d))
    if SHARED.is_dir():
        for name in want:
            for f in TARGETS[name][0].real:
                if (SHARED / f).is_file():
                    put(name, SHARED / f)
    return seeds


def seed_sizes(seeds: dict[str, list[Path]]) -> dict[str, list[int]]:
    def size(p: Path) -> int:
        return sum(f.stat().st_size for f in p.rglob("*") if f.is_file()) if p.is_dir() else p.stat().st_size

    return {k: [size(p) for p in v] for k, v in seeds.items()}


__all__ = ["make_seeds", "seed_sizes"]
