"""A per-groom displacement basis over guide strands, shared by the fast Stage I models
(:mod:`dgh_avatar.models.fast`, :mod:`dgh_avatar.models.latent`).

Convention: ``canonical [S, V, 3]`` guides, ``mean [S*V*3]`` and ``basis [r, S*V*3]`` float32 tensors
(the frame, world or head, is the model's); a frame's displacement is ``mean + coeffs @ basis``.
"""
from __future__ import annotations

import torch
from torch import Tensor


class GuideBasis:
    """Mixin: needs ``canonical`` (numpy ``[S, V, 3]``), ``mean`` and ``basis`` (tensors) on the instance."""

    canonical: "object"
    mean: Tensor
    basis: Tensor

    @property
    def rank(self) -> int:
        return int(self.basis.shape[0])

    @property
    def num_guides(self) -> int:
        return int(self.canonical.shape[0])

    def restrict(self, rows: Tensor | None) -> tuple[Tensor, Tensor]:
        """(mean, basis) of the guides ``rows [G]`` only (``[G*V*3]``, ``[r, G*V*3]``, contiguous
        copies made once per groom); all guides for None."""
        if rows is None:
            return self.mean, self.basis
        S, V = self.canonical.shape[:2]
        return (self.mean.view(S, V * 3)[rows].reshape(-1).contiguous(),
                self.basis.view(-1, S, V * 3)[:, rows].reshape(self.rank, -1).contiguous())

    def displacement(self, coeffs: Tensor, mean: Tensor | None = None, basis: Tensor | None = None) -> Tensor:
        """Guide displacements ``mean + coeffs @ basis`` -> ``[G, V, 3]`` (default: all guides;
        pass :meth:`restrict`'s pair for a subset)."""
        V = self.canonical.shape[1]
        m = self.mean if mean is None else mean
        b = self.basis if basis is None else basis
        return torch.addmv(m, b.T, coeffs).view(-1, V, 3)
