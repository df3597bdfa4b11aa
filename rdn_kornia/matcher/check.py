"""The neighbours' check: a refined match is kept where the affine fit to its neighbours' matches agrees with it."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ..feature import GRID_STRIDE
from .grids import grid_stride

__all__ = ["MIN_SUPPORT", "SUPPORT_GATE", "NeighbourCheck", "affine_residuals"]

SUPPORT_GATE = 3.0  # pixels (at least the check's bound): neighbours the first fit misses by more leave the second
MIN_SUPPORT = 6  # a match with fewer matched neighbours is not kept by the check


class NeighbourCheck(nn.Module):
    r"""Keep a refined match when its image-1 point lies within ``max_residual`` pixels of where an affine map,
    fitted by least squares to the matches of the image-0 grid points around it, puts it (refitted once without the
    neighbours it misses by more than :data:`SUPPORT_GATE` pixels): a motion-smoothness test in the spirit of GMS.
    The bound grows with the stride on grids wider than stride 4, whose refinement is coarser.

    A match needs :data:`MIN_SUPPORT` matched neighbours to be verified. Where the motion is not locally smooth
    (depth edges, wide baselines) a pair's mutual matches are too sparse for that, and the check would reject all of
    them, the right ones with the wrong: where it keeps fewer than ``unchecked_below`` of a pair's matches, it keeps
    every match of the pair instead, for a robust estimator to sort.

    Args:
        max_residual: the bound in pixels on a stride-4 grid.
        radius: the half-side ``r``, in grid points, of the ``(2 r + 1) x (2 r + 1)`` neighbourhood of the fit.
        unchecked_below: the number of matches kept below which they are too few to trust the check; ``None``: the
            check always applies.

    Shape:
        - Input: the grids :math:`(R_i, C_i, 2)`, the matches' flat indices ``index0`` :math:`(M,)` into the image-0
          grid and their refined image-1 points :math:`(M, 2)`.
        - Output: which matches pass, :math:`(M,)` bool.
    """

    def __init__(self, max_residual: float = 1.0, radius: int = 3, unchecked_below: int | None = None) -> None:
        super().__init__()
        self.max_residual, self.radius, self.unchecked_below = max_residual, radius, unchecked_below

    def residual_limit(self, points1: torch.Tensor) -> float:
        """The bound in pixels for the refined points of an image-1 grid :math:`(R, C, 2)`."""
        return self.max_residual * max(float(grid_stride(points1).max()) / GRID_STRIDE, 1.0)

    def forward(
        self,
        points0: torch.Tensor,
        index0: torch.Tensor,
        points1: torch.Tensor,
        keypoints1: torch.Tensor,
        fallback: bool = True,
    ) -> torch.Tensor:
        """``fallback=False``: the matches the check verifies, even where :meth:`falls_back`."""
        limit = self.residual_limit(points1)
        kept = affine_residuals(points0, index0, keypoints1, self.radius, max(limit, SUPPORT_GATE)) <= limit
        if fallback and self.falls_back(int(kept.sum())):
            return torch.ones_like(kept)
        return kept

    def falls_back(self, verified: int) -> bool:
        """Whether matches of which the check verifies ``verified`` are kept all, unchecked (``unchecked_below``)."""
        return self.unchecked_below is not None and verified < self.unchecked_below


def affine_residuals(
    points0: torch.Tensor, index0: torch.Tensor, keypoints1: torch.Tensor, radius: int, gate: float = SUPPORT_GATE
) -> torch.Tensor:
    """How far, in pixels :math:`(M,)` float32, each match's image-1 point :math:`(M, 2)` lies from where an affine map
    fitted to the other matches of the ``(2 radius + 1)^2`` image-0 grid points around it puts it (refitted once
    without the neighbours whose own residual exceeds ``gate`` pixels); ``inf`` with fewer than :data:`MIN_SUPPORT`.

    ``index0`` :math:`(M,)` holds the matches' flat indices into the regular image-0 grid ``points0`` :math:`(R, C, 2)`,
    each at most once. The least-squares sums of every grid point are convolutions of the matched grid with fixed
    kernels, so the check costs a few small convolutions, not a solve per match."""
    rows, cols = points0.shape[:2]
    device = keypoints1.device
    dtype = torch.float32 if device.type == "cpu" else torch.float64  # no TF32 convolutions of pixel sums elsewhere
    steps = torch.arange(-radius, radius + 1, dtype=dtype, device=device)
    dy, dx = torch.meshgrid(steps, steps, indexing="ij")  # neighbour offsets in grid steps: the fit's value at the
    one = torch.ones_like(dx)  # match is the same in any units
    one[radius, radius] = 0  # the match itself is not fitted
    moments = torch.stack([one, dx, dy, dx * dx, dx * dy, dy * dy])[:, None]  # (6, 1, 2 radius + 1, 2 radius + 1)
    # displacements, not positions, keep the sums small
    moved = (keypoints1.to(dtype) - points0.reshape(-1, 2)[index0].to(dtype)).T  # (2, M)
    moved_grid = moved.new_zeros(2, rows * cols).index_copy_(1, index0, moved)  # zero where nothing matched
    matched = torch.zeros(rows * cols, dtype=dtype, device=device)
    matched[index0] = 1.0
    residuals = None
    for _ in range(2):
        weights = matched.clone()
        if residuals is not None:
            weights[index0] = (residuals <= gate).to(dtype)
        grids = torch.cat([weights[None], weights[None] * moved_grid])
        sums = F.conv2d(grids.view(3, 1, rows, cols), moments, padding=radius).view(3, 6, -1)[..., index0]
        total, sx, sy, sxx, sxy, syy = sums[0]  # (M,) each, the normal matrix [[sxx, sxy, sx], [sxy, syy, sy], ...]
        # the fit's shift, the last row of the inverse normal matrix times the right-hand side (cofactors)
        c_x, c_y, c_1 = sxy * sy - syy * sx, sxy * sx - sxx * sy, sxx * syy - sxy * sxy
        det = sxx * (syy * total - sy * sy) + sxy * (sy * sx - sxy * total) + sx * c_x
        shift = (c_x * sums[1:, 1] + c_y * sums[1:, 2] + c_1 * sums[1:, 0]) / det  # (2, M)
        residuals = (moved - shift).norm(dim=0)
        residuals = residuals.masked_fill((total < MIN_SUPPORT) | ~(det.abs() > 1e-9), float("inf"))
    return residuals.float()
