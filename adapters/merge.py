"""Merged scenes: a body cloud plus named layers in one GaussianCloud, and back.

Convention:
    The merged cloud carries an int32 ``extras["layer"]`` (:data:`dgh_avatar.gaussians.LAYER_KEY`)
    per Gaussian; ids are ``body = 0`` then the layers in the order given (as
    :class:`dgh_avatar.layer.LayeredAvatar`). SH degrees are unified to the highest (or
    ``sh_degree``): higher bands are zero-padded, which leaves colours unchanged. An extra present
    in only some parts is filled with 0 in the others (:meth:`GaussianCloud.concat`).

    Internal extras (:data:`INTERNAL_EXTRAS`: skinning weights, strand/segment indices) are for
    the SDK; :func:`export_cloud` drops them before writing a file for other tools. The layer id
    is kept: 3DGS viewers ignore unknown properties, and it makes a frame splittable again.
"""
from __future__ import annotations

from typing import Mapping

import numpy as np

from dgh_avatar.gaussians import LAYER_KEY, GaussianCloud, merge_layers
from dgh_avatar.sh import num_sh_bases

__all__ = ["INTERNAL_EXTRAS", "export_cloud", "merge_scene", "split_layers", "unify_sh_degree"]

INTERNAL_EXTRAS: tuple[str, ...] = ("head_weight", "strand", "segment")
"""Extras used inside the SDK and dropped by :func:`export_cloud` unless kept."""


def unify_sh_degree(clouds: Mapping[str, GaussianCloud], sh_degree: int | None = None) -> dict[str, GaussianCloud]:
    """Every cloud at ``sh_degree`` (default: the highest among them); padding adds zero bands,
    truncating drops the higher bands (a lossy choice the caller makes explicitly)."""
    if not clouds:
        return {}
    deg = max(c.sh_degree for c in clouds.values()) if sh_degree is None else int(sh_degree)
    num_sh_bases(deg)  # validates 0..3
    return {k: c.with_sh_degree(deg) for k, c in clouds.items()}


def merge_scene(body: GaussianCloud | None, layers: Mapping[str, GaussianCloud] | None = None,
                sh_degree: int | None = None, layer_ids: Mapping[str, int] | None = None
                ) -> tuple[GaussianCloud, dict[str, int]]:
    """One cloud from a body and named layers, with ``extras["layer"]`` (int32).

    Returns ``(merged cloud, name -> id)``; ids are body 0, then the layers in order, unless
    ``layer_ids`` gives them. ``body=None`` merges the layers alone (ids from 0).
    """
    parts: dict[str, GaussianCloud] = {}
    if body is not None:
        parts["body"] = body
    for name, c in (layers or {}).items():
        if name in parts:
            raise ValueError(f"merge_scene: layer name {name!r} used twice ('body' is the body's)")
        if not isinstance(c, GaussianCloud):
            raise ValueError(f"merge_scene: layer {name!r} is a {type(c).__name__}, not a GaussianCloud")
        parts[name] = c
    if not parts:
        raise ValueError("merge_scene: nothing to merge (no body and no layers)")
    for name, c in parts.items():
        if LAYER_KEY in c.extras:
            raise ValueError(f"merge_scene: layer {name!r} already has a {LAYER_KEY!r} extra (already merged?)")
    if layer_ids is not None:
        ids = dict(layer_ids)
        missing = [n for n in parts if n not in ids]
        if missing:
            raise ValueError(f"merge_scene: no layer id for {missing}")
        if len(set(ids[n] for n in parts)) != len(parts):
            raise ValueError(f"merge_scene: layer ids must be distinct, got {ids}")
    else:
        ids = {n: i for i, n in enumerate(parts)}
    return merge_layers(unify_sh_degree(parts, sh_degree), ids)


def split_layers(cloud: GaussianCloud, names: Mapping[str, int] | None = None, drop_filled: bool = False,
                 keep_layer_key: bool = False) -> dict:
    """Split a merged cloud by ``extras["layer"]``.

    Keys are the names of ``names`` (name -> id, as returned by :func:`merge_scene`), else the
    integer ids; a name whose id has no Gaussian gets an empty cloud. The layer extra is removed
    unless ``keep_layer_key``. ``drop_filled`` also removes extras that are 0 on every Gaussian of
    a part (what :meth:`GaussianCloud.concat` filled in for parts without them), so that
    ``split_layers(merge_scene(...))`` gives back the inputs' extras exactly (an input extra that
    is genuinely all zero is dropped too). SH stays at the merged degree.
    """
    if LAYER_KEY not in cloud.extras:
        raise ValueError(f"split_layers: the cloud has no {LAYER_KEY!r} extra (not a merged scene)")
    lay = np.asarray(cloud.extras[LAYER_KEY])
    ids = {int(i): int(i) for i in np.unique(lay)} if names is None else dict(names)
    out: dict = {}
    for key, i in ids.items():
        part = cloud.select(np.nonzero(lay == i)[0])
        ex = dict(part.extras)
        if not keep_layer_key:
            ex.pop(LAYER_KEY, None)
        if drop_filled and len(part):
            ex = {k: v for k, v in ex.items() if k == LAYER_KEY or np.any(v != 0)}
        out[key] = GaussianCloud(part.means, part.quats, part.log_scales, part.logit_opacities, part.sh, ex,
                                 part.normals)
    if names is not None:
        unknown = sorted(set(np.unique(lay).tolist()) - set(ids.values()))
        if unknown:
            raise ValueError(f"split_layers: layer ids {unknown} are not in names {dict(names)}")
    return out


def export_cloud(cloud: GaussianCloud, drop: tuple[str, ...] = INTERNAL_EXTRAS,
                 keep: tuple[str, ...] = ()) -> GaussianCloud:
    """The cloud without the SDK's internal extras (``drop``, except those in ``keep``), ready for
    :func:`dgh_avatar.adapters.ply.write_ply` and other tools."""
    ex = {k: v for k, v in cloud.extras.items() if k not in drop or k in keep}
    return GaussianCloud(cloud.means, cloud.quats, cloud.log_scales, cloud.logit_opacities, cloud.sh, ex,
                         cloud.normals)
