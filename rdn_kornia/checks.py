"""Input checks of the public entry points, with messages that name the problem."""

from __future__ import annotations

import torch

__all__ = ["check_image", "check_points"]


def check_image(image: torch.Tensor, name: str = "image") -> None:
    """Refuse anything but a finite float image batch :math:`(B, 1, H, W)` or :math:`(B, 3, H, W)` with H, W >= 1."""
    if not isinstance(image, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(image).__name__}")
    if image.ndim != 4:
        raise ValueError(f"{name} must have shape (B, C, H, W), got {tuple(image.shape)} (rank {image.ndim})")
    if image.shape[1] not in (1, 3):
        raise ValueError(f"{name} must have 1 (grey) or 3 (RGB) channels, got {image.shape[1]} in {tuple(image.shape)}")
    if not image.is_floating_point():
        raise TypeError(f"{name} must be a float tensor in [0, 1], got dtype {image.dtype}; divide uint8 images by 255")
    if image.numel() == 0:
        raise ValueError(f"{name} is empty: shape {tuple(image.shape)}")
    if not torch.isfinite(image).all():
        raise ValueError(f"{name} contains NaN or Inf pixels")


def check_points(points: torch.Tensor, batch_size: int, name: str = "points") -> None:
    """Refuse anything but float points :math:`(B, N, 2)` with the image's batch size."""
    if points.ndim != 3 or points.shape[-1] != 2 or points.shape[0] != batch_size:
        raise ValueError(f"{name} must have shape ({batch_size}, N, 2), got {tuple(points.shape)}")
    if not points.is_floating_point():
        raise TypeError(f"{name} must be a float tensor, got dtype {points.dtype}")
