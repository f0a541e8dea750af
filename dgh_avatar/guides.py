"""Guide strands -> a denser render groom: the usual split between simulated and rendered hair.

Stage I runs on guide strands (the groom the model animates); rendering often wants more strands.
:class:`GuideInterpolation` ties every dense strand to its ``k`` nearest guides (by root position in
the canonical groom) and moves it with them.

Convention:
    Canonical grooms are ``[S, V, 3]`` in the head frame at the canonical pose (metres), all with the
    same vertex count ``V``. Interpolation weights are inverse root distances ``1 / (d + eps)``
    normalised to sum to one; a dense strand whose root coincides with a guide's (closer than 0.1 um)
    follows that guide exactly. For a frame with head pose ``H`` and guide positions ``G^t``, a dense strand is

        D^t = H(D^c) + sum_k w_k (G_k^t - H(G_k^c))

    i.e. its own rigid motion plus the weighted non-rigid part of its guides, vertex by vertex. With
    the hair rigidly attached (``G^t = H(G^c)``) the dense groom is exactly the rigid dense groom.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .errors import DGHError
from .motion import HeadPose


class GuideError(ValueError, DGHError):
    pass


def _check(name: str, a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, np.float32)
    if a.ndim != 3 or a.shape[-1] != 3 or a.shape[0] == 0 or a.shape[1] < 2:
        raise GuideError(f"{name} must be [S>0, V>=2, 3], got {list(a.shape)}")
    if not np.isfinite(a).all():
        raise GuideError(f"{name} contains NaN or inf")
    return a


def densify_guides(guides: np.ndarray, num_strands: int, seed: int = 0, k: int = 3) -> np.ndarray:
    """A denser canonical groom made from the guides: each new strand is a random convex blend of
    ``k`` neighbouring guides (Dirichlet weights), so it keeps the guides' shape and lies on the scalp
    between their roots (exactly on it where the scalp is flat at the guide spacing). The first
    ``S`` strands are the guides themselves.

    guides: [S, V, 3]; returns [num_strands, V, 3] float32."""
    g = _check("guides", guides)
    S = g.shape[0]
    if num_strands < S:
        raise GuideError(f"densify_guides: num_strands ({num_strands}) must be >= the guide count ({S})")
    k = max(1, min(k, S))
    extra = num_strands - S
    if extra == 0:
        return g.copy()
    rng = np.random.default_rng(seed)
    tree = cKDTree(g[:, 0])
    centre = rng.integers(0, S, extra)
    _, nb = tree.query(g[centre, 0], k=k)
    nb = np.asarray(nb).reshape(extra, k)
    w = rng.dirichlet(np.ones(k), extra).astype(np.float32)  # [E, k]
    new = np.einsum("ek,ekvc->evc", w, g[nb])
    return np.concatenate([g, new.astype(np.float32)], axis=0)


class GuideInterpolation:
    """Moves a dense canonical groom with a guide groom (see the module docstring)."""

    def __init__(self, guides: np.ndarray, dense: np.ndarray, k: int = 4, eps: float = 1e-4):
        g = _check("guides", guides)
        d = _check("dense groom", dense)
        if g.shape[1] != d.shape[1]:
            raise GuideError(f"guides have {g.shape[1]} vertices per strand, the dense groom {d.shape[1]}; resample one of them")
        self.guides = g
        self.dense = d
        self.k = max(1, min(int(k), g.shape[0]))
        dist, idx = cKDTree(g[:, 0]).query(d[:, 0], k=self.k)
        dist = np.asarray(dist, np.float64).reshape(len(d), self.k)
        self.index = np.asarray(idx).reshape(len(d), self.k)  # [D, k]
        w = 1.0 / (dist + eps)
        w = w / w.sum(1, keepdims=True)
        on_guide = dist[:, 0] < 1e-7  # a dense strand rooted on a guide is that guide: weight exactly 1
        w[on_guide] = 0.0
        w[on_guide, 0] = 1.0
        self.weights = w.astype(np.float32)  # [D, k]

    @property
    def num_strands(self) -> int:
        return int(self.dense.shape[0])

    def apply(self, guides_t: np.ndarray, pose: HeadPose) -> np.ndarray:
        """Dense strands of the frame ``[D, V, 3]`` from the guides' positions ``[S, V, 3]``."""
        gt = np.asarray(guides_t, np.float32)
        if gt.shape != self.guides.shape:
            raise GuideError(f"guide positions must be {list(self.guides.shape)}, got {list(gt.shape)}")
        residual = gt - pose.apply(self.guides).astype(np.float32)  # [S, V, 3] non-rigid part
        mix = np.einsum("dk,dkvc->dvc", self.weights, residual[self.index])
        return (pose.apply(self.dense).astype(np.float32) + mix).astype(np.float32)
