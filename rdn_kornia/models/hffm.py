"""HFFM, the high-level feature fusion module: spatial-pyramid average pooling fused pointwise with FEN's output."""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from ..geometry import to_pixel_corner
from .fen import LATTICE_STRIDE, lattice_samples

__all__ = ["HFFM", "cell_means", "lattice_cell_means", "sample_upsampled", "size_tensor"]


def size_tensor(like: torch.Tensor, x: int, y: int) -> torch.Tensor:
    """``like.new_tensor([x, y])`` that keeps traced / exported sizes symbolic (``new_tensor`` bakes them in)."""
    return torch.stack([like.new_full((), x), like.new_full((), y)])


def sample_upsampled(
    pooled: Sequence[torch.Tensor], points: torch.Tensor, height: int, width: int
) -> list[torch.Tensor]:
    """Values of each of ``pooled`` bilinearly upsampled to ``height`` x ``width`` (``align_corners=False``), at
    ``points``.

    Equals ``F.interpolate(cells, (height, width), mode="bilinear")`` read at integer points, without building the
    upsampled maps; the sampling grid is computed once for all maps.

    Args:
        pooled: small maps :math:`(B, C, h, w)`, of any sizes.
        points: pixel positions ``(x, y)`` of the upsampled image :math:`(B, N, 2)`.

    Returns:
        one :math:`(B, C, N, 1)` per map.
    """
    scale = size_tensor(points, width, height)
    grid = (2.0 * to_pixel_corner(points) / scale - 1.0).unsqueeze(2)  # align_corners=False: corner coordinates
    return [F.grid_sample(cells, grid, mode="bilinear", padding_mode="border", align_corners=False) for cells in pooled]


def lattice_interpolation(cells: int, size: int, count: int, device: torch.device) -> tuple[torch.Tensor, ...]:
    """Along one axis, bilinear upsampling of ``cells`` samples to ``size`` pixels (``align_corners=False``, border
    values: the source coordinate ``(x + 0.5) cells / size - 0.5`` clamped into ``[0, cells - 1]``, which
    :func:`sample_upsampled` leaves to ``grid_sample``) read at the stride-4 lattice's pixels ``4 j + 2``,
    ``j < count``: each pixel's two source indices and the second's weight, :math:`(count,)` each."""
    pixels = torch.arange(count, device=device, dtype=torch.float32) * LATTICE_STRIDE + LATTICE_STRIDE // 2
    source = ((pixels + 0.5) * (cells / size) - 0.5).clamp(0, cells - 1)
    first = source.floor()
    return first.long(), (first + 1).clamp(max=cells - 1).long(), source - first


def interpolate_axis(
    values: torch.Tensor, dim: int, first: torch.Tensor, second: torch.Tensor, weight: torch.Tensor
) -> torch.Tensor:
    """``values`` at indices ``first`` of ``dim``, moved toward those at ``second`` by ``weight`` (all :math:`(K,)`):
    one axis of a separable bilinear interpolation (:func:`lattice_interpolation`)."""
    shape = [1] * values.ndim
    shape[dim] = -1
    start = values.index_select(dim, first)
    return start.lerp_(values.index_select(dim, second), weight.view(shape))


def cell_means(image: torch.Tensor, sizes: tuple[int, ...]) -> dict[int, torch.Tensor]:
    r"""Averages over ``k x k`` cells anchored at the origin, for each ``k`` in ``sizes`` (a last partial cell
    averages what it covers), :math:`(B, C, \lceil H / k \rceil, \lceil W / k \rceil)`.

    Equals ``F.avg_pool2d(image, k, k, ceil_mode=True)`` for every size (to float rounding), but reads the
    :math:`(B, C, H, W)` input only for the smallest size: a size that is a multiple of the size before it (in
    sorted order) pools that one's cell sums; any other size reads the input again.
    """
    height, width = image.shape[-2:]
    means: dict[int, torch.Tensor] = {}
    sums = counts = None
    finer = 0
    for size in sorted(set(sizes)):
        if finer and size % finer == 0:
            ratio = size // finer
            sums = F.avg_pool2d(sums, ratio, ratio, ceil_mode=True, divisor_override=1)
            counts = F.avg_pool2d(counts, ratio, ratio, ceil_mode=True, divisor_override=1)
            means[size] = sums / counts
        else:
            means[size] = F.avg_pool2d(image, size, size, ceil_mode=True)
            rows = (height - torch.arange(0, height, size, device=image.device)).clamp(max=size)
            columns = (width - torch.arange(0, width, size, device=image.device)).clamp(max=size)
            counts = (rows[:, None] * columns[None, :]).to(image.dtype)[None, None]
            sums = means[size] * counts
        finer = size
    return means


def lattice_cell_means(
    samples: torch.Tensor, sizes: tuple[int, ...], height: int, width: int
) -> dict[int, torch.Tensor]:
    r"""Averages over the ``k x k``-pixel cells of :func:`cell_means`, of the stride-4 grid samples inside each cell.

    Args:
        samples: a map at the pixels of ``grid_points(height, width, 4)`` (:meth:`FEN.lattice`),
            :math:`(B, C, \lceil (H - 2) / 4 \rceil, \lceil (W - 2) / 4 \rceil)`, at least one sample.
        sizes: cell sizes, multiples of 4 (a cell holds ``(k / 4)^2`` samples).

    Returns:
        :math:`(B, C, \lceil H / k \rceil, \lceil W / k \rceil)` per size; a last partial cell of 1 or 2 pixels
        holds no sample and repeats the cell before it.
    """
    means = cell_means(samples, tuple(size // LATTICE_STRIDE for size in sizes))
    result = {}
    for size in sizes:
        cells = means[size // LATTICE_STRIDE]
        rows, columns = -(-height // size) - cells.shape[-2], -(-width // size) - cells.shape[-1]
        result[size] = F.pad(cells, (0, columns, 0, rows), mode="replicate") if rows or columns else cells
    return result


class _ConvBNReLU(nn.Sequential):
    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__(
            nn.Conv2d(in_channels, out_channels, 1, bias=False), nn.BatchNorm2d(out_channels), nn.ReLU(True)
        )


class HFFM(nn.Module):
    r"""Context descriptors from four average-pooling branches (PSMNet's SPP) fused with the low-level map.

    Each branch averages ``d_low`` over ``k x k``-pixel cells anchored at the image origin (a last partial cell
    averages what it covers, so any size from 1 x 1 works), maps it to ``branch_dim`` channels (1x1 conv, BN, ReLU)
    and is upsampled bilinearly. With ``lattice`` a cell averages only ``d_low`` at the stride-4 grid points inside
    it (:func:`lattice_cell_means`), which is all that :meth:`FEN.lattice` computes. The fusion of
    ``concat(d_low, branches)`` is pointwise (1x1 conv, BN, ReLU, 1x1 conv), which lets
    :class:`~rdn_kornia.models.RDN` evaluate it at N keypoints without the full map.

    ``d_high`` is L2-normalised per pixel, as FEN's ``d_low`` is, so that both halves weigh the same in RDN's 256-D
    descriptor. Without it the unbounded context half dominated the concatenation and training from scratch
    collapsed to one descriptor for every pixel (the triplet loss stuck at its margin).

    Args:
        in_dim: channels of ``d_low``.
        pool_sizes: the cell sizes in pixels.
        branch_dim: channels of each branch.
        out_dim: channels of ``d_high``.
        hidden_dim: channels between the fusion's two 1x1 convolutions (default ``out_dim``); the pointwise head's
            cost per pixel is :math:`(D_{in} + 32 \cdot |pool\_sizes|) \cdot hidden + hidden \cdot D_{out}`.
        lattice: pool the stride-4 grid samples of ``d_low`` only; ``pool_sizes`` must then be multiples of 4.

    Shape:
        - Input: :math:`(B, in\_dim, H, W)`.
        - Output: :math:`(B, out\_dim, H, W)`.
    """

    def __init__(
        self,
        in_dim: int = 128,
        pool_sizes: tuple[int, ...] = (64, 32, 16, 8),
        branch_dim: int = 32,
        out_dim: int = 128,
        lattice: bool = False,
        hidden_dim: int | None = None,
    ) -> None:
        super().__init__()
        if not pool_sizes or min(pool_sizes) < 1:
            raise ValueError(f"pool_sizes must be positive cell sizes, got {pool_sizes}")
        if lattice and any(size % LATTICE_STRIDE for size in pool_sizes):
            raise ValueError(
                f"lattice=True pools the stride-4 grid: pool_sizes must be multiples of 4, got {pool_sizes}"
            )
        hidden_dim = out_dim if hidden_dim is None else hidden_dim
        if hidden_dim < 1:
            raise ValueError(f"hidden_dim must be >= 1, got {hidden_dim}")
        self.pool_sizes = tuple(int(size) for size in pool_sizes)
        self.lattice = lattice
        self.branches = nn.ModuleList(_ConvBNReLU(in_dim, branch_dim) for _ in self.pool_sizes)
        self.fusion = nn.Sequential(
            _ConvBNReLU(in_dim + branch_dim * len(self.pool_sizes), hidden_dim), nn.Conv2d(hidden_dim, out_dim, 1)
        )

    def pool(self, d_low: torch.Tensor) -> list[torch.Tensor]:
        """Branch maps at pooled resolution, :math:`(B, branch\\_dim, \\lceil H / k \\rceil, \\lceil W / k \\rceil)`,
        of the dense :math:`(B, in\\_dim, H, W)`."""
        if self.lattice:
            return self.pool_lattice(lattice_samples(d_low), *d_low.shape[-2:])
        return self._branches(cell_means(d_low, self.pool_sizes))

    def pool_lattice(self, samples: torch.Tensor, height: int, width: int) -> list[torch.Tensor]:
        """:meth:`pool` of ``lattice=True`` from ``d_low`` at the stride-4 grid of an image of ``height`` x ``width``
        only (:func:`lattice_cell_means`)."""
        return self._branches(lattice_cell_means(samples, self.pool_sizes, height, width))

    def _branches(self, means: dict[int, torch.Tensor]) -> list[torch.Tensor]:
        return [branch(means[size]) for size, branch in zip(self.pool_sizes, self.branches)]

    def fuse(self, features: torch.Tensor) -> torch.Tensor:
        r"""Unit ``d_high`` :math:`(B, D_{out}, H, W)` from ``concat(d_low, upsampled branches)`` at the same pixels.

        ``features``: :math:`(B, D_{in} + 32 \cdot |pool\_sizes|, H, W)` for the default ``branch_dim``. The fusion
        is pointwise, so ``H, W`` may be any arrangement of pixels (e.g. :math:`K \times 1` keypoints).
        """
        return F.normalize(self.fusion(features), dim=1)

    def forward(self, d_low: torch.Tensor) -> torch.Tensor:
        size = d_low.shape[-2:]
        upsampled = [F.interpolate(pooled, size, mode="bilinear", align_corners=False) for pooled in self.pool(d_low)]
        return self.fuse(torch.cat([d_low, *upsampled], dim=1))
