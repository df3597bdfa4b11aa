"""The built-in training photos: fifteen images that ship with scikit-image, split once into train and validation.

The split is fixed so that no run ever validates on an image it trained on. The three validation photos are chosen
to be unlike each other: ``coffee`` (a colour indoor scene with smooth shading and specular highlights), ``brick``
(a grey repetitive texture, the hard case for descriptors) and ``text`` (high-contrast printed characters). The other
twelve train.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Literal

import torch
from skimage import data as skimage_data

from ..image import to_tensor

__all__ = ["BUILTIN_TRAIN", "BUILTIN_VAL", "builtin_images"]

BUILTIN_VAL: tuple[str, ...] = ("brick", "coffee", "text")
BUILTIN_TRAIN: tuple[str, ...] = (
    "astronaut",
    "camera",
    "chelsea",
    "coins",
    "grass",
    "gravel",
    "hubble_deep_field",
    "immunohistochemistry",
    "moon",
    "page",
    "retina",
    "rocket",
)


@lru_cache(maxsize=None)
def _load(name: str) -> torch.Tensor:
    # Decoding once per process keeps per-sample cost at the crop and the warp, not at PNG decoding.
    return to_tensor(getattr(skimage_data, name)())[0]


def builtin_images(split: Literal["train", "val", "all"] = "train") -> list[tuple[str, torch.Tensor]]:
    """The built-in photos of one split as ``(name, image)``, grey photos repeated to RGB.

    The tensors are cached and shared between calls: treat them as read-only.

    Args:
        split: ``"train"`` (:data:`BUILTIN_TRAIN`), ``"val"`` (:data:`BUILTIN_VAL`) or ``"all"`` (both, train first).

    Returns:
        A list of ``(name, image)`` with images :math:`(3, H, W)`, float in [0, 1].

    Example:
        >>> [name for name, _ in builtin_images("val")]
        ['brick', 'coffee', 'text']
    """
    names = {"train": BUILTIN_TRAIN, "val": BUILTIN_VAL, "all": BUILTIN_TRAIN + BUILTIN_VAL}.get(split)
    if names is None:
        raise ValueError(f"split must be 'train', 'val' or 'all', got {split!r}")
    return [(name, _load(name)) for name in names]
