"""File formats and avatar adapters (installed as ``dgh_avatar.adapters``).

- :mod:`.ply`: 3DGS PLY in the Inria layout (read/write), SuperSplat compressed PLY (read).
- :mod:`.strands`: strand formats (.data .hair .bin strand-PLY .npz, .usda out).
- :mod:`.bvh`: head/neck rotation from BVH motion capture.
- :mod:`.avatar`: any 3DGS avatar -> canonical frame, head pivot and weights, SDF volume, collider,
  baked-hair removal, groom fitting (:func:`prepare_avatar` does it all).
- :mod:`.merge`: merged scenes (layer ids) and back; export-ready clouds.
- :mod:`.usd`: strand sequences as time-sampled USD BasisCurves (grooms with guides and groom primvars) and ``.npz``.
- :mod:`.alembic`: Unreal groom Alembic files (optional alembic3d).
- :mod:`.compressed_ply`: SuperSplat compressed PLY (write) and layered sequences (the body once).
"""
from .bvh import BvhError, read_bvh_head_motion, write_bvh_head_motion
from .ply import PlyError, ply_info, read_compressed_ply, read_ply, write_ply
from .strands import StrandFormatError, read_strands, read_strands_with_info, strands_info, write_strands
from .avatar import (AvatarError, FrameTransform, PreparedAvatar, avatar_collider, canonicalize, crop_upper_body,
                     estimate_frame, find_head_pivot, fit_groom_to_head, head_weights, prepare_avatar,
                     remove_baked_hair, voxelize, with_head_weights)
from .merge import export_cloud, merge_scene, split_layers
from .usd import (UsdCurvesError, read_strands_npz_sequence, read_usd_curves, read_usd_groom,
                  write_strands_npz_sequence, write_usd_curves)
from .alembic import AlembicError, alembic_available, read_alembic_groom, write_alembic_groom
from .compressed_ply import (CompressedPlyError, export_layered_sequence, read_layered_sequence,
                             write_compressed_ply)

__all__ = [
    "AlembicError",
    "CompressedPlyError",
    "alembic_available",
    "export_layered_sequence",
    "read_alembic_groom",
    "read_layered_sequence",
    "read_usd_groom",
    "write_alembic_groom",
    "write_compressed_ply",
    "AvatarError",
    "FrameTransform",
    "PreparedAvatar",
    "UsdCurvesError",
    "avatar_collider",
    "canonicalize",
    "crop_upper_body",
    "estimate_frame",
    "export_cloud",
    "find_head_pivot",
    "fit_groom_to_head",
    "head_weights",
    "merge_scene",
    "prepare_avatar",
    "read_strands_npz_sequence",
    "read_usd_curves",
    "remove_baked_hair",
    "split_layers",
    "voxelize",
    "with_head_weights",
    "write_strands_npz_sequence",
    "write_usd_curves",
    "BvhError",
    "PlyError",
    "StrandFormatError",
    "ply_info",
    "read_bvh_head_motion",
    "read_compressed_ply",
    "read_ply",
    "read_strands",
    "read_strands_with_info",
    "strands_info",
    "write_bvh_head_motion",
    "write_ply",
    "write_strands",
]
