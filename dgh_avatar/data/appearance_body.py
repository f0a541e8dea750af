"""The body of an appearance dataset made from a voxelized avatar (no mesh): a mesh of its collider.

A geometry dataset simulated against a voxelized 3DGS avatar (``dgh fit``,
``write_geometry_dataset(body=collider)``) stores a :class:`~dgh_avatar.sim.BodyCollider`, two SDF
grids (a head part that turns with the head about the pivot, a static torso part), not a mesh. The
appearance renders need a triangle mesh to occlude the hair behind the body, so each part's zero
level set is meshed (marching cubes on its own grid) and the two meshes are joined into one
:class:`~dgh_avatar.body.BodyModel` with head weight 1 on the head part's vertices and 0 on the
torso's: posed, it moves exactly as the collider the hair was simulated against does.

Convention: canonical frame (metres, y up, faces +z); marching-cubes vertices are placed at voxel
centres (``Grid.grid_to_world``) and the faces are turned so their normals point out of the body
(the SDF increases outwards).
"""
from __future__ import annotations

import numpy as np

from ..errors import DGHError


class ColliderMeshError(ValueError, DGHError):
    """The collider has no surface to mesh (an empty or all-outside part)."""


def _part_mesh(part) -> tuple[np.ndarray, np.ndarray]:
    from skimage.measure import marching_cubes

    vol = np.asarray(part.volume, np.float32)
    if not (vol.min() < 0.0 < vol.max()):
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int64)
    # pad with the outside value so the surface closes where the solid touches the grid's edge
    pad = np.pad(vol, 1, mode="constant", constant_values=float(max(vol.max(), 1e-3)))
    verts, faces, _, _ = marching_cubes(pad, level=0.0)
    world = part.grid.grid_to_world(verts - 1.0).astype(np.float32)
    faces = faces.astype(np.int64)
    # orient outwards: skimage's winding follows the gradient towards higher values for one
    # convention; check with the SDF's gradient at the face centres and flip if most point inwards
    a, b, c = world[faces[:, 0]], world[faces[:, 1]], world[faces[:, 2]]
    n = np.cross(b - a, c - a)
    g = np.stack(np.gradient(vol, *part.grid.size), -1)  # [Rx, Ry, Rz, 3]
    centre = part.grid.world_to_grid((a + b + c) / 3.0).round().astype(int)
    centre = np.clip(centre, 0, np.asarray(vol.shape) - 1)
    out = (n * g[centre[:, 0], centre[:, 1], centre[:, 2]]).sum(1)
    if (out < 0).mean() > 0.5:
        faces = faces[:, ::-1].copy()
    return world, faces


def collider_body_mesh(collider, name: str = "voxelized avatar"):
    """A :class:`~dgh_avatar.body.BodyModel` of a :class:`~dgh_avatar.sim.BodyCollider` (see the module
    docstring): its parts' zero level sets, head weight 1 on the head part and 0 on the torso."""
    from ..body import BodyModel

    verts, faces, weights = [], [], []
    offset = 0
    for part, w in ((collider.head, 1.0), (collider.torso, 0.0)):
        if part is None:
            continue
        v, f = _part_mesh(part)
        verts.append(v)
        faces.append(f + offset)
        weights.append(np.full(len(v), w, np.float32))
        offset += len(v)
    if offset == 0:
        raise ColliderMeshError("the collider has no surface (every SDF part is all outside or all inside)")
    return BodyModel(np.concatenate(verts), np.concatenate(faces).astype(np.int32), np.asarray(collider.pivot, np.float64),
                     np.concatenate(weights), name)
