"""``dgh render``: a 3DGS PLY or a PLY sequence folder -> PNG(s) or a video, with the software rasterizer.

Cameras: ``--cameras FILE`` (a JSON list of ``Camera.to_dict()``, or ``{"cameras": [...]}`` as in
an appearance dataset) or an orbit around the scene (``--orbit N`` views of a single PLY; for a
sequence the camera turns by ``--turn`` degrees over the whole sequence, default 0 = fixed).
The orbit target and distance come from the robust bounds of the first cloud unless given.

Clip planes follow the scene (its units need not be metres): unless ``--near`` / ``--far`` are
given, each image's planes bracket all the means of the cloud it shows
(:func:`dgh_avatar.camera.clip_planes`); cameras from ``--cameras`` keep the planes stored with
them. An image that comes out empty (alpha below 1 % everywhere) is reported in one line with the
likely cause (:mod:`dgh_avatar.render.diagnose`).
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from ._args import positive_float

VIDEO_SUFFIXES = (".mp4", ".gif", ".webm", ".mov", ".mkv")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "render", help="PLY or sequence folder -> PNG/MP4 (software rasterizer)",
        description="Render a 3DGS PLY (orbit views) or a folder of per-frame PLYs (one image per frame) "
                    "with the differentiable CPU rasterizer (or gsplat on CUDA).")
    p.add_argument("input", help="a .ply file or a folder of frame PLYs (with or without manifest.json)")
    p.add_argument("--out", required=True, help="output .png (one image; several images go to a folder named after its stem, "
                        "out.png -> out/frame_00000.png ...), .mp4/.gif (video) or a folder (PNGs)")
    p.add_argument("--backend", default="cpu", choices=("cpu", "gl", "gsplat"),
                   help="cpu: numba rasterizer (default); gsplat: CUDA; gl: the viewer's GL renderer")
    p.add_argument("--cameras", default=None, help="JSON file with cameras (Camera.to_dict list; default: an orbit)")
    p.add_argument("--orbit", type=int, default=1, help="views around a single PLY (default 1)")
    p.add_argument("--turn", type=float, default=0.0, help="degrees the camera turns over a sequence (default 0: fixed)")
    p.add_argument("--elevation", type=float, default=10.0, help="orbit elevation in degrees (default 10)")
    p.add_argument("--azimuth", type=float, default=0.0, help="start azimuth in degrees (0 = front, +z; default 0)")
    p.add_argument("--distance", type=float, default=None,
                   help="orbit radius in scene units (default: framed to fit the first cloud's bounds)")
    p.add_argument("--target", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                   help="orbit centre in scene units (default: the centre of the first cloud's bounds)")
    p.add_argument("--near", type=positive_float, default=None,
                   help="near clip plane in scene units: Gaussians at camera depth <= near are culled "
                        "(default: from each cloud's bounds; --cameras: the stored plane)")
    p.add_argument("--far", type=positive_float, default=None,
                   help="far clip plane in scene units: Gaussians at camera depth >= far are culled "
                        "(default: from each cloud's bounds, beyond all of it; --cameras: the stored plane)")
    p.add_argument("--resolution", type=int, nargs="+", default=[512], metavar="N",
                   help="image size in pixels: N (square) or W H (default 512)")
    p.add_argument("--fov", type=float, default=40.0, help="vertical field of view in degrees (default 40)")
    p.add_argument("--background", type=float, nargs=3, default=[1.0, 1.0, 1.0], metavar=("R", "G", "B"),
                   help="background colour, 0-1 per channel (default 1 1 1: white)")
    p.add_argument("--sh-degree", type=int, default=None, help="use SH bands up to this degree (default: all the file has)")
    p.add_argument("--fps", type=float, default=None, help="video frame rate (default: sequence fps or 30)")
    p.add_argument("--max-frames", type=int, default=None, help="render at most this many sequence frames (default: all)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0; rendering is deterministic)")
    p.add_argument("--json", metavar="FILE", help="also write timings and outputs as JSON")
    # announce: cli.main prints a stage line before torch loads, after early_check refused an interrupted run
    p.set_defaults(func=run_render, announce=True, early_check=refuse_interrupted)


def refuse_interrupted(a) -> None:
    """``input`` (a folder, or one PLY of a folder) of an interrupted run: :class:`IncompleteRunError`
    (one line, before any heavy import; ``dgh view`` uses it too)."""
    if a.input and Path(a.input).exists():
        from ..run_folder import check_complete

        check_complete(a.input)


def _frames_of(path: Path) -> tuple[list[Path], float | None]:
    from ..run_folder import check_complete

    if path.exists():
        check_complete(path)  # an interrupted run (INCOMPLETE marker), or one PLY of it: refuse, its frames are partial
    if path.is_file():
        return [path], None
    if not path.is_dir():
        raise FileNotFoundError(f"{path}: no such file or folder")
    fps = None
    man = path / "manifest.json"
    if man.exists():
        try:
            info = json.loads(man.read_text())
            names = info.get("frames")
            fps = info.get("fps")
            if isinstance(info, dict) and info.get("layout") == "layered":  # body once + hair per frame
                from ..adapters.compressed_ply import read_layered_sequence

                seq = read_layered_sequence(path)
                return [_LayeredFrame(seq, i) for i in range(seq.num_frames)], fps
            if names:
                return [path / n for n in names], fps
        except (OSError, json.JSONDecodeError):
            pass
    files = sorted(path.glob("*.ply"))
    if not files:
        raise ValueError(f"{path}: no .ply files")
    return files, fps


class _LayeredFrame(tuple):
    """Frame ``i`` of a layered sequence folder (adapters/compressed_ply.py), loaded by :func:`_read`."""

    def __new__(cls, seq, i: int):
        return super().__new__(cls, (seq, i))


def _read(item):
    from ..adapters.ply import read_ply

    return item[0].frame(item[1]) if isinstance(item, _LayeredFrame) else read_ply(item, drop_nonfinite=True)


def _load_cameras(path: str):
    from ..camera import Camera

    data = json.loads(Path(path).read_text())
    if isinstance(data, dict):
        data = data.get("cameras", data.get("views"))
    if not isinstance(data, list) or not data:
        raise ValueError(f"{path}: expected a list of cameras or {{'cameras': [...]}}")
    flat = []
    for c in data:
        flat.extend(c if isinstance(c, list) else [c])
    return [Camera.from_dict(c) for c in flat]


def _clip(cam, cloud, a, fixed: bool):
    """``cam`` with the planes of ``--near`` / ``--far``, else (orbit cameras) those of the cloud."""
    from ..camera import clip_planes

    near, far = a.near, a.far
    if not fixed and (near is None or far is None):
        auto_near, auto_far = clip_planes(cam.viewmat, cloud.means)
        near = auto_near if near is None else near
        far = auto_far if far is None else far
    if near is None and far is None:
        return cam
    near = cam.near if near is None else near
    far = cam.far if far is None else far
    if a.far is None and far <= near:  # --near beyond the scene: keep a far plane behind it
        far = 2.0 * near
    if a.near is None and near >= far:
        near = 1e-3 * far
    return cam.with_clip(near, far)


def _output_bytes(out: Path, image, count: int, video: bool, fps: float) -> tuple[int, str]:
    """Bytes ``count`` images like ``image`` take in ``out`` (PNGs, or a video): the first image really
    encoded (PNG in memory; a one-frame video in a temporary file, a key frame: later frames of an
    MP4 are smaller, so this bounds it from above) times ``count``; and how it was found."""
    import io

    if not video:
        from PIL import Image

        b = io.BytesIO()
        Image.fromarray(image).save(b, format="PNG")
        return len(b.getvalue()) * count, f"{len(b.getvalue()) / 1e3:.1f} kB a PNG, the first one encoded"
    import tempfile

    import imageio.v2 as imageio

    with tempfile.TemporaryDirectory(prefix="dgh-estimate-") as tmp:
        p = Path(tmp) / ("one" + out.suffix.lower())
        if out.suffix.lower() == ".gif":
            imageio.mimsave(p, [image], duration=1.0 / fps)
        else:
            imageio.mimsave(p, [image], fps=fps, macro_block_size=1)
        one = p.stat().st_size
    return one * count, (f"at most: {one / 1e3:.1f} kB a frame, the first one encoded as a key frame"
                         if out.suffix.lower() != ".gif" else f"{one / 1e3:.1f} kB a frame, the first one encoded")


def run_render(a) -> int:
    from ..progress import Stage

    with Stage("dgh render", "loading the rasterizer"):
        import numpy as np
        import torch

        from ..announce import announce
        from ..camera import Camera, frame_points
        from ..render.diagnose import EMPTY_ALPHA, explain_empty_render, is_empty
        from ..render.rasterize import render_cloud, to_uint8

    gl = None
    if a.backend == "gl":
        # The viewer's headless (EGL) splat renderer; loaded lazily, the core never imports the viewer at module level.
        from ..viewer.gl import GLSplatRenderer

        gl = GLSplatRenderer()
    backend = "fast" if a.backend in ("cpu", "gl") else "gsplat"
    if backend == "gsplat":
        from ..render.gsplat_backend import gsplat_available

        if not gsplat_available():
            print("dgh render: --backend gsplat needs CUDA and the gsplat package; use --backend cpu", file=sys.stderr)
            return 2
    torch.manual_seed(a.seed)
    inp = Path(a.input)
    files, seq_fps = _frames_of(inp)
    if a.max_frames:
        files = files[: a.max_frames]
    if len(a.resolution) == 1:
        W = H = int(a.resolution[0])
    elif len(a.resolution) == 2:
        W, H = int(a.resolution[0]), int(a.resolution[1])
    else:
        print("dgh render: --resolution takes N or W H", file=sys.stderr)
        return 2
    if a.near is not None and a.far is not None and a.near >= a.far:
        print(f"dgh render: error: --near ({a.near:g}) must be smaller than --far ({a.far:g})", file=sys.stderr)
        return 2
    first = _read(files[0])
    target, dist = frame_points(first.means, a.fov, W / H)
    if a.target is not None:
        target = np.asarray(a.target, np.float64)
    if a.distance is not None:
        dist = a.distance
    fixed = _load_cameras(a.cameras) if a.cameras else None

    def orbit(az):
        return Camera.orbit(target, dist, az, a.elevation, width=W, height=H, fov_y_deg=a.fov)

    jobs = []  # (ply path, camera)
    if len(files) == 1:
        cams = fixed or [orbit(a.azimuth + 360.0 * i / max(a.orbit, 1)) for i in range(max(a.orbit, 1))]
        jobs = [(files[0], c) for c in cams]
    else:
        for i, f in enumerate(files):
            if fixed:
                cam = fixed[min(i, len(fixed) - 1)]
            else:
                cam = orbit(a.azimuth + a.turn * i / max(len(files) - 1, 1))
            jobs.append((f, cam))

    out = Path(a.out)
    video = out.suffix.lower() in VIDEO_SUFFIXES
    single = out.suffix.lower() == ".png" and len(jobs) == 1
    if out.suffix.lower() == ".png" and len(jobs) > 1:
        out = out.with_suffix("")  # a folder of PNGs named after the stem
    images = []
    empty: list[tuple[int, str]] = []  # (image index, why it is empty)
    t0 = time.perf_counter()
    render_s = 0.0
    cache = {files[0]: first}
    it = jobs
    if len(jobs) > 1:
        from tqdm import tqdm

        it = tqdm(jobs, desc="render", unit="img")
    for path, cam in it:
        t_item = time.perf_counter()  # reading (a sequence reads a PLY per image) + rendering
        cloud = cache.get(path)
        if cloud is None:
            cache.clear()
            cloud = _read(path)
            cache[path] = cloud
        cam = _clip(cam, cloud, a, fixed is not None)
        t1 = time.perf_counter()
        if gl is not None:
            rgb, alpha = gl.render_float(cloud, cam, background=tuple(a.background), sh_degree=a.sh_degree)
            images.append(to_uint8(torch.from_numpy(rgb)))
        else:
            with torch.no_grad():
                o = render_cloud(cloud, cam, background=a.background, sh_degree=a.sh_degree, backend=backend,
                                 return_depth=False, warn_empty=False)
            images.append(to_uint8(o.rgb))
            alpha = o.alpha
        render_s += time.perf_counter() - t1
        if len(images) == min(2, len(jobs)):  # before anything is written: what the whole run writes and takes
            # the second image times the others (the first one also compiles the rasterizer's kernels)
            per = time.perf_counter() - t_item
            nbytes, how = _output_bytes(out, images[0], len(jobs), video, float(a.fps or seq_fps or 30.0))
            announce("dgh render", out, nbytes, detail=f"{len(jobs)} image(s) at {W}x{H}, {how}",
                     units=len(jobs) - len(images), unit="image", unit_seconds=per, unit_word="more",
                     measured=("image 2, measured" if len(images) == 2 else "measured")
                     + (", reading its PLY included" if len(files) > 1 else ""))
        if len(cloud) and is_empty(torch.as_tensor(alpha)):
            empty.append((len(images) - 1, explain_empty_render(cloud.means, cam, cloud.opacities())))
    outputs = []
    from ..io_utils import atomic_write

    if video:
        import imageio.v2 as imageio

        fps = a.fps or seq_fps or 30.0
        with atomic_write(out) as tmp:
            if out.suffix.lower() == ".gif":
                imageio.mimsave(tmp, images, duration=1.0 / fps)
            else:
                imageio.mimsave(tmp, images, fps=fps, macro_block_size=1)
        outputs.append(str(out))
    else:
        from PIL import Image

        if single:
            with atomic_write(out) as tmp:
                Image.fromarray(images[0]).save(tmp, format="PNG")
            outputs.append(str(out))
        else:
            out.mkdir(parents=True, exist_ok=True)
            for i, img in enumerate(images):
                p = out / f"frame_{i:05d}.png"
                with atomic_write(p) as tmp:
                    Image.fromarray(img).save(tmp, format="PNG")
                outputs.append(str(p))
    res = {"input": str(inp), "frames": len(images), "resolution": [W, H], "backend": "gl" if gl is not None else backend,
           "gaussians": len(first), "render_seconds": render_s, "seconds_per_frame": render_s / max(len(images), 1),
           "total_seconds": time.perf_counter() - t0, "outputs": outputs if len(outputs) <= 10 else [str(out)],
           "empty_images": [i for i, _ in empty], "empty_reason": empty[0][1] if empty else None}
    if empty:
        which = f"image {empty[0][0]}" if len(images) > 1 else "the image"
        print(f"dgh render: warning: {len(empty)} of {len(images)} image(s) came out empty (alpha < "
              f"{100 * EMPTY_ALPHA:g}% everywhere); {which}: {empty[0][1]}", file=sys.stderr)
    print(f"rendered {len(images)} image(s) at {W}x{H} ({res['seconds_per_frame'] * 1000:.0f} ms each) -> "
          f"{outputs[0] if len(outputs) == 1 else out}")
    if a.json:
        with atomic_write(a.json) as tmp:
            tmp.write_text(json.dumps(res, indent=2))
    return 0
