"""PLY in / PLY out: convert a whole 3DGS PLY sequence (a folder from `dgh animate` or
`LayeredAvatar.export_sequence`, or any folder of 3DGS PLYs) frame by frame.

    python examples/convert_sequence.py IN_DIR OUT_DIR [--sh-degree 0] [--y-down] [--scale 100] [--layer hair]

Typical uses: hand a sequence to a tool that expects a y-down capture frame (``--y-down`` rotates
180 degrees about x, SH bands rotated with it), drop SH bands for a lighter web viewer
(``--sh-degree 0``), change units (``--scale``), or keep one layer only (``--layer hair``). Every
output is an Inria-layout PLY written atomically, with extra properties (the layer id) kept.

Time: about 11 s for a 3-frame sequence of 2,050 Gaussians (3 CPU-seconds; session 30, 2 cores at load
average 13), nearly all of it importing torch and dgh_avatar; before writing the first frame it prints
the size and time of the whole conversion.
"""
import argparse
import json
import time
from pathlib import Path

print("loading dgh_avatar ...", flush=True)  # the imports below take seconds (10 s at load 13 on 2 cores)

import numpy as np  # noqa: E402

from dgh_avatar.adapters import read_ply, write_ply  # noqa: E402
from dgh_avatar.io_utils import write_json  # noqa: E402
from dgh_avatar.progress import format_seconds  # noqa: E402
from dgh_avatar.run_folder import check_complete, finish_run, format_bytes, ply_bytes_per_gaussian, start_run  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("input")
    ap.add_argument("output")
    ap.add_argument("--sh-degree", type=int, default=None)
    ap.add_argument("--y-down", action="store_true", help="rotate into a y-down, z-backward frame (180 deg about x)")
    ap.add_argument("--scale", type=float, default=1.0)
    ap.add_argument("--layer", default=None, help="keep only this layer (name from manifest.json)")
    a = ap.parse_args()
    src, dst = Path(a.input), Path(a.output)
    check_complete(src)  # an interrupted run (INCOMPLETE marker): its frames are partial
    manifest = json.loads((src / "manifest.json").read_text()) if (src / "manifest.json").exists() else {}
    if manifest.get("layout") == "layered":
        raise SystemExit(f"{src}: a layered (--compress) sequence; convert a frame_*.ply sequence")
    # the manifest's frame list, not every *.ply: a folder may hold other PLYs
    files = [src / n for n in manifest["frames"]] if manifest.get("frames") else sorted(src.glob("*.ply"))
    if not files:
        raise SystemExit(f"{src}: no .ply files")
    start_run(dst, "examples/convert_sequence.py")  # a previous conversion in dst is replaced whole
    layer_id = None
    if a.layer is not None:
        layers = manifest.get("layers", {})
        if a.layer not in layers:
            raise SystemExit(f"{src}/manifest.json: no layer {a.layer!r} (have: {', '.join(layers) or 'none'})")
        layer_id = layers[a.layer]
    R = np.diag([1.0, -1.0, -1.0]) if a.y_down else np.eye(3)
    for i, f in enumerate(files):
        t0 = time.perf_counter()
        cloud = read_ply(f)
        if layer_id is not None:
            cloud = cloud.select(cloud.extras["layer"] == layer_id)
        cloud = cloud.transform(R, None, scale=a.scale)
        if a.sh_degree is not None:
            cloud = cloud.with_sh_degree(a.sh_degree)
        if i == 0:  # before writing: the Inria layout's bytes per Gaussian x Gaussians x frames, the first frame's time
            per = ply_bytes_per_gaussian(cloud.sh_degree, extras=len(cloud.extras))
            took = time.perf_counter() - t0
            print(f"writing {len(files)} frames of {len(cloud):,} Gaussians into {dst}: about "
                  f"{format_bytes(per * len(cloud) * len(files))} ({per} bytes a Gaussian); reading and converting the "
                  f"first took {format_seconds(took)}, so about {format_seconds(took * len(files))} in all", flush=True)
        elif i % 10 == 0:
            print(f"frame {i + 1}/{len(files)} ...", flush=True)
        write_ply(dst / f.name, cloud)
    manifest = {"format": "3DGS PLY (Inria layout), one file per frame", **manifest,
                "frames": [f.name for f in files], "converted_from": str(src),
                "sh_degree": a.sh_degree if a.sh_degree is not None else manifest.get("sh_degree"),
                "frame_transform": {"rotation": R.tolist(), "scale": a.scale}}
    write_json(dst / "manifest.json", manifest)
    finish_run(dst)
    print(f"converted {len(files)} frames: {src} -> {dst}")


if __name__ == "__main__":
    main()
