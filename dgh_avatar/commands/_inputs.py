"""What several commands read from their command line: motion files, avatars, Stage I datasets,
the toy collider. Every function imports the heavy modules it needs when it is called."""
from __future__ import annotations

from pathlib import Path


def read_motion_file(path, fps: float | None = None):
    """A motion file -> HeadMotion: ``.bvh`` (head/neck rotation, resampled to ``fps`` when given)
    or a ``dgh motion`` npz."""
    p = Path(path)
    if p.suffix.lower() == ".bvh":
        from ..adapters.bvh import read_bvh_head_motion

        return read_bvh_head_motion(p, fps=fps)
    from ..motion import HeadMotion

    return HeadMotion.load(p)


AVATAR_OPTIONS = {"pivot": "--pivot=X,Y,Z", "up": "--up", "front": "--front", "drop_nonfinite": "--drop-nonfinite"}
"""How the avatar commands spell the parameters that :func:`~dgh_avatar.adapters.avatar.prepare_avatar`'s
errors name (:meth:`dgh_avatar.errors.DGHError.message_for`)."""


def prepare_avatar_cli(path, **kw):
    """:func:`dgh_avatar.adapters.avatar.prepare_avatar` for a command line: its errors name the file
    and give the command's options (:data:`AVATAR_OPTIONS`: ``--pivot=X,Y,Z``, ``--up/--front``,
    ``--drop-nonfinite``)."""
    from ..adapters.avatar import AvatarError, prepare_avatar
    from ..adapters.ply import PlyError

    if Path(path).is_dir():
        raise AvatarError(f"{path}: is a folder; --avatar takes one 3DGS PLY file (e.g. {Path(path) / 'point_cloud.ply'})")
    if not Path(path).is_file():
        raise AvatarError(f"{path}: no such avatar file")
    try:
        return prepare_avatar(path, **kw)
    except (AvatarError, PlyError) as e:
        msg = e.message_for(AVATAR_OPTIONS)
        if not msg.startswith(str(path)):
            msg = f"{path}: {msg}"
        e.args = (msg,)  # the same error (type and attributes, e.g. UnsureEstimateError.flags), in the options' words
        raise e from None


def toy_collider():
    """The toy avatar's collision body (what the learned layer measures penetration against)."""
    from ..dynamics import default_body

    return default_body()


def stage1_data(spec: str, split: str, seed: int, test_sequences: int, limit: int | None, style: str):
    """``DIR`` (a geometry dataset) or ``synthetic[:spring|xpbd]`` (small built-in data for smoke runs)."""
    from ..train.stage1 import load_geometry_data, split_data, synthetic_data

    if spec.startswith("synthetic"):
        dyn = spec.split(":", 1)[1] if ":" in spec else "spring"
        data = synthetic_data(num_sequences=max(8, test_sequences + 2), frames=40, seed=seed, dynamics=dyn, style=style)
        tr, te = split_data(data, test_sequences)
        return tr if split == "train" else te
    if not Path(spec).exists():
        raise SystemExit(f"dgh: dataset {spec} does not exist (make one with `dgh dataset geometry`)")
    return load_geometry_data(spec, split, limit)


def stage1_train_split(a, spec: str, extra: list[str], limit: int | None = None):
    """The train split of ``spec`` (its first ``limit`` sequences) merged with those of the ``extra`` folders."""
    from ..train.stage1 import merge_data

    data = stage1_data(spec, "train", a.seed, a.test_sequences, limit, a.style)
    return merge_data([data] + [stage1_data(d, "train", a.seed, a.test_sequences, None, a.style) for d in extra]) if extra else data


def sim_config(a, base=None):
    """``base`` (default: ``SimConfig()``) with the ``--substeps/--bend-stiffness/--damping/--friction`` given."""
    from ..sim.config import SimConfig

    cfg = base or SimConfig()
    changes = {k: v for k, v in (("substeps", a.substeps), ("bend_stiffness", a.bend_stiffness),
                                 ("damping", a.damping), ("friction", a.friction)) if v is not None}
    return cfg.replace(**changes) if changes else cfg
