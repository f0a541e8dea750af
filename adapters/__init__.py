"""File formats and avatar adapters (installed as ``dgh_avatar.adapters``).

- :mod:`.ply`: 3DGS PLY in the Inria layout (read/write), SuperSplat compressed PLY (read).
- :mod:`.strands`: strand formats (.data .hair .bin strand-PLY .npz, .usda out).
- :mod:`.bvh`: head/neck rotation from BVH motion capture.
"""
from .bvh import BvhError, read_bvh_head_motion, write_bvh_head_motion
from .ply import PlyError, ply_info, read_compressed_ply, read_ply, write_ply
from .strands import StrandFormatError, read_strands, strands_info, write_strands

__all__ = [
    "BvhError",
    "PlyError",
    "StrandFormatError",
    "ply_info",
    "read_bvh_head_motion",
    "read_compressed_ply",
    "read_ply",
    "read_strands",
    "strands_info",
    "write_bvh_head_motion",
    "write_ply",
    "write_strands",
]
