"""What the stages share about a grid of points and its descriptors."""

from __future__ import annotations

import torch

__all__ = ["dots", "grid_stride"]


def grid_stride(points: torch.Tensor) -> torch.Tensor:
    """The ``(x, y)`` spacing :math:`(2,)` of a grid :math:`(R, C, 2)` (1 along a side with one point)."""
    rows, cols = points.shape[:2]
    return (points[min(1, rows - 1), min(1, cols - 1)] - points[0, 0]).clamp(min=1)


def dots(rows0: torch.Tensor, index0: torch.Tensor, rows1: torch.Tensor, index1: torch.Tensor) -> torch.Tensor:
    """``(rows0[index0] * rows1[index1]).sum(-1)`` :math:`(M,)` for rows :math:`(N_i, D)`, by chunks of 4096 rows:
    no :math:`(M, D)` copies, which would be fresh memory to page in at every call."""
    parts = [
        torch.bmm(rows0.index_select(0, part0)[:, None], rows1.index_select(0, part1)[:, :, None]).flatten()
        for part0, part1 in zip(index0.split(4096), index1.split(4096))
    ]
    return torch.cat(parts) if parts else rows0.new_zeros(0)
