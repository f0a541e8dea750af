"""``dgh avatar info|voxelize``: 3DGS avatar PLY tools.

``voxelize`` output npz (written atomically):
    ``volume [Rx, Ry, Rz]`` float32 SDF (metres, negative inside, canonical frame: y up, faces +z),
    ``grid_min [3]``, ``grid_max [3]``, ``grid_resolution [3]``, ``voxel_size``, ``pivot [3]``
    (canonical neck joint), ``transform [4, 4]`` (capture -> canonical similarity), ``source``,
    and the head/torso collider parts (``collider_*``, readable with
    :meth:`dgh_avatar.sim.collider.BodyCollider.load`).
"""
from __future__ import annotations

from ._args import add_common, triple


def register(sub) -> None:
    av = sub.add_parser("avatar", help="3DGS avatar PLY tools")
    avs = av.add_subparsers(dest="sub", metavar="SUBCOMMAND")
    ai = add_common(avs.add_parser("info", help="count, SH degree, bounds, properties, non-finite rows"), json_out=True)
    ai.add_argument("input", help="3DGS PLY (Inria, gsplat, SuperSplat compressed)")
    ai.set_defaults(func=run_info)

    v = avs.add_parser(
        "voxelize", help="3DGS avatar PLY -> signed distance volume npz (canonical frame)",
        description="Bring a 3DGS avatar PLY (Inria, gsplat, SuperSplat compressed) into the canonical frame "
                    "(metres, y up, faces +z), find the neck pivot, crop to the upper body and voxelize the "
                    "Gaussians into a signed distance volume (negative inside) plus a head/torso collider. "
                    "Up, front, scale and pivot are estimated unless given.")
    v.add_argument("input", help="3DGS PLY")
    v.add_argument("--out", required=True, metavar="VOL.npz", help="SDF volume npz to write")
    v.add_argument("--up", default=None, help="the capture's up axis: +x -x +y -y +z -z or x,y,z numbers (y-down captures: --up=-y; a bare -y reads as an option; "
                        "default: estimated)")
    v.add_argument("--front", default=None, help="the direction the capture faces: +x -x +y -y +z -z or x,y,z numbers (default: estimated)")
    v.add_argument("--scale", type=float, default=None, help="capture units -> metres (0.01 for cm; default: estimated)")
    v.add_argument("--pivot", type=triple, default=None, metavar="X,Y,Z",
                   help="neck joint in the capture's coordinates (default: estimated)")
    v.add_argument("--voxel-size", type=float, default=None, help="voxel size in metres (default 0.006)")
    v.add_argument("--resolution", type=int, default=None, help="voxels along the longest side, instead of --voxel-size (default: from the voxel size)")
    v.add_argument("--no-crop", action="store_true", help="keep the whole body (default: crop to the upper body)")
    v.add_argument("--crop-below", type=float, default=0.5, help="keep this many metres below the pivot (default 0.5)")
    v.add_argument("--ply-out", default=None, metavar="FILE",
                   help="also write the canonical avatar (with its head_weight extra) as a PLY")
    v.add_argument("--drop-nonfinite", action="store_true",
                   help="drop Gaussians with NaN/Inf values (with a warning) instead of refusing the file")
    v.add_argument("--weights", default="geometry", choices=("geometry", "height"),
                   help="head skinning weights: geometry (the neck cut from the voxelized body: face, jaw and chin turn "
                        "rigidly, shoulders and anything below stay) or height (a blend over 6 cm under to 4 cm over "
                        "the pivot, the old rule) (default geometry)")
    v.add_argument("--preview", default=None, metavar="PNG",
                   help="write a picture of the estimate (front and side views, pivot, neck band, width profile) "
                        "(default: OUT with .estimate.png, written only when an estimate is refused)")
    v.add_argument("--min-confidence", type=float, default=None, metavar="C",
                   help="refuse estimates under this confidence, 0..1 (default: per estimate, up 0.3, up_sign 0.3, "
                        "front 0.1, front_sign 0.3, scale 0.5, pivot 0.5; 0 accepts any guess)")
    v.add_argument("--force", action="store_true",
                   help="go on with estimates under the threshold, with a warning (default: stop and print what was "
                        "found and the flags to pass)")
    v.add_argument("--seed", type=int, default=0, help="random seed (subsampling in the estimates; default 0)")
    v.add_argument("--json", metavar="FILE", help="also write the report as JSON")
    v.set_defaults(func=run_voxelize, announce=True)  # announce: cli.main prints a stage line before torch loads


def run_info(a) -> int:
    import json

    from ..adapters.ply import ply_info
    from ..io_utils import json_default, write_json

    info = ply_info(a.input)
    print(json.dumps(info, indent=2, default=json_default))
    write_json(a.json, info)
    return 0


def run_voxelize(a) -> int:
    import json

    import numpy as np

    from ..adapters.avatar import AvatarError
    from ..io_utils import atomic_write, json_default, write_json
    from ._inputs import prepare_avatar_cli

    if a.voxel_size is not None and a.resolution is not None:
        raise AvatarError("give --voxel-size or --resolution, not both")
    voxel_size = a.voxel_size if a.voxel_size is not None or a.resolution is not None else 0.006
    from pathlib import Path

    preview = a.preview or str(Path(a.out).with_suffix(".estimate.png"))
    pa = prepare_avatar_cli(a.input, up=a.up, front=a.front, scale=a.scale, pivot=a.pivot, crop=not a.no_crop,
                            crop_below=a.crop_below, voxel_size=voxel_size, resolution=a.resolution,
                            collider=True, seed=a.seed, drop_nonfinite=a.drop_nonfinite, weights=a.weights,
                            min_confidence=a.min_confidence, on_unsure="warn" if a.force else "raise",
                            preview=preview, preview_when="always" if a.preview else "unsure")
    arrays = {"volume": pa.sdf_volume, "grid_min": pa.grid.min, "grid_max": pa.grid.max,
              "grid_resolution": np.asarray(pa.grid.shape, np.int64), "voxel_size": np.float64(pa.grid.size.min()),
              "pivot": pa.pivot, "transform": pa.transform.matrix(), "source": np.asarray(str(a.input))}
    arrays.update(pa.collider.to_arrays())
    from ..announce import announce, npz_bytes  # the exact size, before writing (issue 30)

    announce("dgh avatar voxelize", a.out, npz_bytes(arrays), exact=True, detail=f"SDF {list(pa.grid.shape)} float32 + collider")
    with atomic_write(a.out) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
    if a.ply_out:
        from ..adapters.ply import write_ply

        write_ply(a.ply_out, pa.cloud)
    inside = int((pa.sdf_volume < 0).sum())
    report = dict(pa.report)
    report.update({"out": str(a.out), "ply_out": a.ply_out, "grid": pa.grid.to_dict(),
                   "voxel_size": float(pa.grid.size.min()), "inside_voxels": inside,
                   "seed": a.seed})
    print(f"wrote {a.out}: SDF {list(pa.grid.shape)} at {report['voxel_size'] * 1e3:.2f} mm, "
          f"{inside} voxels inside, pivot {np.round(pa.pivot, 4).tolist()}, "
          f"{report['gaussians_out']} of {report['gaussians_in']} Gaussians, {report['seconds']:.2f} s")
    shown = {k: v for k, v in report.get("estimated", {}).items() if k in ("up", "front", "scale", "units")}
    if shown:
        print("estimated (override with --up/--front/--scale/--pivot): " + json.dumps(shown, default=json_default)
              + "; confidence " + ", ".join(f"{k} {v:.2f}" for k, v in report["confidence"].items()))
    write_json(a.json, report)
    return 0
