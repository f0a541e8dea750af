"""``dgh simulate`` and ``dgh dataset geometry`` (plus ``dataset appearance`` when that module exists).

:func:`register` adds the commands to the ``dgh`` parser; handlers import the heavy modules
themselves, so ``dgh --help`` stays fast.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


from ..cli_args import positive_int
from ..io_utils import write_json as _write_json


def _groom(a):
    if a.groom:
        from dgh_avatar.adapters.strands import read_strands  # lazy: the adapters import the core

        g = read_strands(a.groom, scale=a.groom_scale) if a.groom_scale != 1.0 else read_strands(a.groom)
        if a.strands and g.num_strands > a.strands:
            import numpy as np

            g = g.select(np.linspace(0, g.num_strands - 1, a.strands).round().astype(int))
        return g.resample(a.vertices)
    from ..toy import make_groom

    return make_groom(a.style, a.strands, a.vertices, seed=a.seed)


def _body(path: str | None):
    if path:
        from ..body import BodyModel

        return BodyModel.load(path)
    from ..toy import toy_body

    return toy_body()


def _motion(a):
    from ..motion import HeadMotion, random_motion

    if a.motion:
        p = Path(a.motion)
        if p.suffix.lower() == ".bvh":
            from dgh_avatar.adapters.bvh import read_bvh_head_motion

            return read_bvh_head_motion(p, fps=a.fps)
        return HeadMotion.load(p)
    return random_motion(a.frames, fps=a.fps, seed=a.seed, amplitude=a.amplitude)


def _sim_config(a, base=None):
    from .config import SimConfig

    cfg = base or SimConfig()
    changes = {k: v for k, v in (("substeps", a.substeps), ("bend_stiffness", a.bend_stiffness),
                                 ("damping", a.damping), ("friction", a.friction)) if v is not None}
    return cfg.replace(**changes) if changes else cfg


# ---------------------------------------------------------------------- preview
def render_strands_preview(positions, path: str | Path, body=None, motion=None, size: int = 320,
                           fps: float = 30.0, max_strands: int = 600) -> Path:
    """Orthographic line drawing of strands, front (x-y) and side (z-y) views side by side.

    positions: [T, S, V, 3]. ``.png`` draws 4 frames (first, two middle, last) in a row;
    ``.mp4`` / ``.gif`` every frame. The body's (posed) vertices are drawn as grey dots."""
    import numpy as np
    from PIL import Image, ImageDraw

    P = np.asarray(positions, np.float32)
    T, S = P.shape[:2]
    sel = np.linspace(0, S - 1, min(S, max_strands)).round().astype(int)
    lo = P[:, sel].reshape(-1, 3).min(0)
    hi = P[:, sel].reshape(-1, 3).max(0)
    bv = None
    if body is not None:
        bv = np.asarray(body.vertices, np.float32)[:: max(1, len(body.vertices) // 3000)]
        lo = np.minimum(lo, np.maximum(bv.min(0), lo - 0.3))
        hi = np.maximum(hi, bv.max(0))
    c = (lo + hi) / 2
    half = float((hi - lo).max()) / 2 * 1.08 + 1e-6

    def view(t: int) -> Image.Image:
        img = Image.new("RGB", (2 * size, size), (250, 250, 250))
        d = ImageDraw.Draw(img)
        for k, (ax, flip) in enumerate(((0, 1.0), (2, -1.0))):  # front: x right; side: -z right (face left)
            def proj(p):
                u = (flip * (p[..., ax] - c[ax]) / half * 0.5 + 0.5) * size + k * size
                v = (0.5 - (p[..., 1] - c[1]) / half * 0.5) * size
                return u, v

            if bv is not None:
                pts = bv
                if motion is not None and hasattr(body, "posed_vertices"):
                    pts = np.asarray(body.posed_vertices(motion[min(t, len(motion) - 1)]))[:: max(1, len(body.vertices) // 3000)]
                u, v = proj(pts)
                for x, y in zip(u, v):
                    d.point((float(x), float(y)), fill=(190, 190, 190))
            u, v = proj(P[t, sel])
            for s in range(len(sel)):
                d.line(list(zip(u[s].tolist(), v[s].tolist())), fill=(90, 55, 25), width=1)
        d.text((4, 4), f"frame {t}", fill=(0, 0, 0))
        return img

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".png":
        frames = sorted({0, T // 3, (2 * T) // 3, T - 1})
        imgs = [view(t) for t in frames]
        sheet = Image.new("RGB", (imgs[0].width, imgs[0].height * len(imgs)), (255, 255, 255))
        for i, im in enumerate(imgs):
            sheet.paste(im, (0, i * im.height))
        sheet.save(path)
    elif path.suffix.lower() in (".mp4", ".gif"):
        import imageio

        imageio.mimsave(path, [np.asarray(view(t)) for t in range(T)], fps=fps) if path.suffix.lower() == ".mp4" \
            else imageio.mimsave(path, [np.asarray(view(t)) for t in range(T)], duration=1.0 / fps)
    else:
        raise ValueError(f"--preview {path}: use .png, .mp4 or .gif")
    return path


# ---------------------------------------------------------------------- handlers
def cmd_simulate(a) -> int:
    import time

    import numpy as np

    from .collider import BodyCollider
    from .simulator import HairSimulator

    t0 = time.perf_counter()
    groom = _groom(a)
    body = _body(a.body)
    motion = _motion(a)
    collider = BodyCollider.from_body(body, voxel_size=a.voxel_size)
    t_col = time.perf_counter() - t0
    sim = HairSimulator(groom, collider, _sim_config(a))
    progress = not a.quiet
    t1 = time.perf_counter()
    settled = None
    if not a.no_settle:
        settled = sim.settle(frames=a.settle_frames, progress=progress)
    t_settle = time.perf_counter() - t1
    res = sim.simulate(motion, progress=progress, settled=settled if settled is not None else groom.points)
    out = Path(a.out)
    arrays = res.to_arrays()
    arrays["canonical"] = groom.points.astype(np.float32)
    from ..io_utils import atomic_write

    with atomic_write(out) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
    P = res.positions
    rest = sim.rest_len[None].astype(np.float32)
    L = np.linalg.norm(np.diff(P, axis=2), axis=-1)
    len_err = float(np.max(np.abs(L - rest) / np.maximum(rest, 1e-9)))
    sd = np.stack([collider.sdf(P[t][:, 2:], motion[t]) for t in range(len(motion))])
    frames = max(len(motion) - 1, 1)
    report = {
        "out": str(out), "frames": len(motion), "fps": float(motion.fps), "strands": int(groom.num_strands),
        "vertices": int(P.shape[2]), "substeps": int(sim.config.substeps),
        "collider_seconds": t_col, "settle_seconds": t_settle, "settle_frames": int(getattr(sim, "settle_frames_used", 0)),
        "simulate_seconds": res.seconds, "frames_per_second": frames / max(res.seconds, 1e-9),
        "max_length_error": len_err, "min_body_sdf": float(sd.min()),
        "penetration": float((sd < 0).mean()), "units": {"length": "m", "penetration": "share of non-root vertices with body SDF < 0"},
    }
    if a.preview:
        report["preview"] = str(render_strands_preview(P, a.preview, body=body, motion=motion, fps=motion.fps))
    print(f"wrote {out}: {len(motion)} frames x {groom.num_strands} strands x {P.shape[2]} vertices, "
          f"{report['frames_per_second']:.1f} simulated frames/s, max length error {len_err:.2e}, "
          f"penetration {report['penetration']:.2e}")
    _write_json(a.json, report)
    return 0


def cmd_dataset_geometry(a) -> int:
    from ..data.geometry import preset_config, write_geometry_dataset

    cfg = preset_config(a.preset, style=a.style, num_strands=a.strands, num_vertices=a.vertices,
                        num_sequences=a.sequences, frames=a.frames, fps=a.fps, seed=a.seed,
                        test_fraction=a.test_fraction, first_sequence=a.first_sequence, motion_amplitude=a.amplitude,
                        groom_path=str(Path(a.groom).resolve()) if a.groom else None, groom_scale=a.groom_scale,
                        body_path=str(Path(a.body).resolve()) if a.body else None)
    cfg.sim = _sim_config(a, cfg.sim)
    cfg.sim.validate()
    summary = write_geometry_dataset(a.out, cfg, workers=a.workers, resume=a.resume, progress=not a.quiet)
    print(f"{a.out}: {summary['sequences']} sequences ({summary['written']} simulated now, {summary['skipped']} "
          f"kept) of {summary['frames']} frames x {summary['strands']} strands x {summary['vertices']} vertices "
          f"in {summary['seconds']:.1f} s")
    _write_json(a.json, summary)
    return 0


# ---------------------------------------------------------------------- parsers
def _sim_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("simulation (defaults: SimConfig)")
    g.add_argument("--substeps", type=int, default=None, help="XPBD substeps per frame (default 16)")
    g.add_argument("--bend-stiffness", type=float, default=None, help="EI / rho in m^4/s^2 (default 2e-3)")
    g.add_argument("--damping", type=float, default=None, help="air drag 1/s (default 1.2)")
    g.add_argument("--friction", type=float, default=None, help="hair-body friction coefficient (default 0.3)")


def _groom_args(p: argparse.ArgumentParser, strands: int, vertices: int) -> None:
    p.add_argument("--groom", default=None, help="strand file (.npz .hair .data .bin .ply); default: a toy groom")
    p.add_argument("--groom-scale", type=float, default=1.0, help="unit scale of the strand file (0.001: mm -> m)")
    p.add_argument("--style", default="straight", help="toy groom style: straight, short, wavy, curly, ponytail")
    p.add_argument("--strands", type=positive_int, default=strands, help=f"strands (toy groom; a file is subsampled to at most this; default {strands})")
    p.add_argument("--vertices", type=positive_int, default=vertices, help=f"vertices per strand (resampled; default {vertices})")
    p.add_argument("--body", default=None, help="body npz (BodyModel.save); default: the toy body")


def register(subparsers) -> None:
    """Add ``simulate`` and ``dataset {geometry[, appearance]}`` to the ``dgh`` parser."""
    s = subparsers.add_parser("simulate", help="XPBD: groom + body + head motion -> strand sequence (npz)",
                              description="Simulate hair strands with XPBD driven by head motion, colliding "
                                          "with the body. Writes positions [T,S,V,3], head poses and matrices.")
    _groom_args(s, 1000, 24)
    s.add_argument("--motion", default=None, help="head motion npz (dgh motion make) or BVH; default: random")
    s.add_argument("--frames", type=positive_int, default=100, help="frames of the random motion (default 100)")
    s.add_argument("--fps", type=float, default=30.0)
    s.add_argument("--amplitude", type=float, default=1.0, help="scale of the random motion's rotation ranges")
    s.add_argument("--voxel-size", type=float, default=0.004, help="collider SDF voxel size in metres (default 0.004)")
    s.add_argument("--no-settle", action="store_true", help="start from the canonical groom instead of the settled one")
    s.add_argument("--settle-frames", type=int, default=None, help="maximum settling frames (default 200)")
    _sim_args(s)
    s.add_argument("--out", required=True, help="sequence npz to write")
    s.add_argument("--preview", default=None, metavar="FILE", help="strand drawing: .png (4 frames) or .mp4/.gif")
    s.add_argument("--quiet", action="store_true", help="no progress bars")
    s.add_argument("--seed", type=int, default=0, help="random seed (motion, toy groom; default 0)")
    s.add_argument("--json", metavar="FILE", help="also write the reported numbers as JSON")
    s.set_defaults(func=cmd_simulate)

    d = subparsers.add_parser("dataset", help="training data: geometry (simulated sequences), appearance (renders)")
    ds = d.add_subparsers(dest="dataset_command", metavar="KIND")
    d.set_defaults(func=lambda a: (d.print_help(), 2)[1])
    g = ds.add_parser("geometry", help="N simulated sequences of T frames + manifest (resumable, parallel)",
                      description="Write the Stage I geometry dataset: settled groom, then N random head-motion "
                                  "sequences simulated with XPBD, one npz shard each, and manifest.json. "
                                  "Rerunning with the same --out resumes; finished shards are kept.")
    g.add_argument("--preset", default="toy", choices=("toy", "cpu", "paper"),
                   help="toy: 300x16, 4x30 frames (seconds); cpu: 2000x24, 100x100; paper: 150k strands")
    _groom_args(g, None, None)
    g.add_argument("--sequences", type=positive_int, default=None, help="number of sequences (default: preset)")
    g.add_argument("--frames", type=positive_int, default=None, help="frames per sequence (default: preset)")
    g.add_argument("--fps", type=float, default=None, help="frame rate (default 30)")
    g.add_argument("--test-fraction", type=float, default=None, help="share of test sequences (default 0.1)")
    g.add_argument("--first-sequence", type=int, default=None,
                   help="id of the first sequence (default 0). A folder with the same settings and --first-sequence N "
                        "extends an N-sequence dataset with new motions of the same groom (with --test-fraction 0: "
                        "extra training data for `dgh train --extra-data`)")
    g.add_argument("--amplitude", type=float, default=None, help="scale of the random motion ranges (default 1)")
    _sim_args(g)
    g.add_argument("--workers", type=int, default=1, help="processes simulating sequences at once (default 1)")
    g.add_argument("--out", required=True, help="dataset folder")
    g.add_argument("--resume", dest="resume", action="store_true", default=True,
                   help="continue an interrupted dataset with the same settings (default)")
    g.add_argument("--no-resume", dest="resume", action="store_false", help="start over: delete the folder's shards")
    g.add_argument("--quiet", action="store_true", help="no progress bars")
    g.add_argument("--seed", type=int, default=0, help="seed of the motions, split and toy groom (default 0)")
    g.add_argument("--json", metavar="FILE", help="also write the summary (timings, counts) as JSON")
    g.set_defaults(func=cmd_dataset_geometry)
    try:
        from ..data.appearance import add_appearance_parser
    except ImportError:
        return
    add_appearance_parser(ds)


def main(argv: list[str] | None = None) -> int:  # pragma: no cover - for `python -m dgh_avatar.sim.cli`
    p = argparse.ArgumentParser(prog="dgh-sim")
    register(p.add_subparsers(dest="command", metavar="COMMAND"))
    a = p.parse_args(argv)
    if not getattr(a, "func", None):
        p.print_help()
        return 2
    return int(a.func(a) or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
