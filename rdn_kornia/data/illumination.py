"""Strong illumination changes: exposure, gamma and a colour cast, then noise, blur, JPEG or night-like darkening.

One code path for the real-photo benchmark's illumination sequences
(:func:`~rdn_kornia.evaluation.realphoto.write_realphoto_benchmark`) and for training views that should cover the
same range (:class:`~rdn_kornia.data.homography.HomographyPairDataset` with ``illumination > 0``), drawn from
different seeds. All randomness comes from the ``torch.Generator`` given.
"""

from __future__ import annotations

import io
import math

import numpy as np
import torch
from kornia.filters import gaussian_blur2d
from PIL import Image

__all__ = ["ILLUMINATION_EFFECTS", "illumination_change", "jpeg_roundtrip"]

ILLUMINATION_EFFECTS: tuple[str, ...] = ("none", "noise", "blur", "jpeg", "night")
"""The effects that :func:`illumination_change` applies after exposure, gamma and colour cast."""


def _uniform(generator: torch.Generator | None, low: float, high: float) -> float:
    return low + (high - low) * float(torch.rand((), generator=generator, dtype=torch.float64))


def jpeg_roundtrip(image: torch.Tensor, quality: int) -> torch.Tensor:
    """``image`` :math:`(3, H, W)` in [0, 1] encoded as an 8-bit JPEG of ``quality`` (1-95) and decoded again."""
    array = (image.clamp(0, 1) * 255).round().to(torch.uint8).permute(1, 2, 0).numpy()
    buffer = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(array)).save(buffer, format="JPEG", quality=quality)
    decoded = np.asarray(Image.open(buffer).convert("RGB"))
    return torch.from_numpy(decoded.copy()).permute(2, 0, 1).float() / 255.0


def illumination_change(image: torch.Tensor, effect: str, generator: torch.Generator | None = None) -> torch.Tensor:
    """``image`` under another exposure (gain 2^-1.2 to 2^0.8), gamma (0.6-1.7) and colour cast, then ``effect``.

    Args:
        image: :math:`(3, H, W)` in [0, 1].
        effect: one of :data:`ILLUMINATION_EFFECTS`: ``"noise"`` (Gaussian, sigma 0.01-0.05), ``"blur"`` (Gaussian,
            sigma 0.8-2.5 px), ``"jpeg"`` (quality 8-30), ``"night"`` (4-15% of the light with shot and read noise).
        generator: the only source of randomness.

    Returns:
        :math:`(3, H, W)` in [0, 1].
    """
    if effect not in ILLUMINATION_EFFECTS:
        raise ValueError(f"effect must be one of {ILLUMINATION_EFFECTS}, got {effect!r}")
    gain = 2.0 ** _uniform(generator, -1.2, 0.8)
    gamma = math.exp(_uniform(generator, math.log(0.6), math.log(1.7)))
    cast = torch.tensor([math.exp(_uniform(generator, -0.25, 0.25)) for _ in range(3)]).view(3, 1, 1)
    image = (image.clamp(0, 1) ** gamma * gain * cast).clamp(0, 1)
    if effect == "noise":
        image = image + _uniform(generator, 0.01, 0.05) * torch.randn(image.shape, generator=generator)
    elif effect == "blur":
        sigma = _uniform(generator, 0.8, 2.5)
        size = 2 * math.ceil(3 * sigma) + 1
        image = gaussian_blur2d(image[None], (size, size), (sigma, sigma))[0]
    elif effect == "jpeg":
        image = jpeg_roundtrip(image, int(_uniform(generator, 8, 30)))
    elif effect == "night":
        dark = image * _uniform(generator, 0.04, 0.15)
        shot = (dark.clamp(min=0) * _uniform(generator, 0.002, 0.006)).sqrt()
        image = (
            dark
            + shot * torch.randn(image.shape, generator=generator)
            + 0.004 * torch.randn(image.shape, generator=generator)
        )
    return image.clamp(0, 1)
