"""The coarse stage: blocks of grid points, described by their mean descriptor, matched exhaustively."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ..matching import descriptor_matcher

__all__ = ["CoarseMatcher", "block_sums"]


class CoarseMatcher(nn.Module):
    r"""Match the ``cell x cell`` blocks of two grids by their unit mean descriptors, with a kornia
    ``DescriptorMatcher`` (few blocks, so the exhaustive distances are cheap).

    Args:
        cell: the side of a block, in grid points.
        mode: the ``DescriptorMatcher`` mode; ``threshold`` its ratio (see
            :func:`~rdn_kornia.matching.descriptor_matcher`).

    Shape:
        - Input: unit descriptors :math:`(R_i, C_i, D)` at pixels :math:`(R_i, C_i, 2)` of each grid.
        - Output: the matched blocks' mean pixels in image 0 and image 1, :math:`(K, 2)` each.

    Example:
        >>> grid = torch.stack(torch.meshgrid(torch.arange(8.0), torch.arange(8.0), indexing="xy"), -1) * 4 + 2
        >>> descriptors = F.normalize(torch.randn(8, 8, 16), dim=-1)
        >>> from0, to1 = CoarseMatcher()(descriptors, grid, descriptors, grid)
        >>> torch.equal(from0, to1), from0.shape
        (True, torch.Size([4, 2]))
    """

    def __init__(self, cell: int = 4, mode: str = "mnn", threshold: float | None = None) -> None:
        super().__init__()
        self.cell = cell
        self.matcher = descriptor_matcher(mode, threshold)

    def blocks(self, descriptors: torch.Tensor, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The unit mean descriptors :math:`(N_b, D)` and mean pixels :math:`(N_b, 2)` of the blocks of a grid
        :math:`(R, C, D)`, :math:`(R, C, 2)` (edge blocks hold fewer points)."""
        counts = block_sums(torch.ones_like(points[..., :1]), self.cell)
        return F.normalize(block_sums(descriptors, self.cell), dim=-1), block_sums(points, self.cell) / counts

    def forward(
        self, descriptors0: torch.Tensor, points0: torch.Tensor, descriptors1: torch.Tensor, points1: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        blocks0, centres0 = self.blocks(descriptors0, points0)
        blocks1, centres1 = self.blocks(descriptors1, points1)
        _, coarse = self.matcher(blocks0, blocks1)
        return centres0[coarse[:, 0]], centres1[coarse[:, 1]]


def block_sums(grid: torch.Tensor, cell: int) -> torch.Tensor:
    """The sums :math:`(N_b, K)` over the ``cell x cell`` blocks of a grid :math:`(R, C, K)` (zero-padded to whole
    blocks), blocks row-major: rows first, then columns, each a reduction over contiguous memory."""
    rows, cols, size = grid.shape
    if rows % cell or cols % cell:  # F.pad copies the grid even when it pads nothing
        grid = F.pad(grid, (0, 0, 0, -cols % cell, 0, -rows % cell))
    grid = grid.view(-1, cell, grid.shape[1], size).sum(1)
    return grid.view(grid.shape[0], -1, cell, size).sum(2).flatten(0, 1)
