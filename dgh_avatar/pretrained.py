"""The checkpoints shipped in the package, and ready-made hair layers / avatars built from them.

Files live in ``dgh_avatar/checkpoints/`` (made by committed scripts; see ``stage1_record.json`` and
``appearance_record.json`` there for how):

    stage1_<groom>_coarse.pt   Stage I coarse model (carries the canonical training groom)
    stage1_<groom>_fine.pt     Stage I fine model
    stage1_<groom>_fast.pt     the SDK's default Stage I path (:class:`~dgh_avatar.fast.FastHairDynamics`):
                               since session 17 the latent dynamical system of
                               :mod:`dgh_avatar.models.latent` (quasi-static coarse + recurrent fine stage,
                               trained on the v2 simulator's data by ``scripts/train_latent_stage1.py``)
    appearance_<groom>.pt      Stage II appearance model (optional)

``<groom>`` is the toy groom style they were trained on (``straight``, ``ponytail``). They were
trained on the toy avatar's body (:func:`dgh_avatar.toy.toy_body`) in the canonical frame of
DESIGN.md section 4; for another avatar the body proxy changes (pass ``collider=``) but the groom and
head placement must stay close to the training groom's.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Literal, NamedTuple

import numpy as np

from .deprecation import renamed_keyword
from .errors import DGHError

CHECKPOINT_DIR = Path(__file__).resolve().parent / "checkpoints"
Model = Literal["auto", "learned", "rigid", "coarse", "xpbd"]  # the last two: model folders only


class PretrainedError(FileNotFoundError, DGHError):
    pass


class PretrainedPaths(NamedTuple):
    coarse: Path
    fine: Path | None
    appearance: Path | None


def checkpoint_dir() -> Path:
    """``$DGH_CHECKPOINTS`` when set (for your own trainings), else the package's folder."""
    env = os.environ.get("DGH_CHECKPOINTS")
    return Path(env) if env else CHECKPOINT_DIR


def available() -> dict[str, PretrainedPaths]:
    """Groom styles that have at least a coarse Stage I checkpoint."""
    d = checkpoint_dir()
    out = {}
    for c in sorted(d.glob("stage1_*_coarse.pt")):
        style = c.name[len("stage1_"):-len("_coarse.pt")]
        f = d / f"stage1_{style}_fine.pt"
        a = d / f"appearance_{style}.pt"
        out[style] = PretrainedPaths(c, f if f.exists() else None, a if a.exists() else None)
    return out


def checkpoint_paths(style: str = "straight") -> PretrainedPaths:
    found = available()
    if style not in found:
        have = ", ".join(found) or "none"
        raise PretrainedError(f"no shipped Stage I checkpoint for groom {style!r} in {checkpoint_dir()} (available: {have}); "
                              "train one with scripts/train_stage1_cpu.sh, or use the rigid hair model")
    return found[style]


class HairModel(NamedTuple):
    """A model folder written by ``dgh fit`` (:mod:`dgh_avatar.fit`), read by :func:`load_hair_model`."""

    root: Path
    manifest: dict
    coarse: Path
    fine: Path
    appearance: Path | None
    canonical: np.ndarray  # [D, V, 3] rendered groom, gravity-free, head frame
    settled: np.ndarray  # [D, V, 3] the same hanging at rest (what the learned layer renders from)
    guides: np.ndarray  # [S] indices of the simulated / learned strands in ``canonical``
    settled_guides: np.ndarray  # [S, V, 3]
    colors: np.ndarray  # [D, 3]
    collider: object  # dgh_avatar.sim.BodyCollider: the voxelized avatar
    body_path: Path  # the avatar's Gaussians (canonical frame, extras["head_weight"]; baked hair removed)
    pivot: np.ndarray  # [3]

    def body_cloud(self):
        """The avatar's GaussianCloud (reads ``body.ply``)."""
        from .adapters.ply import read_ply

        return read_ply(self.body_path)


def is_model_folder(path) -> bool:
    """Whether ``path`` is a folder with a ``dgh fit`` manifest."""
    p = Path(path)
    return p.is_dir() and (p / "manifest.json").is_file()


def load_hair_model(root: str | os.PathLike) -> HairModel:
    """Read a ``dgh fit`` model folder; every missing or foreign file is named in the error."""
    import json

    from .sim import BodyCollider

    root = Path(root)
    mpath = root / "manifest.json"
    if not mpath.is_file():
        raise PretrainedError(f"{mpath}: no manifest; not a model folder written by dgh fit")
    try:
        man = json.loads(mpath.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise PretrainedError(f"{mpath}: unreadable manifest: {e}") from e
    from .fit import MODEL_FORMAT

    if man.get("format") != MODEL_FORMAT:
        raise PretrainedError(f"{mpath}: format {man.get('format')!r}, expected {MODEL_FORMAT!r}")
    files = {k: root / v for k, v in man.get("files", {}).items()}
    for k in ("coarse", "fine", "groom", "body", "collider"):
        if k not in files or not files[k].is_file():
            raise PretrainedError(f"{files.get(k, root / k)}: missing ({k} of the model folder {root})")
    try:
        with np.load(files["groom"], allow_pickle=False) as z:
            g = {k: z[k] for k in ("points", "settled", "colors", "guides", "settled_guides")}
    except (OSError, ValueError, KeyError) as e:
        raise PretrainedError(f"{files['groom']}: cannot read the groom: {e}") from e
    app = files.get("appearance")
    return HairModel(root, man, files["coarse"], files["fine"], app if app is not None and app.is_file() else None,
                     g["points"].astype(np.float32), g["settled"].astype(np.float32), g["guides"].astype(np.int64),
                     g["settled_guides"].astype(np.float32), g["colors"].astype(np.float32),
                     BodyCollider.load(files["collider"]), files["body"], np.asarray(man["pivot"], np.float64))


def hair_layer_from_folder(root: str | os.PathLike, model: Literal["auto", "learned", "coarse", "fast", "xpbd", "rigid"] = "auto",
                           appearance: bool = True, projection: str = "output", device: str = "cpu", sim_config=None):
    """The hair layer of a ``dgh fit`` folder: ``"auto"``/``"learned"`` the learned model the fit found best
    held out (``manifest["default_model"]``: the fast model, coarse only, or coarse + fine), ``"coarse"``
    coarse only, ``"fast"`` the fast model fitted to the fit's simulated motions,
    ``"xpbd"`` the physics layer on the same groom and voxelized body, ``"rigid"`` the settled groom
    attached to the head. All render the folder's whole groom (the guides drive it)."""
    from .groom import Groom
    from .layer import HairLayer, RigidHairLayer

    m = load_hair_model(root)
    if model == "xpbd":
        from .physics_layer import PhysicsHairLayer

        return PhysicsHairLayer(m.canonical[m.guides], m.collider, render_groom=m.canonical, colors=m.colors,
                                settled=m.settled_guides, sim_config=sim_config)
    if model == "rigid":
        return RigidHairLayer(Groom.from_points(m.settled, colors=m.colors))
    if model not in ("auto", "learned", "coarse", "fast"):
        raise ValueError(f"model must be 'auto', 'learned', 'coarse', 'fast', 'xpbd' or 'rigid', got {model!r}")
    if model == "fast" or (model != "coarse" and m.manifest.get("default_model") == "fast"):
        # the fast model fitted to the fit's XPBD motions (it interpolates and projects the rendered groom itself)
        from .appearance import HairAppearance
        from .fast import FastHairDynamics

        if "fast" not in m.manifest.get("files", {}):
            raise PretrainedError(f"{root}: no fast model in this folder (made by an older dgh fit)")
        dyn = FastHairDynamics.from_checkpoint(Path(root) / m.manifest["files"]["fast"], collider=m.collider,
                                               projection=projection, device=device)
        app = HairAppearance.from_checkpoint(m.appearance, device=device) if appearance and m.appearance else None
        return HairLayer(dyn, app, render_groom=m.settled, colors=m.colors)
    fine = None if model == "coarse" or m.manifest.get("default_model") == "coarse" else m.fine
    layer = HairLayer.from_checkpoints(m.coarse, fine, m.appearance if appearance else None, collider=m.collider,
                                       projection=projection, device=device)
    layer = HairLayer(layer.dynamics, layer.appearance, render_groom=m.settled, colors=m.colors)
    if projection != "none":  # the rendered strands too, not only the guides the network moves
        from .physics_layer import BodyProjectedInterpolation

        layer.interp = BodyProjectedInterpolation(layer.interp, m.collider)
    return layer


@renamed_keyword("body", "collider", hint=" (the same object: anything with sdf(points, pose))")
def load_hair_layer(style: str = "straight", model: Model = "auto", render_strands: int | None = None,
                    appearance: bool = True, collider=None, projection: str = "output", fine: bool = True,
                    seed: int = 0, device: str = "cpu"):
    """A hair layer for a toy groom style, or for a ``dgh fit`` model folder (``style`` = its path:
    see :func:`hair_layer_from_folder`; ``model`` ``"rigid"`` or ``"xpbd"`` there too).

    ``model``: ``"learned"`` (shipped checkpoints; error if missing), ``"rigid"`` (the training groom
    rigidly attached to the head), ``"auto"`` (learned when the checkpoints are there).
    ``render_strands``: rendered strand count (default: the guides). Fewer than the guides renders a
    random subset of them (the dynamics still run on all guides, the model's input); more
    interpolates a denser groom from the guides (:func:`dgh_avatar.guides.densify_guides`).
    ``collider``: the body the learned model sees and projects out of (``sdf(points, pose)``; default:
    the toy avatar's body, which the shipped checkpoints were trained with).
    ``projection`` defaults to ``"output"``: the returned strands are pushed out of the body and
    their segment lengths restored (:meth:`HairDynamics.project`); the network's own output, which
    the recurrence keeps using, is unchanged. In results/deformation.md it takes the share of hair
    points inside the body from 9.8% / 9.3% (coarse + fine, straight / ponytail) to 0.23% / 0.013%.

    ``fine``: run the shipped fine stage after the coarse one (default; ``False``: coarse only, about
    half the time per frame). The shipped fine models were trained on their own recurrent rollouts
    (self-rollout chains, scripts/ship_stage1.sh phase 2); before that they drifted when fed their
    own outputs. The measured figures of both choices are in results/deformation.md and the README.
    """
    from .groom import Groom
    from .layer import HairLayer, RigidHairLayer

    if is_model_folder(style):
        return hair_layer_from_folder(style, model, appearance=appearance, projection=projection, device=device)
    if model not in ("auto", "learned", "rigid"):
        raise ValueError(f"model must be 'auto', 'learned' or 'rigid', got {model!r}")
    found = available()
    if model == "learned" or (model == "auto" and style in found):
        paths = checkpoint_paths(style)
        layer = HairLayer.from_checkpoints(paths.coarse, paths.fine if fine else None, paths.appearance if appearance else None,
                                           collider=collider, projection=projection, device=device)
        guides = layer.dynamics.canonical
        dense = _render_groom(guides, render_strands, seed)
        if dense is not None:
            layer = HairLayer(layer.dynamics, layer.appearance, render_groom=dense)
        return layer
    if style in found:  # rigid on the same (settled) training groom, for a fair side-by-side
        from .models.checkpoint import load_checkpoint

        canonical = np.asarray(load_checkpoint(found[style].coarse, "coarse")["meta"]["canonical"], np.float32)
    else:
        from .toy import make_groom

        canonical = make_groom(style, num_strands=render_strands or 1000, seed=seed).resample(24).points
    dense = _render_groom(canonical, render_strands, seed)
    return RigidHairLayer(Groom.from_points(dense if dense is not None else canonical, name=f"toy_{style}"))


def _render_groom(guides: np.ndarray, n: int | None, seed: int) -> np.ndarray | None:
    if n is None or n == len(guides):
        return None
    if n <= 0:
        raise ValueError(f"render_strands must be positive, got {n}")
    if n < len(guides):
        idx = np.sort(np.random.default_rng(seed).choice(len(guides), n, replace=False))
        return guides[idx]
    from .guides import densify_guides

    return densify_guides(guides, n, seed=seed)


def load_demo_avatar(style: str = "straight", strands: int | None = 1000, model: Model = "auto",
                     body_gaussians: int = 20000, appearance: bool = True, projection: str = "output",
                     fine: bool = True, seed: int = 0):
    """The toy avatar (body Gaussians that turn their head) with a hair layer: what ``dgh demo`` and
    ``dgh view --live`` show. ``strands`` is the rendered strand count (None: all guides).
    ``model="xpbd"``: the physics layer on the toy groom; ``style`` a ``dgh fit`` folder: that folder's
    avatar and hair (``model`` as in :func:`hair_layer_from_folder`)."""
    from .layer import LayeredAvatar
    from .toy import toy_body_gaussians

    if is_model_folder(style):  # a dgh fit folder: its own avatar and groom
        m = load_hair_model(style)
        return LayeredAvatar(m.body_cloud(), {"hair": hair_layer_from_folder(style, model, appearance=appearance,
                                                                            projection=projection)})
    body = toy_body_gaussians(count=body_gaussians, seed=seed)
    if model == "xpbd":  # the physics layer on the toy groom and the toy body
        from .dynamics import default_body
        from .physics_layer import PhysicsHairLayer
        from .toy import make_groom

        groom = make_groom(style, num_strands=strands or 1000, num_vertices=24, seed=seed)
        return LayeredAvatar(body, {"hair": PhysicsHairLayer.from_groom(groom, default_body(), max_guides=1000)})
    hair = load_hair_layer(style, model=model, render_strands=strands, appearance=appearance, projection=projection,
                           fine=fine, seed=seed)
    return LayeredAvatar(body, {"hair": hair})
