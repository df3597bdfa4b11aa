"""Pixel grids and pixel conventions.

One convention inside the library, kornia's: the centre of the top-left pixel is ``(0, 0)``, points are ``(x, y)``.
Conversions to other conventions (COLMAP / D2-Net put the top-left pixel corner at ``(0, 0)``) live here and are
used only where data enter or leave the library.
"""

from __future__ import annotations

import torch

__all__ = [
    "coordinate_dtype",
    "from_pixel_corner",
    "grid_points",
    "grid_shape",
    "neighbourhood",
    "scale_points",
    "scaling_homography",
    "to_pixel_corner",
]


def coordinate_dtype(image_dtype: torch.dtype) -> torch.dtype:
    """The dtype of pixel coordinates for images of ``image_dtype``: its float type, but at least float32 (bfloat16
    holds only every 4th pixel position at x = 512, float16 every half pixel)."""
    return torch.promote_types(image_dtype, torch.float32)


def grid_shape(height: int, width: int, stride: int, offset: int | None = None) -> tuple[int, int]:
    """Number of grid rows and columns of :func:`grid_points` for an image of ``height`` x ``width``."""
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    offset = stride // 2 if offset is None else offset
    return max(0, (height - offset + stride - 1) // stride), max(0, (width - offset + stride - 1) // stride)


def grid_points(
    height: int,
    width: int,
    stride: int,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
    offset: int | None = None,
) -> torch.Tensor:
    """Integer pixel positions of a uniform grid: ``stride * i + offset`` inside the image (``offset`` defaults to
    ``stride // 2``).

    Grid points are integer pixels so that a descriptor sampled at one equals the dense map at that pixel, and two
    images shifted by a multiple of ``stride`` share their grid.

    Returns:
        Points ``(x, y)`` in row-major order, shape :math:`(N, 2)` with ``N = rows * cols`` of :func:`grid_shape`.
    """
    offset = stride // 2 if offset is None else offset
    rows, cols = grid_shape(height, width, stride, offset)
    ys = torch.arange(rows, device=device, dtype=dtype) * stride + offset
    xs = torch.arange(cols, device=device, dtype=dtype) * stride + offset
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([gx.reshape(-1), gy.reshape(-1)], dim=-1)


def neighbourhood(points: torch.Tensor, step: int = 1, radius: int = 1) -> torch.Tensor:
    """The ``(2 radius + 1)^2`` points ``step`` pixels apart centred on each point :math:`(..., 2)`, row-major (rows
    of equal ``y``): :math:`(..., (2 radius + 1)^2, 2)`."""
    side = torch.arange(-radius, radius + 1, dtype=points.dtype, device=points.device) * step
    offsets = torch.stack(torch.meshgrid(side, side, indexing="xy"), dim=-1).reshape(-1, 2)
    return points.unsqueeze(-2) + offsets


def from_pixel_corner(points: torch.Tensor) -> torch.Tensor:
    """COLMAP / D2-Net coordinates (top-left pixel corner at 0) to kornia's pixel-centre coordinates."""
    return points - 0.5


def to_pixel_corner(points: torch.Tensor) -> torch.Tensor:
    """Kornia's pixel-centre coordinates to COLMAP / D2-Net coordinates (top-left pixel corner at 0)."""
    return points + 0.5


def scale_points(points: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """Points ``(..., 2)`` of an image resized by ``scale = (s_x, s_y)``: ``x' = s_x (x + 0.5) - 0.5`` (hloc's rule).

    Example:
        >>> scale_points(torch.tensor([[0.0, 1.0]]), torch.tensor([2.0, 2.0]))
        tensor([[0.5000, 2.5000]])
    """
    return from_pixel_corner(to_pixel_corner(points) * scale)


def scaling_homography(scale: torch.Tensor) -> torch.Tensor:
    """The pixel map :math:`(3, 3)` (float64) of resizing an image by ``scale = (s_x, s_y)``, shape :math:`(2,)`.

    Resizing scales the image's corners, so in kornia's pixel-centre convention ``x' = s_x (x + 0.5) - 0.5``.

    Example:
        >>> scaling_homography(torch.tensor([0.5, 0.5]))
        tensor([[ 0.5000,  0.0000, -0.2500],
                [ 0.0000,  0.5000, -0.2500],
                [ 0.0000,  0.0000,  1.0000]], dtype=torch.float64)
    """
    if scale.shape != (2,):
        raise ValueError(f"scale must be (s_x, s_y) of shape (2,), got shape {tuple(scale.shape)}")
    scale = scale.double()
    matrix = torch.diag(torch.cat([scale, scale.new_ones(1)]))
    matrix[:2, 2] = 0.5 * scale - 0.5
    return matrix
