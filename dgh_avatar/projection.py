"""The collision / length projection of Stage I outputs, fast: numba on the CPU, torch on the GPU.

Same rule as the reference :meth:`dgh_avatar.dynamics.HairDynamics.project` (kept as the plain
implementation the tests compare with): ``rounds`` times, pin the roots to the head, push every
other point whose body SDF is below ``margin`` out along the SDF's unit gradient to ``margin``, and
restore every segment's rest length from root to tip (follow-the-leader).

For a :class:`~dgh_avatar.sim.BodyCollider` (two SDF grids, head and torso, body = their min) the
fused kernel differs from the reference in two ways, both for hair caught where the posed head meets
the torso (the learned layer's soak: 2.29% of points inside at a head turned 69 degrees and bowed 23
towards the shoulder, where the model's raw output lies up to 3 cm inside and 127 points lie inside
both grids): a point is pushed out of both parts at once (the shortest move that satisfies both
linearised SDFs, not the gradient of the min, which points into the other part), and a strand that a
round still had to push gets further rounds (up to ``max_rounds``), since follow-the-leader after a
deep push pulls points back in. A strand with nothing to push after ``rounds`` is as before.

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
from .sim.kernels import _lower_bound
from .volume import _trilinear_one

MAX_ROUNDS = 16
"""Most rounds of the collider projection for a strand that keeps being pushed (one in contact after
follow-the-leader pulled it back in; measured at the soak's worst pose, frame 583 of the seed-7
random motion: see tests/test_projection_crevice.py)."""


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


@numba.njit(cache=True, inline="always")
def _part_sdf(vol, lo, inv, R, moving, x0, x1, x2, cutoff):
    """One collider part at world ``x``: (sdf, unit world normal, evaluated). The head part (``moving``)
    is sampled in the head frame ``R^T (x - T)`` (``x`` already minus ``T``) and its gradient turned back
    by ``R``; a part whose cheap lower bound is above ``cutoff`` is not evaluated (sdf = +inf)."""
    if moving:
        h0 = R[0, 0] * x0 + R[1, 0] * x1 + R[2, 0] * x2
        h1 = R[0, 1] * x0 + R[1, 1] * x1 + R[2, 1] * x2
        h2 = R[0, 2] * x0 + R[1, 2] * x1 + R[2, 2] * x2
    else:
        h0, h1, h2 = x0, x1, x2
    if _lower_bound(vol, lo, inv, h0, h1, h2) > cutoff:
        return np.inf, 0.0, 1.0, 0.0, False
    d, gx, gy, gz = _trilinear_one(vol, lo, inv, h0, h1, h2, True)
    if moving:
        gx, gy, gz = (R[0, 0] * gx + R[0, 1] * gy + R[0, 2] * gz, R[1, 0] * gx + R[1, 1] * gy + R[1, 2] * gz,
                      R[2, 0] * gx + R[2, 1] * gy + R[2, 2] * gz)
    n = np.sqrt(gx * gx + gy * gy + gz * gz)
    if n > 1e-12:
        return d, gx / n, gy / n, gz / n, True
    return d, 0.0, 1.0, 0.0, True


@numba.njit(cache=True, inline="always")
def _push_two_parts(x, s, i, R, T, has_head, hvol, hlo, hinv, has_torso, tvol, tlo, tinv, margin, trigger):
    """Move point ``x[s, i]`` out of both collider parts to ``margin`` if it is below ``trigger``
    (<= ``margin``) in either -> whether it moved.

    The body is min(head, torso). Where the posed head meets the torso (a head turned and bowed
    towards the shoulder) the two grids overlap, and the gradient of the min is the gradient of one
    part: pushing along it alone moves a point from one part into the other. So the push is the
    shortest displacement ``delta`` with ``d_k + n_k . delta >= margin`` for both parts (each SDF
    linearised at the point; the other part is evaluated only if the first push could reach it).
    With one part near, that is the plain push ``(margin - d) n``."""
    x0, x1, x2 = np.float64(x[s, i, 0]), np.float64(x[s, i, 1]), np.float64(x[s, i, 2])
    dh, hx, hy, hz, eh = np.inf, 0.0, 1.0, 0.0, False
    dt, tx, ty, tz, et = np.inf, 0.0, 1.0, 0.0, False
    if has_head:
        dh, hx, hy, hz, eh = _part_sdf(hvol, hlo, hinv, R, True, x0 - T[0], x1 - T[1], x2 - T[2], margin)
    if has_torso:
        dt, tx, ty, tz, et = _part_sdf(tvol, tlo, tinv, R, False, x0, x1, x2, margin)
    if not (dh < trigger or dt < trigger):
        return False
    if has_head and not eh:  # the first push may reach the part skipped above
        dh, hx, hy, hz, eh = _part_sdf(hvol, hlo, hinv, R, True, x0 - T[0], x1 - T[1], x2 - T[2], 2 * margin - dt)
    if has_torso and not et:
        dt, tx, ty, tz, et = _part_sdf(tvol, tlo, tinv, R, False, x0, x1, x2, 2 * margin - dh)
    ch, ct = margin - dh, margin - dt  # the push each constraint asks along its normal (<= 0: satisfied)
    g = hx * tx + hy * ty + hz * tz
    if ch >= ct:  # the deeper part first: its plain push, if that also satisfies the other
        a, b = ch, 0.0
        if ch * g < ct:
            a = -1.0
    else:
        a, b = 0.0, ct
        if ct * g < ch:
            a = -1.0
    if a < 0.0:  # both constraints active: delta = a n_h + b n_t with n_k . delta = c_k
        det = 1.0 - g * g
        if det > 1e-3:
            a, b = (ch - g * ct) / det, (ct - g * ch) / det
        elif ch >= ct:  # (anti)parallel normals, a gap thinner than the margin: out of the deeper part
            a, b = ch, 0.0
        else:
            a, b = 0.0, ct
    x[s, i, 0] += a * hx + b * tx
    x[s, i, 1] += a * hy + b * ty
    x[s, i, 2] += a * hz + b * tz
    return True


@numba.njit(cache=True, parallel=True)
def _project_collider(x, roots, rest_len, R, T, has_head, hvol, hlo, hinv, has_torso, tvol, tlo, tinv, rounds,
                      max_rounds, margin):
    """The whole projection for a collider body, one strand per task, in place on ``x [S, V, 3]``.
    Per strand it is the reference's order (push every point of the round, then follow-the-leader),
    since strands do not interact: ``rounds`` rounds, then more (up to ``max_rounds``) while a round
    still finds a point to push: follow-the-leader after a deep push can pull points back in."""
    S, V = x.shape[0], x.shape[1]
    for s in numba.prange(S):
        for r in range(max(rounds, max_rounds)):
            x[s, 0, 0], x[s, 0, 1], x[s, 0, 2] = roots[s, 0], roots[s, 1], roots[s, 2]
            pushed = False
            # past ``rounds`` only points below half the margin are pushed (still to the margin): points
            # that follow-the-leader left a hair under the margin would otherwise cost rounds for nothing
            trigger = margin if r < rounds else 0.5 * margin
            for i in range(1, V):
                if _push_two_parts(x, s, i, R, T, has_head, hvol, hlo, hinv, has_torso, tvol, tlo, tinv, margin,
                                   trigger):
                    pushed = True
            if r >= rounds and not pushed:
                break  # x is the last follow-the-leader output and nothing is below half the margin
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
                    rounds: int = 2, margin: float = 1e-3, max_rounds: int = MAX_ROUNDS) -> np.ndarray:
    """The projection of the module docstring on the CPU -> ``[S, V, 3]`` float32 (collider bodies: a
    strand goes on past ``rounds`` while a round pushes, up to ``max_rounds``; other bodies: ``rounds``)."""
    from .dynamics import _sdf_gradient
    from .models.volumes import body_sdf
    from .sim import BodyCollider

    x = np.array(points, np.float32, copy=True, order="C")
    S, V = x.shape[:2]
    rl = np.ascontiguousarray(rest_len, np.float64)
    if isinstance(body, BodyCollider):
        M = pose.matrix()
        _project_collider(x, np.ascontiguousarray(roots, np.float32), rl, np.ascontiguousarray(M[:3, :3]),
                          np.ascontiguousarray(M[:3, 3]), *body.kernel_args(), int(rounds), int(max_rounds), float(margin))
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
        self._volumes = []  # (4-channel volume, lo, hi, moves with the head)
        for part, moving in ((collider.head, True), (collider.torso, False)):
            if part is None:
                continue
            v = np.asarray(part.volume, np.float64)
            g = np.gradient(v, *part.grid.size)  # world units per axis
            vol = torch.as_tensor(np.stack([v, *g]).astype(np.float32), device=self.device)[None]  # [1, 4, X, Y, Z]
            lo = torch.as_tensor(part.grid.min + 0.5 * part.grid.size, dtype=torch.float32, device=self.device)
            hi = torch.as_tensor(part.grid.max - 0.5 * part.grid.size, dtype=torch.float32, device=self.device)
            self._volumes.append((vol, lo, hi, moving))

    def parts(self, points: torch.Tensor, pose: HeadPose) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """World ``points [N, 3]`` -> per part (SDF ``[N]``, unit normal ``[N, 3]``), on the device."""
        import torch.nn.functional as F

        M = torch.as_tensor(pose.matrix(), dtype=torch.float32, device=self.device)
        R, T = M[:3, :3], M[:3, 3]
        out = []
        for vol, lo, hi, moving in self._volumes:
            q = (points - T) @ R if moving else points  # head frame: R^T (x - T), row vectors
            u = (q - lo) / (hi - lo) * 2 - 1  # [-1, 1] over the voxel centres
            s = F.grid_sample(vol, u.flip(-1).view(1, -1, 1, 1, 3), mode="bilinear", padding_mode="border",
                              align_corners=True).view(4, -1)
            outside = (torch.clamp(lo - q, min=0) + torch.clamp(q - hi, min=0)).norm(dim=-1)
            g = s[1:].T
            if moving:
                g = g @ R.T
            out.append((s[0] + outside, g / g.norm(dim=-1, keepdim=True).clamp_min(1e-12)))
        return out

    def sdf(self, points: torch.Tensor, pose: HeadPose) -> tuple[torch.Tensor, torch.Tensor]:
        """World ``points [N, 3]`` -> (SDF ``[N]``, unit normal ``[N, 3]``): the nearest part's."""
        best = torch.full((points.shape[0],), 1e30, device=self.device)
        normal = torch.zeros_like(points)
        normal[:, 1] = 1.0
        for d, n in self.parts(points, pose):
            take = d < best
            best = torch.where(take, d, best)
            normal = torch.where(take[:, None], n, normal)
        return best, normal

    def push(self, points: torch.Tensor, pose: HeadPose, margin: float, trigger: float | None = None) -> torch.Tensor:
        """The displacement ``[N, 3]`` that moves ``points`` below ``trigger`` (default ``margin``) in a part
        out of every part to ``margin``: for two parts the shortest one satisfying both linearised SDFs
        (as the CPU kernel's ``_push_two_parts``); zero for the other points."""
        parts = self.parts(points, pose)
        c = [margin - d for d, _ in parts]  # push each part asks along its normal (<= 0: satisfied)
        need = margin - (margin if trigger is None else trigger)  # a point moves if some c_k > need
        if len(parts) == 1:
            return torch.where((c[0] > need)[:, None], c[0][:, None] * parts[0][1], torch.zeros_like(points))
        (n1, n2), (c1, c2) = (parts[0][1], parts[1][1]), c
        g = (n1 * n2).sum(-1)
        first = c1 >= c2  # the deeper part's plain push, where it also satisfies the other part
        a = torch.where(first, c1, torch.zeros_like(c1))
        b = torch.where(first, torch.zeros_like(c2), c2)
        both = torch.where(first, c1 * g < c2, c2 * g < c1)
        det = 1 - g * g
        solve = both & (det > 1e-3)  # both active: a n1 + b n2 with n_k . delta = c_k
        a = torch.where(solve, (c1 - g * c2) / det.clamp_min(1e-3), a)
        b = torch.where(solve, (c2 - g * c1) / det.clamp_min(1e-3), b)
        inside = torch.maximum(c1, c2) > need
        return torch.where(inside[:, None], a[:, None] * n1 + b[:, None] * n2, torch.zeros_like(points))


def project_strands_torch(points: torch.Tensor, roots: torch.Tensor, rest_len: torch.Tensor, collider: TorchCollider,
                          pose: HeadPose, rounds: int = 2, margin: float = 1e-3,
                          max_rounds: int = MAX_ROUNDS) -> torch.Tensor:
    """The projection on tensors (any device): ``points [S, V, 3]``, ``roots [S, 3]``, ``rest_len [S, V-1]``;
    after ``rounds``, further rounds (up to ``max_rounds``) while some point is still pushed (a strand
    with nothing to push is unchanged by another round, up to rounding, as on the CPU)."""
    x = points.clone()
    S, V = x.shape[:2]
    for r in range(max(rounds, max_rounds)):
        x[:, 0] = roots
        flat = x[:, 1:].reshape(-1, 3)
        push = collider.push(flat, pose, margin, margin if r < rounds else 0.5 * margin)  # as on the CPU
        if r >= rounds and not bool((push != 0).any()):
            break
        x[:, 1:] = (flat + push).view(S, V - 1, 3)
        out = [x[:, 0]]
        for i in range(1, V):  # follow-the-leader: V small sequential steps over all strands at once
            dv = x[:, i] - out[-1]
            nrm = dv.norm(dim=-1, keepdim=True)
            out.append(out[-1] + torch.where(nrm > 1e-12, dv / nrm.clamp_min(1e-12), torch.zeros_like(dv)) * rest_len[:, i - 1:i])
        x = torch.stack(out, 1)
    return x
