"""``dgh fit``: avatar PLY + groom file -> a trained hair-layer folder (every stage resumable)."""
from __future__ import annotations

from ._args import add_run_options, positive_int, triple


def register(sub) -> None:
    p = sub.add_parser("fit", help="avatar PLY + groom file -> a trained hair-layer folder (dgh animate --hair DIR); "
                                   "rerun the same command to resume")
    add_run_options(p)
    p.add_argument("--avatar", required=True, metavar="PLY", help="the avatar's 3DGS PLY (any frame and units; see --up ...)")
    p.add_argument("--groom", required=True, metavar="FILE",
                   help="strand file: .hair .data .bin strand-PLY .npz .usda/.usdc/.usd (.abc with alembic3d)")
    p.add_argument("--out", required=True, metavar="DIR", help="the model folder (work/ inside holds every stage's outputs)")
    p.add_argument("--preset", default="quick", choices=("quick", "cpu", "paper", "tiny"),
                   help="sizes: quick (300 guides x 16, 24 motions, minutes on 2 cores), cpu (the shipped models' "
                        "sizes, hours), paper (GPU), tiny (tests, seconds) (default quick)")
    p.add_argument("--up", default=None, help="the avatar file's up axis: +x -x +y -y +z -z (default: estimated)")
    p.add_argument("--front", default=None, help="the avatar file's facing axis: +x -x +y -y +z -z (default: estimated)")
    p.add_argument("--scale", type=float, default=None, help="avatar file units to metres (default: estimated)")
    p.add_argument("--pivot", type=triple, default=None,
                   help="the neck joint x,y,z in the avatar file's coordinates (default: estimated)")
    p.add_argument("--groom-scale", type=float, default=1.0, help="groom file units to metres (0.001 for mm; default 1)")
    p.add_argument("--groom-up", default=None, help="the groom file's up axis: +x -x +y -y +z -z (default +y)")
    p.add_argument("--keep-baked-hair", action="store_true",
                   help="keep the avatar's own hair Gaussians where the new groom goes (default: removed)")
    p.add_argument("--nproc", type=positive_int, default=1,
                   help="processes for the coarse and fine training stages, started with torch.distributed.run "
                        "(gloo, CPU; one thread each); part of the fit's settings: a resume takes the same count "
                        "(default 1: in this process)")
    p.add_argument("--plan", action="store_true", help="print the plan (stages, sizes, estimated time) and stop (default: run)")
    p.set_defaults(func=run_fit_command)


def run_fit_command(a) -> int:
    from ..fit import FitConfig, FitRun, run_fit
    from ..io_utils import write_json

    if a.threads:
        from ..threads import set_threads

        set_threads(a.threads)
    cfg = FitConfig(a.avatar, a.groom, a.out, preset=a.preset, seed=a.seed, up=a.up, front=a.front, scale=a.scale,
                    pivot=None if a.pivot is None else tuple(a.pivot), groom_scale=a.groom_scale, groom_up=a.groom_up,
                    keep_baked_hair=a.keep_baked_hair, nproc=a.nproc)
    if a.plan:
        run = FitRun(cfg)
        run.check_folder()
        print(run.plan_text())
        return 0
    report = run_fit(cfg, progress=not a.quiet, message=lambda s: print(s, flush=True))
    ev = report.get("eval") or {}
    if ev:
        print(f"held-out L2: {ev['best']} {ev['best_over_rigid']:.2f}x rigid ({ev['units']})")
    print(f"wrote {a.out}: dgh animate --hair {a.out} --out FRAMES, or load_hair_layer({str(a.out)!r})")
    write_json(a.json, report)
    return 0
