"""The collision / length projection of Stage I outputs, fast: numba on the CPU, torch on the GPU.

Same rule as the reference :meth:`dgh_avatar.dynamics.HairDynamics.project` (kept as the plain
implementation the tests compare with): ``rounds`` times, pin the roots to the head, push every
other point whose body SDF is below ``margin`` out along the SDF's unit gradient to ``margin``, and
restore every segment's rest length from root to tip (follow-the-leader).

Why it is faster: the reference queries the body SDF seven times per round (value, then central
differences for the gradient of the points inside) and restores lengths with a Python loop over the
vertices in float64. Here a :class:`~dgh_avatar.sim.BodyCollider` gives value and analytic
(trilinear) gradient in one parallel pass, and the follow-the-leader pass is one numba kernel,
parallel over strands. Other bodies (``sdf(points, pose)`` objects, callables) fall back to central
differences for the gradient. The two gradients differ at the voxel scale of the collider's grid
(the reference's 1 mm central difference vs the trilinear gradient of its cell), so results agree to
a fraction of that where points are pushed, exactly elsewhere.

Convention: points ``[S, V, 3]`` world metres; ``roots [S, 3]`` the posed roots; ``rest_len [S, V-1]``.
"""
from __future__ import annotations

import numba
import numpy as np
import torch

from .motion import HeadPose
from .sim.kernels import _body_sdf  # the simulator's posed two-part SDF kernel (value + unit normal)


@numba.njit(cache=True, inline="always")
def _ftl_strand(x, s, rest_len):
    """Follow-the-leader on strand ``s`` of ``x [S, V, 3]`` in place (float64 running position)."""
    px, py, pz = np.float64(x[s, 0, 0]), np.float64(x[s, 0, 1]), np.float64(x[s, 0, 2])
    for i in range(1, x.shape[1]):
        dx, dy, dz = x[s, i, 0] - px, x[s, i, 1] - py, x[s, i, 2] - pz
        n = np.sqrt(dx * dx + dy * dy + dz * dz)
        if n > 1e-12:
            f = rest_len[s, i - 1] / n
            dx, dy, dz = dx * f, dy * f, dz * f
        else:
            dx, dy, dz = 0.0, 0.0, 0.0
        px, py, pz = px + dx, py + dy, pz + dz
        x[s, i, 0], x[s, i, 1], x[s, i, 2] = px, py, pz


@numba.njit(cache=True, parallel=True)
def _follow_the_leader(x, rest_len):  # x [S, V, 3] float32 in place, rest_len [S, V-1]
    for s in numba.prange(x.shape[0]):
        _ftl_strand(x, s, rest_len)


@numba.njit(cache=True, parallel=True)
def _project_collider(x, roots, rest_len, R, T, has_head, hvol, hlo, hinv, has_torso, tvol, tlo, tinv, rounds, margin):
    """The whole projection for a collider body, one strand per task, in place on ``x [S, V, 3]``.
    Per strand it is the reference's order (push every point of the round, then follow-the-leader),
    since strands do not interact. Parts whose cheap lower bound is above ``margin`` are skipped."""
    S, V = x.shape[0], x.shape[1]
    for s in numba.prange(S):
        for _ in range(rounds):
            x[s, 0, 0], x[s, 0, 1], x[s, 0, 2] = roots[s, 0], roots[s, 1], roots[s, 2]
            for i in range(1, V):
                d, nx, ny, nz, part = _body_sdf(np.float64(x[s, i, 0]), np.float64(x[s, i, 1]), np.float64(x[s, i, 2]), R, T,
                                                has_head, hvol, hlo, hinv, has_torso, tvol, tlo, tinv, margin)
                if part >= 0 and d < margin:
                    f = margin - d
                    x[s, i, 0] += f * nx
                    x[s, i, 1] += f * ny
                    x[s, i, 2] += f * nz
            _ftl_strand(x, s, rest_len)


@numba.njit(cache=True, parallel=True)
def interpolate_posed(canonical, index, weights, guide_disp, M, out):
    """Dense strands of a frame, in one pass: ``out[d] = M canonical[d] + sum_k weights[d, k]
    guide_disp[index[d, k]]`` (``canonical [D, V, 3]``, ``index, weights [D, k]``, ``guide_disp [G, V, 3]``,
    ``M [3, 4]`` the head pose's rigid transform; ``index`` None-free: use the identity for guides)."""
    D, V, K = canonical.shape[0], canonical.shape[1], index.shape[1]
    for d in numba.prange(D):
        for v in range(V):
            a, b, c = canonical[d, v, 0], canonical[d, v, 1], canonical[d, v, 2]
            ox = M[0, 0] * a + M[0, 1] * b + M[0, 2] * c + M[0, 3]
            oy = M[1, 0] * a + M[1, 1] * b + M[1, 2] * c + M[1, 3]
            oz = M[2, 0] * a + M[2, 1] * b + M[2, 2] * c + M[2, 3]
            for k in range(K):
                g, w = index[d, k], weights[d, k]
                ox += w * guide_disp[g, v, 0]
                oy += w * guide_disp[g, v, 1]
                oz += w * guide_disp[g, v, 2]
            out[d, v, 0], out[d, v, 1], out[d, v, 2] = ox, oy, oz


def restore_lengths_fast(points: np.ndarray, rest_len: np.ndarray) -> np.ndarray:
    """Follow-the-leader as :func:`dgh_avatar.dynamics.restore_lengths`, on a float32 copy."""
    x = np.array(points, np.float32, copy=True, order="C")
    _follow_the_leader(x, np.ascontiguousarray(rest_len, np.float64))
    return x


def project_strands(points: np.ndarray, roots: np.ndarray, rest_len: np.ndarray, body, pose: HeadPose,
                    rounds: int = 2, margin: float = 1e-3) -> np.ndarray:
    """The projection of the module docstring on the CPU -> ``[S, V, 3]`` float32."""
    from .dynamics import _sdf_gradient
    from .models.volumes import body_sdf
    from .sim import BodyCollider

    x = np.array(points, np.float32, copy=True, order="C")
    S, V = x.shape[:2]
    rl = np.ascontiguousarray(rest_len, np.float64)
    if isinstance(body, BodyCollider):
        M = pose.matrix()
        _project_collider(x, np.ascontiguousarray(roots, np.float32), rl, np.ascontiguousarray(M[:3, :3]),
                          np.ascontiguousarray(M[:3, 3]), *body.kernel_args(), int(rounds), float(margin))
        return x
    for _ in range(rounds):
        x[:, 0] = roots
        flat = x[:, 1:].reshape(-1, 3)
        d = body_sdf(body, flat, pose)  # any sdf(points, pose) object or callable: central-difference gradients
        inside = d < margin
        if inside.any():
            nn = _sdf_gradient(body, flat[inside].astype(np.float64), pose)
            flat[inside] += ((margin - d[inside])[:, None] * nn).astype(np.float32)
            x[:, 1:] = flat.reshape(S, V - 1, 3)
        _follow_the_leader(x, rl)
    return x


class TorchCollider:
    """A :class:`~dgh_avatar.sim.BodyCollider` as tensors, for the projection on the GPU: each part's
    SDF and its gradient (central differences of the grid, as the trilinear gradient up to the cell)
    in one 4-channel volume sampled with ``grid_sample``; outside a part's grid the distance to the
    grid is added, as the collider extrapolates."""

    def __init__(self, collider, device: str | torch.device):
        self.device = torch.device(device)
        self.pivot = np.asarray(collider.pivot, np.float64)
        self.parts = []
        for part, moving in ((collider.head, True), (collider.torso, False)):
            if part is None:
                continue
            v = np.asarray(part.volume, np.float64)
            g = np.gradient(v, *part.grid.size)  # world units per axis
            vol = torch.as_tensor(np.stack([v, *g]).astype(np.float32), device=self.device)[None]  # [1, 4, X, Y, Z]
            lo = torch.as_tensor(part.grid.min + 0.5 * part.grid.size, dtype=torch.float32, device=self.device)
            hi = torch.as_tensor(part.grid.max - 0.5 * part.grid.size, dtype=torch.float32, device=self.device)
            self.parts.append((vol, lo, hi, moving))

    def sdf(self, points: torch.Tensor, pose: HeadPose) -> tuple[torch.Tensor, torch.Tensor]:
        """World ``points [N, 3]`` -> (SDF ``[N]``, unit normal ``[N, 3]``), both on the device."""
        import torch.nn.functional as F

        M = torch.as_tensor(pose.matrix(), dtype=torch.float32, device=self.device)
        R, T = M[:3, :3], M[:3, 3]
        best = torch.full((points.shape[0],), 1e30, device=self.device)
        normal = torch.zeros_like(points)
        normal[:, 1] = 1.0
        for vol, lo, hi, moving in self.parts:
            q = (points - T) @ R if moving else points  # head frame: R^T (x - T), row vectors
            u = (q - lo) / (hi - lo) * 2 - 1  # [-1, 1] over the voxel centres
            s = F.grid_sample(vol, u.flip(-1).view(1, -1, 1, 1, 3), mode="bilinear", padding_mode="border",
                              align_corners=True).view(4, -1)
            outside = (torch.clamp(lo - q, min=0) + torch.clamp(q - hi, min=0)).norm(dim=-1)
            d = s[0] + outside
            g = s[1:].T
            if moving:
                g = g @ R.T
            take = d < best
            best = torch.where(take, d, best)
            normal = torch.where(take[:, None], g, normal)
        return best, normal / normal.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def project_strands_torch(points: torch.Tensor, roots: torch.Tensor, rest_len: torch.Tensor, collider: TorchCollider,
                          pose: HeadPose, rounds: int = 2, margin: float = 1e-3) -> torch.Tensor:
    """The projection on tensors (any device): ``points [S, V, 3]``, ``roots [S, 3]``, ``rest_len [S, V-1]``."""
    x = points.clone()
    S, V = x.shape[:2]
    for _ in range(rounds):
        x[:, 0] = roots
        flat = x[:, 1:].reshape(-1, 3)
        d, n = collider.sdf(flat, pose)
        push = torch.clamp(margin - d, min=0)[:, None] * n
        x[:, 1:] = (flat + push).view(S, V - 1, 3)
        out = [x[:, 0]]
        for i in range(1, V):  # follow-the-leader: V small sequential steps over all strands at once
            dv = x[:, i] - out[-1]
            nrm = dv.norm(dim=-1, keepdim=True)
            out.append(out[-1] + torch.where(nrm > 1e-12, dv / nrm.clamp_min(1e-12), torch.zeros_like(dv)) * rest_len[:, i - 1:i])
        x = torch.stack(out, 1)
    return x
