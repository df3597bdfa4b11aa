"""Input checks of the public entry points, with messages that name the problem."""

from __future__ import annotations

import torch

__all__ = ["RANGE_TOLERANCE", "check_image", "check_image_layout", "check_points"]

#: how far pixel values may stray outside [0, 1] (rounding, resampling) before an image is refused: one 8-bit level
RANGE_TOLERANCE = 1.0 / 255.0


def check_image(image: torch.Tensor, name: str = "image") -> torch.Tensor:
    """Refuse anything but a finite float image batch :math:`(B, 1, H, W)` or :math:`(B, 3, H, W)` in [0, 1]; return
    each image's contrast, read in the same pass over the pixels.

    kornia's contract is [0, 1]: an image in 0..255, [-1, 1] or ImageNet-normalised would run on the wrong scale (the
    network normalises [0, 1] input with ImageNet's statistics), so values beyond :data:`RANGE_TOLERANCE` outside it
    are refused.

    Returns:
        each image's contrast :math:`(B,)`: the largest dynamic range (maximum minus minimum) of its channels, 0 for
        a uniform image of any colour.

    Example:
        >>> ramp = torch.linspace(0.2, 0.7, 8).expand(3, 8, 8)  # one in every channel
        >>> check_image(torch.stack([torch.full((3, 8, 8), 0.5), ramp]))
        tensor([0.0000, 0.5000])
        >>> check_image(torch.full((1, 3, 8, 8), 255.0))
        Traceback (most recent call last):
        ...
        ValueError: image must hold values in [0, 1] (kornia's convention), got [255, 255]: divide 0..255 images by 255
    """
    check_image_layout(image, name)
    # one aminmax per image plane: as fast as one over the batch (one along a dim is many times slower)
    extremes = torch.stack([torch.stack(torch.aminmax(plane)) for picture in image.detach() for plane in picture])
    extremes = extremes.view(*image.shape[:2], 2)
    low, high = float(extremes[..., 0].min()), float(extremes[..., 1].max())
    if low != low or high != high or abs(low) == float("inf") or abs(high) == float("inf"):
        raise ValueError(f"{name} contains NaN or Inf pixels")
    if low < -RANGE_TOLERANCE or high > 1.0 + RANGE_TOLERANCE:
        hint = (
            "divide 0..255 images by 255" if high > 2.0 else "undo any normalisation, or clamp(0, 1) after resampling"
        )
        raise ValueError(
            f"{name} must hold values in [0, 1] (kornia's convention), got [{low:.4g}, {high:.4g}]: {hint}"
        )
    return (extremes[..., 1] - extremes[..., 0]).amax(dim=1)


def check_image_layout(image: torch.Tensor, name: str = "image") -> None:
    """Refuse anything but a non-empty float tensor :math:`(B, 1, H, W)` or :math:`(B, 3, H, W)`: what
    :func:`check_image` checks without reading a pixel, for entry points that pass the image on to one that does."""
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


def check_points(points: torch.Tensor, batch_size: int, name: str = "points") -> None:
    """Refuse anything but finite float points :math:`(B, N, 2)` with the image's batch size."""
    if not isinstance(points, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(points).__name__}")
    if points.ndim != 3 or points.shape[-1] != 2 or points.shape[0] != batch_size:
        raise ValueError(f"{name} must have shape ({batch_size}, N, 2), got {tuple(points.shape)}")
    if not points.is_floating_point():
        raise TypeError(f"{name} must be a float tensor, got dtype {points.dtype}")
    if points.numel() and not torch.compiler.is_compiling() and not torch.isfinite(points).all():  # eager only
        raise ValueError(f"{name} contains NaN or Inf coordinates")
