"""Dynamics table (issue 24): how far hair tips swing past rest after the head stops, and how long they take to settle.

Convention:
    Motions (:data:`MOTIONS`, DESIGN.md section 5 keys): ``nod_stop`` (30 deg nod in 0.4 s, then 2 s
    still), ``shake_stop`` (yaw 40 deg at 2 Hz for 2 s, then 1.5 s still), ``slow_turn`` (60 deg yaw in
    2.5 s, then 1.4 s still); :mod:`dgh_avatar.motion` at 30 fps.
    Methods: ``xpbd`` (the default :class:`~dgh_avatar.sim.HairSimulator`, the reference), ``rigid``
    (XPBD's settled groom attached to the head), ``coarse`` and ``full`` (the learned Stage I models,
    no projection): with a latent model shipped as ``stage1_<groom>_fast.pt``
    (:mod:`dgh_avatar.models.latent`, the SDK default), its quasi-static coarse stage alone and coarse
    + recurrent fine stage through :class:`~dgh_avatar.fast.FastHairDynamics`; otherwise the networks
    through :class:`~dgh_avatar.dynamics.HairDynamics`. The report's ``model`` says which.
    Tips: the 20 strands whose tips reach farthest from their roots in XPBD's settled groom (the
    same strands for every method), in the head frame (``pose.apply_inverse``), so that the head's
    own motion is removed and only the hair's lag and swing remain.
    Definitions, per tip, with ``s`` the stop frame (the first frame from which the head pose never
    changes again) and ``r`` the tip's final rest position (the mean of its last ``rest_frames``
    head-frame positions):
    - overshoot: ``max(0, max_{t >= s} (p_t - r) . u)`` with ``u = (r - p_s) / |r - p_s|``, the direction
      in which the tip still had to go when the head stopped: how far it travels past its rest
      position (0 for a tip that creeps to rest); where ``|r - p_s| < 1e-9`` m, ``max_{t >= s} |p_t - r|``.
    - settling time: ``(f - s) / fps`` with ``f`` the first frame ``>= s`` from which ``|p_t - r| < band``
      (default 2 mm) at every later frame.
    ``overshoot_mm`` and ``settle_s`` are means over the tips; ``l2`` is the mean per-point distance
    to XPBD over all frames and strands in units of the groom's bounding-box diagonal
    (:func:`dgh_avatar.metrics.l2_error`; 0 for XPBD itself).
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Callable, Literal, NamedTuple, Sequence

import numpy as np

from ..metrics import UNITS, bbox_diagonal, l2_error
from ..motion import DEFAULT_PIVOT, HeadMotion, nod_stop, shake_stop, slow_turn

DynamicsMotion = Literal["nod_stop", "shake_stop", "slow_turn"]
MOTIONS: dict[str, Callable[..., HeadMotion]] = {
    "nod_stop": lambda fps=30.0, pivot=DEFAULT_PIVOT: nod_stop(int(2.5 * fps) + 1, fps, 30.0, 0.4, 0.1, pivot),
    "shake_stop": lambda fps=30.0, pivot=DEFAULT_PIVOT: shake_stop(int(3.5 * fps) + 1, fps, 40.0, 2.0, 2.0, 0.0, pivot),
    "slow_turn": lambda fps=30.0, pivot=DEFAULT_PIVOT: slow_turn(int(4.0 * fps) + 1, fps, 60.0, 2.5, 0.1, pivot),
}
METHODS = ("xpbd", "rigid", "coarse", "full")


class StopMetrics(NamedTuple):
    """Per-tip results of :func:`stop_metrics` (arrays ``[n]``) and the stop frame."""

    overshoot: np.ndarray  # [n] metres
    settle: np.ndarray  # [n] seconds
    settled: np.ndarray  # [n] bool: the tip entered the band before the last frame
    stop: int


def stop_frame(motion: HeadMotion, tol: float = 1e-9) -> int:
    """The first frame from which the head pose (rotation and translation) never changes again."""
    M = motion.matrices()
    moving = np.abs(np.diff(M, axis=0)).max((1, 2)) > tol  # [T-1]
    idx = np.nonzero(moving)[0]
    return int(idx[-1] + 1) if idx.size else 0


def farthest_strands(settled: np.ndarray, n: int = 20) -> np.ndarray:
    """Indices of the ``n`` strands whose tips lie farthest from their roots (``settled [S, V, 3]``)."""
    reach = np.linalg.norm(np.asarray(settled)[:, -1] - np.asarray(settled)[:, 0], axis=-1)
    return np.sort(np.argsort(-reach, kind="stable")[: min(n, len(reach))])


def head_frame(positions: np.ndarray, motion: HeadMotion) -> np.ndarray:
    """World positions ``[T, ..., 3]`` -> the head frame of each frame's pose ``[T, ..., 3]`` (float64)."""
    P = np.asarray(positions, np.float64)
    if P.shape[0] != len(motion):
        raise ValueError(f"head_frame: {P.shape[0]} frames of positions for a {len(motion)}-frame motion")
    return np.stack([motion[t].apply_inverse(P[t]) for t in range(len(motion))])


def stop_metrics(tips: np.ndarray, stop: int, fps: float, band: float = 0.002, rest_frames: int = 5) -> StopMetrics:
    """Overshoot and settling time of head-frame tip trajectories ``tips [T, n, 3]`` after frame ``stop``
    (definitions in the module docstring)."""
    P = np.asarray(tips, np.float64)
    if P.ndim != 3 or P.shape[-1] != 3:
        raise ValueError(f"stop_metrics: tips must be [T, n, 3], got {list(P.shape)}")
    T = P.shape[0]
    if not 0 <= stop < T - 1:
        raise ValueError(f"stop_metrics: stop frame {stop} leaves no frames after it (T = {T})")
    if not (band > 0 and fps > 0 and rest_frames >= 1):
        raise ValueError("stop_metrics: band, fps and rest_frames must be positive")
    rest = P[-min(rest_frames, T - stop):].mean(0)  # [n, 3]
    after = P[stop:] - rest  # [T-s, n, 3]
    d0 = rest - P[stop]
    n0 = np.linalg.norm(d0, axis=-1)
    u = d0 / np.maximum(n0, 1e-300)[:, None]
    past = np.maximum((after * u).sum(-1).max(0), 0.0)
    dist = np.linalg.norm(after, axis=-1)  # [T-s, n]
    overshoot = np.where(n0 > 1e-9, past, dist.max(0))
    outside = dist >= band
    last_out = np.where(outside.any(0), (T - stop - 1) - np.argmax(outside[::-1], axis=0), -1)  # [n]
    settled = last_out < (T - stop - 1)
    settle = (last_out + 1) / float(fps)
    return StopMetrics(overshoot, settle, settled, stop)


def evaluate_motion(sequences: dict[str, np.ndarray], motion: HeadMotion, strands: np.ndarray, diag: float,
                    reference: str = "xpbd", band: float = 0.002) -> dict:
    """Table row per method for one motion. ``sequences``: method -> world positions ``[T, S, V, 3]``;
    ``strands``: indices of the tips to measure; ``diag``: the groom's bounding-box diagonal (L2 units)."""
    s = stop_frame(motion)
    out = {"stop_frame": s, "stop_s": s / motion.fps, "frames": len(motion), "methods": {}, "curves": {}}
    ref = sequences.get(reference)
    for name, P in sequences.items():
        tips = head_frame(np.asarray(P)[:, strands, -1], motion)
        m = stop_metrics(tips, s, motion.fps, band)
        row = {"l2": float(l2_error(P, ref, diag)) if ref is not None else None,
               "overshoot_mm": float(m.overshoot.mean() * 1e3), "settle_s": float(m.settle.mean()),
               "unsettled_tips": int((~m.settled).sum())}
        out["methods"][name] = row
        rest = tips[-5:].mean(0)
        out["curves"][name] = (np.linalg.norm(tips - rest, axis=-1).mean(1) * 1e3).tolist()  # mm per frame
    return out


def shipped_latent(coarse_ckpt) -> str | None:
    """The latent model shipped beside a coarse checkpoint (``stage1_<groom>_fast.pt`` holding a
    :mod:`dgh_avatar.models.latent` model), else None."""
    from ..fast import fast_checkpoint_for, load_fast_checkpoint
    from ..models.latent import FORMAT

    p = fast_checkpoint_for(coarse_ckpt)
    return str(p) if p.is_file() and load_fast_checkpoint(p).get("format") == FORMAT else None


def simulate_methods(style: str, motions: Sequence[str] = tuple(MOTIONS), methods: Sequence[str] = METHODS,
                     coarse_ckpt: str | None = None, fine_ckpt: str | None = None, progress: bool = False,
                     latent_ckpt: str | None = None) -> dict:
    """Run every method on every motion for a shipped groom ``style`` (checkpoints default to the
    package's: its latent model where one ships, else its networks; ``coarse_ckpt`` chooses the
    networks, ``latent_ckpt`` a latent model file). Returns ``{"style", "strands", "diag", "model",
    "seconds", "motions": {name: evaluate_motion(...)}}``."""
    from ..dynamics import HairDynamics, default_body
    from ..pretrained import checkpoint_paths
    from ..sim import HairSimulator, SimConfig, rigid_sequence
    from ..toy import make_groom

    paths = checkpoint_paths(style)
    latent = latent_ckpt if latent_ckpt is not None else (None if coarse_ckpt else shipped_latent(paths.coarse))
    coarse_ckpt = coarse_ckpt or str(paths.coarse)
    fine_ckpt = fine_ckpt or (str(paths.fine) if paths.fine else None)
    body = default_body()
    if latent:
        from ..fast import FastHairDynamics

        dyn_c = FastHairDynamics.from_checkpoint(latent, collider=body, projection="none", use_fine=False)
    else:
        dyn_c = HairDynamics.from_checkpoints(coarse_ckpt, None, collider=body)
    meta = dyn_c.meta if hasattr(dyn_c, "meta") else {}
    # a compacted latent model keeps every n-th strand of its training groom as a guide: XPBD runs the
    # whole groom, the model animates it through its guides (the guides' own strands move exactly)
    every = int(meta.get("guides_every", 1)) if latent else 1
    S = int(dyn_c.num_strands) * every
    V = int(np.asarray(dyn_c.canonical).shape[1]) if hasattr(dyn_c, "canonical") else 24
    groom = make_groom(style, S, V)
    sim = HairSimulator(groom, body, SimConfig())
    t0 = time.perf_counter()
    settled = sim.settle()
    learned_canon = np.asarray(dyn_c.canonical)
    if every > 1:
        guide_roots = settled[::every][:len(learned_canon), 0]
        if guide_roots.shape != learned_canon[:, 0].shape or np.abs(learned_canon[:, 0] - guide_roots).max() > 1e-4:
            raise ValueError(f"{latent}: its guides' roots are not every {every}th strand of make_groom({style!r}, {S}, {V})")
        dyn_c.set_groom(settled)
        learned_canon = settled
    if learned_canon.shape != settled.shape or np.abs(learned_canon[:, 0] - settled[:, 0]).max() > 1e-4:
        raise ValueError(f"{coarse_ckpt}: its groom's roots differ from make_groom({style!r}, {S}, {V}): "
                         "the tips could not be matched strand by strand")
    strands = farthest_strands(settled)
    diag = float(meta.get("bbox_diagonal") or bbox_diagonal(settled))
    if latent:
        dyn_f = (FastHairDynamics.from_checkpoint(latent, groom=settled, collider=body, projection="none")
                 if "full" in methods else None)
        ckpts = {"latent": str(latent)}
    else:
        dyn_f = HairDynamics.from_checkpoints(coarse_ckpt, fine_ckpt, collider=body) if ("full" in methods and fine_ckpt) else None
        ckpts = {"coarse": coarse_ckpt, "fine": fine_ckpt}
    out = {"style": style, "strands": S, "vertices": V, "diag": diag, "tips": strands.tolist(),
           "model": "latent" if latent else "networks", "checkpoints": ckpts, "sim_config": sim.config.to_dict(), "motions": {}}
    for mname in motions:
        motion = MOTIONS[mname](30.0, sim.pivot)
        seqs = {}
        if "xpbd" in methods:
            seqs["xpbd"] = sim.simulate(motion, progress=progress, settled=settled, desc=f"xpbd {mname}").positions
        if "rigid" in methods:
            seqs["rigid"] = rigid_sequence(settled, motion)
        if "coarse" in methods:
            dyn_c.reset()
            seqs["coarse"] = dyn_c.run(motion, progress=progress)
        if dyn_f is not None:
            dyn_f.reset()
            seqs["full"] = dyn_f.run(motion, progress=progress)
        out["motions"][mname] = evaluate_motion(seqs, motion, strands, diag)
    out["seconds"] = time.perf_counter() - t0
    return out


def dynamics_report(styles: Sequence[str], motions: Sequence[str] = tuple(MOTIONS), methods: Sequence[str] = METHODS,
                    progress: bool = False) -> dict:
    """The dynamics table over grooms: ``{"units", "grooms": {style: ...}, "motions": {MOTION: {"methods":
    {NAME: {"l2", "overshoot_mm", "settle_s"}}}}}`` (the top-level ``motions`` averages the grooms)."""
    grooms = {s: simulate_methods(s, motions, methods, progress=progress) for s in styles}
    table: dict = {}
    for mname in motions:
        rows = {}
        for meth in methods:
            vals = [g["motions"][mname]["methods"][meth] for g in grooms.values() if meth in g["motions"][mname]["methods"]]
            if not vals:
                continue
            rows[meth] = {k: float(np.mean([v[k] for v in vals])) for k in ("l2", "overshoot_mm", "settle_s")}
        table[mname] = {"methods": rows}
    units = dict(UNITS) if isinstance(UNITS, dict) else {}
    units.update({"overshoot_mm": "mm, mean over the 20 farthest-reaching tips, head frame, past rest after the stop",
                  "settle_s": "s after the head stops until the tip stays within 2 mm of rest",
                  "l2": "mean per-point distance to XPBD / groom bounding-box diagonal"})
    return {"units": units, "motions": table, "grooms": grooms}


def markdown_table(report: dict) -> str:
    lines = ["| motion | method | L2 | overshoot (mm) | settling (s) |", "|---|---|---|---|---|"]
    for mname, m in report["motions"].items():
        for meth, r in m["methods"].items():
            lines.append(f"| {mname} | {meth} | {r['l2']:.4f} | {r['overshoot_mm']:.1f} | {r['settle_s']:.2f} |")
    return "\n".join(lines) + "\n"


def write_dynamics_report(report: dict, json_path: str | os.PathLike, plot_dir: str | os.PathLike | None = None) -> dict[str, str]:
    """JSON (atomic), a Markdown table beside it, and one PNG per motion (mean tip distance from rest, mm)."""
    from ..io_utils import atomic_write
    from ..plotting import line_plot

    json_path = Path(json_path)
    json_path.parent.mkdir(parents=True, exist_ok=True)
    plot_dir = Path(plot_dir) if plot_dir else json_path.parent
    plot_dir.mkdir(parents=True, exist_ok=True)
    with atomic_write(json_path) as tmp:
        tmp.write_text(json.dumps(report, indent=2))
    md = json_path.with_suffix(".md")
    with atomic_write(md) as tmp:
        tmp.write_text(markdown_table(report))
    paths = {"json": str(json_path), "markdown": str(md)}
    for mname in report["motions"]:
        series = {}
        for style, g in report["grooms"].items():
            for meth, c in g["motions"][mname]["curves"].items():
                series[f"{style} {meth}"] = (np.arange(len(c)) / 30.0, np.asarray(c))
        p = plot_dir / f"dynamics_{mname}.png"
        line_plot(series, p, title=f"{mname}: mean tip distance from rest (head frame)", xlabel="time (s)",
                  ylabel="mm")
        paths[mname] = str(p)
    return paths
