"""Units of a BVH skeleton, estimated from its size (for root motion in metres).

Convention:
    BVH files carry no unit. Mixamo writes centimetres, CMU conversions (cgspeed) the ASF unit of
    1/0.45 inch (5.64 cm), others metres, millimetres or inches. The skeleton's **root-to-crown
    length** (rest pose: the root joint to the head's end site, or to the head joint plus a
    quarter, along the axis from root to head) is about 0.70 m on an adult (Mixamo: 0.70,
    CMU: ~0.77; legs are left out because many rigs have none). The unit that puts it in
    :data:`TORSO_OK` wins; none does: the scale that makes it :data:`TYPICAL_TORSO` m, and the
    estimate says it is implausible.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

BVH_UNITS = ((0.01, "centimetres"), (1.0, "metres"), (0.001, "millimetres"), (0.0254, "inches"),
             (0.0254 / 0.45, "CMU units (1/0.45 inch)"), (0.1, "decimetres"))
"""Candidate units, metres per file unit, most common first (ties go to the earlier)."""
TYPICAL_TORSO = 0.72
"""Hips to crown of an adult, metres."""
TORSO_OK = (0.50, 1.00)
"""Root-to-crown lengths (metres) accepted as a person's."""


class BvhUnits(NamedTuple):
    metres_per_unit: float
    how: str  # the unit's name, or "implausible: ..." when no unit fits
    plausible: bool
    torso_units: float  # root-to-crown length in file units
    torso_metres: float  # ... times metres_per_unit


def rest_positions(skel) -> np.ndarray:
    """Rest-pose position of every joint (OFFSETs summed along the ancestors, file units) ``[J, 3]``."""
    pos = np.zeros((len(skel.joints), 3))
    for i, j in enumerate(skel.joints):  # parents come before children in a BVH hierarchy
        pos[i] = (pos[j.parent] if j.parent >= 0 else 0.0) + j.offset
    return pos


def estimate_bvh_units(skel, head: int) -> BvhUnits:
    """Metres per file unit of ``skel`` (a :class:`~.bvh.BvhSkeleton`) from its root-to-crown
    length up to joint ``head`` (see the module docstring)."""
    pos = rest_positions(skel)
    chain = skel.ancestors(head)
    root = pos[chain[0]]
    top = pos[head] + (skel.joints[head].end_site if skel.joints[head].end_site is not None else
                       0.25 * (pos[head] - root))
    torso = float(np.linalg.norm(top - root))
    if not torso > 0:
        return BvhUnits(0.01, "implausible: the head sits on the root (zero-length skeleton); assumed centimetres",
                        False, torso, 0.0)
    for s, how in BVH_UNITS:
        if TORSO_OK[0] <= torso * s <= TORSO_OK[1]:
            return BvhUnits(s, how, True, torso, torso * s)
    s = TYPICAL_TORSO / torso
    return BvhUnits(s, f"implausible: root to crown is {torso:.4g} units, no common unit makes it "
                       f"{TORSO_OK[0]}-{TORSO_OK[1]} m; scaled to {TYPICAL_TORSO} m", False, torso, TYPICAL_TORSO)
