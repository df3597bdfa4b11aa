"""Reading images from disk with errors that name the file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from PIL import Image, UnidentifiedImageError

__all__ = ["IMAGE_SUFFIXES", "read_image", "to_tensor"]

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".ppm", ".pgm", ".bmp", ".tif", ".tiff")


def to_tensor(array: np.ndarray) -> torch.Tensor:
    """An ``uint8`` / float array ``(H, W)`` or ``(H, W, C)`` to a float RGB tensor :math:`(3, H, W)` in [0, 1]."""
    if array.ndim == 2:
        array = np.repeat(array[..., None], 3, axis=-1)
    if array.ndim != 3 or array.shape[-1] not in (3, 4):
        raise ValueError(f"expected an image array of shape (H, W), (H, W, 3) or (H, W, 4), got {array.shape}")
    array = array[..., :3]
    tensor = torch.from_numpy(np.array(array, copy=True)).permute(2, 0, 1)  # a copy: decoded arrays may be read-only
    if array.dtype == np.uint8:
        return tensor.float() / 255.0
    return tensor.float().clamp(0.0, 1.0)


def read_image(path: str | Path) -> torch.Tensor:
    """Read an image file as a float RGB tensor :math:`(3, H, W)` in [0, 1] (grey images are repeated to RGB).

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: the file is not a readable image.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"image file not found: {path}")
    try:
        with Image.open(path) as image:
            array = np.array(image.convert("RGB"))
    except (UnidentifiedImageError, OSError, SyntaxError) as error:
        raise ValueError(f"cannot read image {path}: {error}") from error
    return to_tensor(array)
