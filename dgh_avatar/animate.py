"""Run a layered avatar over a head motion and write everything a user looks at: the per-frame
3DGS PLY sequence, the hair strands, an MP4 and a preview rendered with the software rasterizer,
and a report with timings and hair-quality measurements.

This is what ``dgh animate`` and ``dgh demo`` call; the API is :func:`animate_to_folder`.

Convention:
    Output folder layout::

        frame_00000.ply ...        merged scene per frame (Inria layout, ``layer`` extra: 0 body, 1 hair)
        manifest.json              frames, fps, layer ids, strand files
        strands_hair.npz           hair strands ``points [T, S, V, 3]`` (world, metres), ``fps``
        hair.usda (optional)       the strands as USD BasisCurves with one time sample per frame
        hair.abc (optional)        the strands as an Unreal groom Alembic file, one sample per frame (cm, y up)

    With ``compress=True`` the PLY frames are replaced by the layered compact layout (body.compressed.ply
    once, the head motion, hair_00000.compressed.ply ... per frame; adapters/compressed_ply.py).
        video.mp4                  the merged scene from a fixed camera (software rasterizer)
        preview.png                the middle frame from three views
        report.json                what ran, timings, metrics, plausibility warnings
        INCOMPLETE                 only while a run is under way, or after one that stopped early

    Reruns (:mod:`dgh_avatar.run_folder`): a folder holding a previous dgh run is replaced whole (the
    ``INCOMPLETE`` marker goes up first, the old run's files move aside and are deleted when the new run
    is whole, the marker comes down after report.json; an error puts the old run back); files of a run's names that no dgh run wrote are refused unless ``force=True``.

    Hair metrics in the report (``metrics``): ``penetration`` = share of hair points with body SDF
    < 0 (the body proxy the hair model collides with), ``length_error`` = mean relative change of
    segment lengths against the canonical groom, ``displacement_from_rigid`` = mean distance of the
    hair points from the rigidly attached groom, in units of the groom's bounding-box diagonal.

    Plausibility (``plausibility``, and one line per problem in ``warnings``): the hair has left the
    region its model was trained on when a frame's RMS displacement from rigid exceeds
    :data:`TRAINING_RANGE_FACTOR` times the training data's (the coarse checkpoint's
    ``displacement_scale``, or a distilled model's ``fit.rms_displacement_m``: the RMS over its training
    frames; learned layers only), and it is
    physically impossible when a point is farther from its rigid position than twice its arc length
    from the root (an inextensible strand pinned at the root cannot get there; any layer).
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch

from .camera import Camera
from .io_utils import atomic_write, write_json
from .layer import HairLayer, LayeredAvatar
from .motion import HeadMotion
from .run_folder import abort_run, estimate_sequence_size, finish_run, format_bytes, start_run

TRAINING_RANGE_FACTOR = 2.5
"""A frame is outside the training range when its RMS displacement from rigid is above this many times the
training data's RMS. Measured: in the distilled straight model's fitting data (runs/distill/straight_*.npz, 450
frames of the coarse model on training motions) the largest frame RMS is 2.0-2.1x the overall RMS; 2.5x
leaves a margin above that."""


def default_cameras(target=(0.0, 1.45, 0.0), distance: float = 1.3, size: int = 384) -> dict[str, Camera]:
    """A 3/4 front video camera and three preview views of the toy-avatar framing."""
    video = Camera.orbit(list(target), distance, 30.0, 8.0, width=size, height=size, fov_y_deg=40)
    previews = [Camera.orbit(list(target), distance, az, 10.0, width=320, height=320, fov_y_deg=40) for az in (0, 60, 180)]
    return {"video": video, "previews": previews}


def _hair_layer(avatar: LayeredAvatar):
    return avatar.layers.get("hair")


def _body_sdf(layer):
    return None if layer is None else layer.collider


def animate_to_folder(avatar: LayeredAvatar, motion: HeadMotion, out: str | Path, *, video: bool = True,
                      preview: bool = True, usd: bool = False, video_camera: Camera | None = None,
                      video_size: int = 384, body_sdf=None, progress: bool = True,
                      describe: dict | None = None, sh_degree: int | None = None, compress: bool = False,
                      abc: bool = False, force: bool = False, finish: bool = True,
                      command: str = "animate_to_folder") -> dict:
    """Animate ``avatar`` over ``motion`` into ``out`` (see the module docstring) -> the report dict.

    ``body_sdf``: object with ``sdf(points, pose)`` for the penetration metric (default: the hair
    layer's ``collider`` when it has one (:class:`~dgh_avatar.layer.Layer`: the learned and the physics layer).
    ``sh_degree``: the PLY frames' SH degree (default: the merged scene's, the highest of its layers).
    ``compress``: write the layered compact sequence instead of frame_*.ply (the body once, the hair per
    frame, SuperSplat compressed PLY; :func:`dgh_avatar.adapters.compressed_ply.export_layered_sequence`).
    ``abc``: also write the hair strands as an Unreal groom Alembic file (hair.abc, centimetres, y up).
    ``force``: replace files of a run's names in ``out`` that no dgh run wrote (default: refuse them; a
    previous dgh run is always replaced, see the module docstring). ``finish``: remove the ``INCOMPLETE``
    marker at the end (``False``: the caller adds to report.json first, then :func:`write_report` with
    ``finish=True``). ``command``: named in the marker and the messages. With ``progress`` the sizes and
    the expected time are printed (stderr) once the first frame is computed, before it is written."""
    import sys

    from .progress import Stage

    with Stage(command, "loading the renderer and the PLY writer", progress):
        from tqdm import tqdm  # noqa: F401  (imported here so that the stage covers them)

        from .adapters.ply import write_ply  # noqa: F401
        from .render.preview import save_png
        from .render.rasterize import render_cloud, to_uint8

    out = Path(out)
    removed = start_run(out, command, force=force)
    if progress and removed:
        print(f"{command}: replaced the previous run in {out} ({len(removed)} files)", file=sys.stderr)
    cams = default_cameras(size=video_size)
    vcam = video_camera or cams["video"]
    hair = _hair_layer(avatar)
    sdf_body = body_sdf if body_sdf is not None else _body_sdf(hair)
    canonical = None if hair is None else hair.canonical
    rest_len = None if canonical is None else np.linalg.norm(np.diff(np.asarray(canonical, np.float64), axis=1), axis=-1)
    diag = None
    if canonical is not None:
        flat = np.asarray(canonical).reshape(-1, 3)
        diag = float(np.linalg.norm(flat.max(0) - flat.min(0)))

    frames_rgb: list[np.ndarray] = []
    per_frame = {"penetration": [], "length_error": [], "displacement_from_rigid": []}
    plaus = {"rms_m": [], "impossible": []}  # per frame: RMS displacement from rigid (m), share beyond 2x arc length
    arc = None if rest_len is None else np.concatenate([np.zeros((len(rest_len), 1)), np.cumsum(rest_len, 1)], 1)
    timing = {"render_video": 0.0, "metrics": 0.0}
    hair_parts: dict[str, float] = {}
    mid = len(motion) // 2
    mid_cloud = {}

    def on_frame(i: int, cloud, frames: dict) -> None:
        pose = motion[i]
        for k, v in avatar.timings.items():
            timing[f"step_{k}"] = timing.get(f"step_{k}", 0.0) + float(v)
        for k, v in (hair.timings if hair is not None else {}).items():
            hair_parts[k] = hair_parts.get(k, 0.0) + float(v)
        t0 = time.perf_counter()
        f = frames.get("hair")
        if f is not None and f.strands is not None:
            pts = np.asarray(f.strands, np.float64)
            if canonical is not None and pts.shape == np.shape(canonical):
                seg = np.linalg.norm(np.diff(pts, axis=1), axis=-1)
                per_frame["length_error"].append(float(np.mean(np.abs(seg - rest_len) / np.maximum(rest_len, 1e-9))))
                rigid = pose.apply(np.asarray(canonical, np.float64))
                dist = np.linalg.norm(pts - rigid, axis=-1)  # [S, V]
                per_frame["displacement_from_rigid"].append(float(dist.mean() / diag))
                plaus["rms_m"].append(float(np.sqrt(np.mean(dist ** 2))))
                plaus["impossible"].append(float(np.mean(dist > 2.0 * arc + 1e-3)))  # 1 mm: float slack
            if sdf_body is not None:
                d = sdf_body.sdf(pts.reshape(-1, 3).astype(np.float32), pose)
                per_frame["penetration"].append(float(np.mean(np.asarray(d) < 0)))
        timing["metrics"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        if video:
            with torch.no_grad():
                o = render_cloud(cloud, vcam, background=(1.0, 1.0, 1.0), return_depth=False)
            frames_rgb.append(to_uint8(o.rgb))
        if i == mid:
            mid_cloud["cloud"] = cloud
        timing["render_video"] += time.perf_counter() - t0
        if progress and i == 0:
            _announce(command, out, cloud, frames, len(motion), sh_degree, usd=usd, compress=compress,
                      body_gaussians=len(avatar.body), video=video, video_size=video_size,
                      first_seconds=time.perf_counter() - t_all)
            marks["frame0"] = time.perf_counter()
        elif progress and i == 1 and len(motion) > 2:
            # frame 1 alone (JIT warm-up, no file written yet) under-estimated a default demo 3.8x: the time
            # from frame 1's callback to frame 2's covers a whole frame, its PLY writing included
            _announce_rate(command, time.perf_counter() - marks["frame0"], len(motion) - 2)

    marks: dict[str, float] = {}
    t_all = time.perf_counter()
    try:
        if compress:
            from .adapters.compressed_ply import export_layered_sequence

            rec = export_layered_sequence(avatar, motion, out, progress=progress, on_frame=on_frame, sh_degree=sh_degree)
        else:
            rec = avatar.export_sequence(motion, out, progress=progress, on_frame=on_frame, sh_degree=sh_degree)
    except Exception:  # an error (full disk, bad data), not Ctrl-C or a kill: the previous run comes back
        abort_run(out)
        raise
    total_export = time.perf_counter() - t_all
    result: dict = {"frames": len(motion), "directory": str(out), "manifest": str(rec.manifest)}
    written = {"ply": f"{out}/body.compressed.ply + hair_*.compressed.ply (layered)" if compress else f"{out}/frame_*.ply"}
    stage = _stages(command, progress)
    if video and frames_rgb:
        import imageio.v2 as imageio

        t0 = time.perf_counter()
        mp4 = out / "video.mp4"
        with stage("encoding video.mp4"), atomic_write(mp4) as tmp:
            imageio.mimsave(tmp, frames_rgb, fps=float(motion.fps), macro_block_size=1)
        timing["encode_video"] = time.perf_counter() - t0
        written["video"] = str(mp4)
    if preview and "cloud" in mid_cloud:
        t0 = time.perf_counter()
        with stage("rendering preview.png"), torch.no_grad():
            img = np.concatenate([to_uint8(render_cloud(mid_cloud["cloud"], c, background=(1.0, 1.0, 1.0),
                                                        return_depth=False).rgb) for c in cams["previews"]], axis=1)
        png = out / "preview.png"
        save_png(png, img)
        timing["preview"] = time.perf_counter() - t0
        written["preview"] = str(png)
    manifest = json.loads(Path(rec.manifest).read_text())
    if usd and "hair" in manifest.get("strands", {}):
        from .adapters.usd import write_usd_curves

        t0 = time.perf_counter()
        with np.load(out / manifest["strands"]["hair"]) as z:
            pts = z["points"]
        usd_path = out / "hair.usda"
        with stage("writing hair.usda"):
            write_usd_curves(usd_path, pts, fps=float(motion.fps))
        timing["usd"] = time.perf_counter() - t0
        written["usd"] = str(usd_path)
    if abc and "hair" in manifest.get("strands", {}):
        from .adapters.alembic import write_alembic_groom

        t0 = time.perf_counter()
        with np.load(out / manifest["strands"]["hair"]) as z:
            pts = z["points"]
        with stage("writing hair.abc"):
            written["abc"] = str(write_alembic_groom(out / "hair.abc", pts, fps=float(motion.fps)))
        timing["abc"] = time.perf_counter() - t0
    if "hair" in manifest.get("strands", {}):
        written["strands"] = str(out / manifest["strands"]["hair"])
    # export_sequence's time covers stepping the layers, metrics, video frames and PLY writing
    stepped = sum(v for k, v in timing.items() if k.startswith("step_"))
    timing["write_ply"] = total_export - stepped - timing["render_video"] - timing["metrics"]
    n = max(len(motion), 1)
    metrics = {k: (float(np.mean(v)) if v else None) for k, v in per_frame.items()}
    metrics["penetration_max"] = float(np.max(per_frame["penetration"])) if per_frame["penetration"] else None
    metrics["units"] = {"penetration": "fraction of hair points with body SDF < 0",
                        "length_error": "mean |l - l0| / l0 over segments",
                        "displacement_from_rigid": "mean point distance / groom bbox diagonal"}
    result.update({
        "outputs": written,
        "gaussians_per_frame": manifest.get("gaussians_per_frame"),
        "seconds": {**{k: round(v, 3) for k, v in timing.items()}, "export_total": round(total_export, 3)},
        "hair_seconds_per_frame": {k: round(v / n, 4) for k, v in hair_parts.items()},
        "metrics": metrics,
        "per_frame": per_frame,
    })
    result["plausibility"], result["warnings"] = _plausibility(hair, plaus, rest_len)
    if progress:
        for w in result["warnings"]:
            print(f"{command}: warning: {w}", file=sys.stderr)
    if describe:
        result = {**describe, **result}
    if finish:
        finish_run(out)
    return result


def write_report(path: str | Path, report: dict, finish: bool = True) -> None:
    """Write report.json; ``finish``: then remove the folder's ``INCOMPLETE`` marker (the run is whole)."""
    write_json(path, report)
    if finish:
        finish_run(Path(path).parent)


def _stages(command: str, enabled: bool):
    from .progress import Stage

    return lambda name: Stage(command, name, enabled)


def _announce(command: str, out: Path, cloud, frames: dict, n: int, sh_degree, *, usd: bool, compress: bool,
              body_gaussians: int, video: bool, video_size: int, first_seconds: float) -> None:
    """Say what the run will write and how long it will take, from the first frame (before it is written)."""
    import shutil
    import sys

    from .progress import format_seconds

    sh = cloud.sh_degree if sh_degree is None else int(sh_degree)
    hair = frames.get("hair")
    points = 0 if hair is None or hair.strands is None else int(np.prod(np.shape(hair.strands)[:2]))
    est = estimate_sequence_size(n, len(cloud), sh, points, usd=usd, compress=compress, body_gaussians=body_gaussians,
                                 video=video, video_size=video_size)
    parts = ", ".join(f"{k} {format_bytes(v)}" for k, v in est.parts.items() if v)
    from tqdm import tqdm  # its write() keeps the progress bar below the text

    say = lambda text: tqdm.write(text, file=sys.stderr)  # noqa: E731
    rate = ("" if n <= 2 else "; the time of a whole frame, writing included, follows after frame 2") if n > 1 else ""
    say(f"{command}: will write {n} frames x {len(cloud):,} Gaussians at SH degree {sh} into {out}: about "
        f"{format_bytes(est.total)} ({parts}); the first frame took {format_seconds(first_seconds)} "
        f"(set-up and compilation included){rate}")
    free = shutil.disk_usage(out).free
    if est.total > free:
        say(f"{command}: warning: {out} has {format_bytes(free)} free, less than the {format_bytes(est.total)} "
            f"this run writes (--sh-degree 0 or --compress write less)")


def _announce_rate(command: str, frame_seconds: float, left: int) -> None:
    """Say how long the rest takes, from the time of one whole frame (step, metrics, video frame, PLY write)."""
    import sys

    from tqdm import tqdm

    from .progress import format_seconds

    tqdm.write(f"{command}: a frame takes {format_seconds(frame_seconds)} here (frame 2, writing included), so "
               f"about {format_seconds(frame_seconds * left)} for the {left} left (the bar shows the rate)",
               file=sys.stderr)


def _training_rms(dynamics) -> tuple[float | None, str | None]:
    """The RMS displacement from rigid (m) of the data a learned Stage I model was trained on, and where it is from."""
    coarse = getattr(dynamics, "coarse", None)
    if getattr(coarse, "displacement_scale", None) is not None:
        return float(coarse.displacement_scale), ("coarse checkpoint meta displacement_scale: RMS displacement from "
                                                  "rigid over its training frames")
    fit = (getattr(dynamics, "meta", None) or {}).get("fit")
    if isinstance(fit, dict) and fit.get("rms_displacement_m"):
        return float(fit["rms_displacement_m"]), ("distilled model meta fit.rms_displacement_m: RMS displacement "
                                                  "from rigid over the frames it was fitted to")
    return None, None


def _plausibility(hair, plaus: dict, rest_len) -> tuple[dict, list[str]]:
    """The report's ``plausibility`` block and its warnings (module docstring)."""
    warnings: list[str] = []
    info: dict = {"rms_displacement_from_rigid_m": [round(v, 5) for v in plaus["rms_m"]]}
    scale, source = _training_rms(hair.dynamics if isinstance(hair, HairLayer) else None)  # learned layers only
    if scale is not None and plaus["rms_m"]:
        train = float(scale)
        ratio = np.asarray(plaus["rms_m"]) / train
        beyond = [int(i) for i in np.flatnonzero(ratio > TRAINING_RANGE_FACTOR)]
        info["training_range"] = {
            "training_rms_m": round(train, 5), "factor": TRAINING_RANGE_FACTOR, "max_ratio": round(float(ratio.max()), 3),
            "frames_beyond": beyond, "source": source}
        if beyond:
            warnings.append(f"the hair left the region its training data covered on {len(beyond)} of {len(ratio)} frames "
                            f"(first {beyond[0]}): RMS displacement from rigid up to {ratio.max():.1f}x the training "
                            f"data's {train * 100:.1f} cm (bound {TRAINING_RANGE_FACTOR:g}x); expect implausible hair "
                            f"there (report.json plausibility)")
    else:
        info["training_range"] = None  # no learned model: no training data to compare with
    if plaus["impossible"]:
        share = np.asarray(plaus["impossible"])
        bad = [int(i) for i in np.flatnonzero(share > 0)]
        info["physical"] = {"rule": "point farther from its rigid position than 2x its arc length from the root",
                            "max_share": round(float(share.max()), 5), "frames": bad}
        if bad:
            warnings.append(f"on {len(bad)} frames (first {bad[0]}) up to {share.max():.1%} of the hair points are "
                            f"farther from their rigid positions than twice their distance along the strand from the "
                            f"root: physically impossible for an inextensible strand (report.json plausibility)")
    return info, warnings
