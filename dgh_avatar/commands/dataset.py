"""``dgh dataset geometry|appearance``: training data (simulated sequences; multi-view renders)."""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from ._args import add_groom_args, add_sim_args, positive_int, print_help_and_fail

# = sorted(dgh_avatar.data.appearance.PRESETS), spelled out so that building the parser imports
# nothing heavy (tests/test_commands.py checks that they agree)
APPEARANCE_PRESETS = ("cpu", "paper", "toy")


def register(sub) -> None:
    d = sub.add_parser("dataset", help="training data: geometry (simulated sequences), appearance (renders)")
    ds = d.add_subparsers(dest="dataset_command", metavar="KIND")
    d.set_defaults(func=print_help_and_fail(d))
    g = ds.add_parser("geometry", help="N simulated sequences of T frames + manifest (resumable, parallel)",
                      description="Write the Stage I geometry dataset: settled groom, then N random head-motion "
                                  "sequences simulated with XPBD, one npz shard each, and manifest.json. "
                                  "Rerunning with the same --out resumes; finished shards are kept.")
    g.add_argument("--preset", default="toy", choices=("toy", "cpu", "paper"),
                   help="toy: 300x16, 4x30 frames (seconds); cpu: 2000x24, 100x100; paper: 150k strands (default toy)")
    add_groom_args(g, None, None)
    g.add_argument("--sequences", type=positive_int, default=None, help="number of sequences (default: preset)")
    g.add_argument("--frames", type=positive_int, default=None, help="frames per sequence (default: preset)")
    g.add_argument("--fps", type=float, default=None, help="frame rate (default 30)")
    g.add_argument("--test-fraction", type=float, default=None, help="share of test sequences (default 0.1)")
    g.add_argument("--first-sequence", type=int, default=None,
                   help="id of the first sequence (default 0). A folder with the same settings and --first-sequence N "
                        "extends an N-sequence dataset with new motions of the same groom (with --test-fraction 0: "
                        "extra training data for `dgh train --extra-data`)")
    g.add_argument("--amplitude", type=float, default=None, help="scale of the random motion ranges (default 1)")
    g.add_argument("--motion-mix", default=None, metavar="KIND=SHARE,...",
                   help="mix head-motion kinds (spline, stop_and_go, shake_stop, nod_stop, slow_turn), e.g. "
                        "spline=0.5,stop_and_go=0.2,shake_stop=0.1,nod_stop=0.1,slow_turn=0.1 (default: random splines only)")
    add_sim_args(g)
    g.add_argument("--workers", type=int, default=1, help="processes simulating sequences at once (default 1)")
    g.add_argument("--out", required=True, help="dataset folder")
    g.add_argument("--resume", dest="resume", action="store_true", default=True,
                   help="continue an interrupted dataset with the same settings (default)")
    g.add_argument("--no-resume", dest="resume", action="store_false", help="start over: delete the folder's shards")
    g.add_argument("--quiet", action="store_true", help="no progress bars")
    g.add_argument("--seed", type=int, default=0, help="seed of the motions, split and toy groom (default 0)")
    g.add_argument("--json", metavar="FILE", help="also write the summary (timings, counts) as JSON")
    g.set_defaults(func=run_geometry, announce=True)  # announce: cli.main prints a stage line before torch loads
    add_appearance_parser(ds)


def add_appearance_parser(dataset_subparsers) -> None:
    """``dgh dataset appearance`` on the ``dataset`` command's subparsers."""
    p = dataset_subparsers.add_parser(
        "appearance", help="multi-view strand renders of moving hair (24 views per frame + test orbit)",
        description="Render the appearance dataset: for each frame of a training motion, 24 views "
                    "(12 ring + 12 random upper-hemisphere cameras) with the strand ground-truth renderer; "
                    "an unseen test motion from a rising orbit (0-45 degrees elevation).")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--preset", default="cpu", choices=APPEARANCE_PRESETS, help="resolution and frame counts: toy 64 px, 3+3 frames; cpu 256 px, 60+40; paper 1024 px, 500+100 "
                        "(default cpu)")
    p.add_argument("--geometry", default=None, help="geometry dataset folder (dgh dataset geometry): render its "
                                                     "train sequences and its first test sequence")
    p.add_argument("--sequence", default=None, help="training sequence npz (from dgh simulate); default: simulate")
    p.add_argument("--test-sequence", default=None, help="test sequence npz (an unseen motion)")
    p.add_argument("--groom", default=None, help="strand file (colours; and the groom to simulate)")
    p.add_argument("--style", default="straight", help="toy groom style when no --groom is given (default straight)")
    p.add_argument("--strands", type=positive_int, default=2000, help="strands of the toy groom (default 2000)")
    p.add_argument("--vertices", type=positive_int, default=24, help="vertices per strand of the toy groom or --groom (default 24)")
    p.add_argument("--body", default=None, help="body npz (BodyModel.save); default: the toy body if available")
    p.add_argument("--body-mode", default="shaded", choices=("shaded", "holdout", "none"),
                   help="the body in the renders: shaded, holdout (occludes, drawn as background) or none (default shaded)")
    p.add_argument("--source", default="sim", choices=("sim", "rigid"), help="how to make sequences when none are given: XPBD simulation or rigid (default sim)")
    p.add_argument("--frame-stride", type=int, default=1, help="simulate this many frames per rendered frame (default 1)")
    p.add_argument("--frames", type=positive_int, default=None, help="training frames to render (default: preset)")
    p.add_argument("--test-frames", type=int, default=None, help="test frames to render (default: preset)")
    p.add_argument("--resolution", type=int, default=None, help="image size (default: preset)")
    p.add_argument("--supersample", type=int, default=None, help="samples per pixel per axis (default: preset)")
    p.add_argument("--overwrite", action="store_true", help="replace a dataset made from other inputs")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--json", metavar="FILE", help="also write the reported numbers as JSON")
    p.set_defaults(func=run_appearance, announce=True)


def _geometry_plan(a, cfg):
    """What ``dgh dataset geometry`` will write: (sequences still to simulate, bytes of one shard
    (exact but for the motion-kind string), per-frame seconds of a previous run in this folder or None)."""
    import dataclasses

    from ..announce import npz_bytes
    from ..data.geometry import shard_name
    from .simulate import sequence_arrays

    root = Path(a.out)
    old = None
    if a.resume and (root / "manifest.json").is_file() and (root / "canonical.npz").is_file():
        try:
            old = json.loads((root / "manifest.json").read_text())
        except (OSError, ValueError):
            old = None
        if not isinstance(old, dict) or old.get("config") != json.loads(json.dumps(cfg.to_dict())):
            old = None  # other settings: the writer refuses the folder (or --no-resume starts over)
    S, V = (old or {}).get("groom", {}).get("num_strands", cfg.num_strands), cfg.num_vertices
    cfg_json = json.dumps(dataclasses.replace(cfg.sim, fps=float(cfg.fps)).to_dict())
    shard = sequence_arrays(cfg.frames, S, V, cfg_json, canonical=False)
    shard.update(seq_id=((), "i8"), seed=((), "i8"), split=((), "<U5"), motion_kind=((), "<U6"))
    todo = cfg.num_sequences if old is None else sum(not (root / shard_name(i)).is_file() for i in cfg.sequence_ids)
    frame_s = None
    settle = (old or {}).get("settle") or {}
    if settle.get("frames") and settle.get("seconds"):
        frame_s = float(settle["seconds"]) / int(settle["frames"])
    return todo, npz_bytes(shard), frame_s, S, V


def run_geometry(a) -> int:
    from ..progress import Stage

    with Stage("dgh dataset geometry", "loading the simulator"):
        from ..announce import announce, env_workers, npz_bytes, say
        from ..data.geometry import preset_config, write_geometry_dataset
        from ..io_utils import write_json
        from ..run_folder import format_bytes
        from ._inputs import sim_config

    mix = None
    if a.motion_mix:
        try:
            mix = {k.strip(): float(v) for k, v in (item.split("=") for item in a.motion_mix.split(",") if item.strip())}
        except ValueError:
            print(f"dgh dataset geometry: error: --motion-mix wants KIND=SHARE,..., got {a.motion_mix!r}", file=sys.stderr)
            return 2
    cfg = preset_config(a.preset, style=a.style, num_strands=a.strands, num_vertices=a.vertices, motion_mix=mix,
                        num_sequences=a.sequences, frames=a.frames, fps=a.fps, seed=a.seed,
                        test_fraction=a.test_fraction, first_sequence=a.first_sequence, motion_amplitude=a.amplitude,
                        groom_path=str(Path(a.groom).resolve()) if a.groom else None, groom_scale=a.groom_scale,
                        body_path=str(Path(a.body).resolve()) if a.body else None)
    cfg.sim = sim_config(a, cfg.sim)
    cfg.sim.validate()
    todo, shard_bytes, old_frame_s, S, V = _geometry_plan(a, cfg)
    parallel = max(1, min(a.workers, todo, env_workers()))
    what = (f"{todo} of {cfg.num_sequences} sequences x {cfg.frames} frames x {S:,} strands x {V} vertices, "
            f"float32, {format_bytes(shard_bytes)} each")

    def on_settled(frame_s: float, canonical: dict) -> None:  # after settling, before the first file
        announce("dgh dataset geometry", a.out, todo * shard_bytes + npz_bytes(canonical),
                 detail=f"{what}, plus canonical.npz and manifest.json", units=todo * max(cfg.frames - 1, 0),
                 unit="frame", unit_seconds=frame_s, parallel=parallel, measured="measured while settling the groom")

    if old_frame_s is not None:  # resumed: nothing is settled, the previous run's settling on this machine times it
        announce("dgh dataset geometry", a.out, todo * shard_bytes, detail=f"{what}; resuming, canonical.npz is kept",
                 units=todo * max(cfg.frames - 1, 0), unit="frame", unit_seconds=old_frame_s, parallel=parallel,
                 measured="measured while this folder's groom was settled")
    else:
        say(f"dgh dataset geometry: voxelizing the body and settling the groom for {a.out} (size and time follow) ...")
    summary = write_geometry_dataset(a.out, cfg, workers=a.workers, resume=a.resume, progress=not a.quiet,
                                     on_settled=on_settled)
    print(f"{a.out}: {summary['sequences']} sequences ({summary['written']} simulated now, {summary['skipped']} "
          f"kept) of {summary['frames']} frames x {summary['strands']} strands x {summary['vertices']} vertices "
          f"in {summary['seconds']:.1f} s")
    write_json(a.json, summary)
    return 0


def _appearance_images(cfg, train_frames: int, test_frames: int) -> int:
    """Images ``write_appearance_dataset`` renders for sequences of these lengths at ``cfg``."""
    n_tr = train_frames if cfg.train_frames <= 0 else min(train_frames, cfg.train_frames)
    n_te = test_frames if cfg.test_frames <= 0 else min(test_frames, cfg.test_frames)
    return n_tr * (cfg.ring_views + cfg.random_views) + n_te * max(1, cfg.test_views_per_frame)


def _announce_appearance(a, cfg, tr, te, colors, body, m_tr, m_te, info) -> None:
    """Render 2 and 4 sample images the way the dataset does (into a temporary folder) and announce
    the images still to render x the measured bytes and seconds per image."""
    import dataclasses

    from ..announce import announce, npz_bytes, sample_cost
    from ..data.appearance import write_appearance_dataset
    from ..progress import Stage

    total = _appearance_images(cfg, len(tr), len(te))
    root = Path(a.out)
    have = 0 if a.overwrite else sum(len(list((root / s / "rgb").glob("*.png"))) for s in ("train", "test")
                                     if (root / s / "rgb").is_dir())
    todo = max(total - have, 0)

    def sample(path: Path, n: int) -> None:  # n - 1 training views of the first frame + 1 test image
        small = dataclasses.replace(cfg, train_frames=1, test_frames=1, ring_views=n - 1, random_views=0)
        write_appearance_dataset(path, tr[:1], te[:1], colors=colors, body=body,
                                 train_motion=None if m_tr is None else m_tr.slice(0, 1),
                                 test_motion=None if m_te is None else m_te.slice(0, 1), config=small,
                                 progress=False, info=info)

    with Stage("dgh dataset appearance", "rendering 2 + 4 sample images to measure the cost of one"):
        cost = sample_cost(sample, ".d", todo, 2, 4)
    seq_bytes = 0
    for pts, motion, wanted in ((tr, m_tr, cfg.train_frames), (te, m_te, cfg.test_frames)):
        n = len(pts) if wanted <= 0 else min(len(pts), wanted)
        arrays = {"points": ((n,) + tuple(pts.shape[1:]), "f4"), "colors": ((pts.shape[1], 3), "f4"),
                  "source_frames": ((n,), "i8")}
        if motion is not None:
            arrays.update(rotvecs=((n, 3), "f8"), translations=((n, 3), "f8"), pivot=((3,), "f8"), fps=((), "f8"))
        seq_bytes += npz_bytes(arrays) if not (root / ("train" if pts is tr else "test") / "sequence.npz").is_file() else 0
    announce("dgh dataset appearance", a.out, int(cost.bytes_per_unit * todo) + seq_bytes,
             detail=f"{todo} of {total} images at {cfg.resolution}^2 x {cfg.supersample}^2 samples, "
                    f"{cost.bytes_per_unit / 1e3:.1f} kB of PNGs each (measured), and the sequences",
             units=todo, unit="image", unit_seconds=cost.seconds_per_unit, measured="measured on 2 sample images")


def run_appearance(a) -> int:
    from ..progress import Stage

    with Stage("dgh dataset appearance", "loading the strand renderer"):
        from ..data.appearance import (_from_geometry, _generate_sequences, _load_sequence, _toy_body, preset_config,
                                       write_appearance_dataset)

    cfg = preset_config(a.preset, resolution=a.resolution, train_frames=a.frames, test_frames=a.test_frames,
                        supersample=a.supersample, seed=a.seed, body_mode=a.body_mode)
    body = None
    if a.body:
        from ..body import BodyModel

        body = BodyModel.load(a.body)
    elif a.body_mode != "none" and not a.geometry:
        body = _toy_body()
    colors = None
    info = {"seed": a.seed}
    if a.geometry:
        tr, te, m_tr, m_te, colors, gbody, ginfo = _from_geometry(a.geometry, cfg.train_frames, cfg.test_frames)
        if body is None and a.body_mode != "none":
            body = gbody  # the body the hair was simulated against
        info.update(ginfo)
    elif a.sequence:
        tr, m_tr = _load_sequence(a.sequence)
        if not a.test_sequence:
            print("dgh dataset appearance: --sequence needs --test-sequence (an unseen motion)", file=sys.stderr)
            return 2
        te, m_te = _load_sequence(a.test_sequence)
        info.update(train_sequence=str(a.sequence), test_sequence=str(a.test_sequence))
        if a.groom:
            from ..adapters.strands import read_strands

            colors = read_strands(a.groom).colors
    else:
        if a.groom:
            from ..adapters.strands import read_strands

            groom = read_strands(a.groom).resample(a.vertices)
        else:
            from ..toy import make_groom

            groom = make_groom(a.style, num_strands=a.strands, num_vertices=a.vertices, seed=a.seed)
        colors = groom.colors
        n_train = max(cfg.train_frames, 1) * max(1, a.frame_stride)
        n_test = max(cfg.test_frames, 1) * max(1, a.frame_stride)
        from ..announce import say

        say(f"dgh dataset appearance: {'simulating' if a.source == 'sim' else 'posing'} {n_train} training + {n_test} "
            f"test frames of {groom.num_strands:,} strands ({a.source}; the bars show the rate) ...")
        tr, te, m_tr, m_te = _generate_sequences(groom, body, n_train, n_test, a.seed, a.source, progress=True)
        info.update(groom=a.groom or f"toy:{a.style}", source=a.source, frame_stride=a.frame_stride)
    _announce_appearance(a, cfg, tr, te, colors, body, m_tr, m_te, info)
    t0 = time.perf_counter()
    mpath = write_appearance_dataset(a.out, tr, te, colors=colors, body=body, train_motion=m_tr, test_motion=m_te,
                                     config=cfg, progress=True, overwrite=a.overwrite, info=info)
    man = json.loads(Path(mpath).read_text())
    res = {"manifest": str(mpath), "preset": cfg.preset, "resolution": cfg.resolution,
           "train_images": man["splits"]["train"]["images"], "test_images": man["splits"]["test"]["images"],
           "rendered_this_run": man.get("rendered_this_run", 0), "seconds": time.perf_counter() - t0,
           "body": man["body"]}
    n = max(res["rendered_this_run"], 1)
    res["seconds_per_image"] = res["seconds"] / n
    print(f"wrote {a.out}: {res['train_images']} train + {res['test_images']} test images "
          f"({cfg.resolution}^2, {res['rendered_this_run']} rendered now, {res['seconds']:.1f} s)")
    if a.json:
        from ..io_utils import atomic_write

        with atomic_write(a.json) as tmp:
            tmp.write_text(json.dumps(res, indent=2))
    return 0
