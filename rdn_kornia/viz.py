"""Pictures of matches: image pairs side by side, one row per pair, each match a line (correct green, wrong red).

Drawn with Pillow, a core dependency, so that matching two files and drawing them needs no plotting library; the
``match`` and ``demo`` commands and the evaluation's ``matches.png`` all draw here. Files are written through
:func:`~rdn_kornia.files.atomic_output`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image, ImageDraw, ImageFont

from .files import atomic_output

__all__ = ["MatchExample", "draw_matches"]

_TITLE_HEIGHT, _GAP = 22, 6  # pixels above each row for its title, and between the two images
_CORRECT, _WRONG = (0, 230, 0), (240, 30, 30)


@dataclass(frozen=True)
class MatchExample:
    """A pair and its matches, for :func:`draw_matches`.

    Attributes:
        name: the pair's title.
        image0: :math:`(1, 3, H_0, W_0)` or :math:`(1, 1, H_0, W_0)` in [0, 1].
        image1: :math:`(1, 3, H_1, W_1)` or :math:`(1, 1, H_1, W_1)` in [0, 1].
        points0: image-0 keypoints of the matches :math:`(M, 2)`, pixels (kornia's convention).
        points1: image-1 keypoints of the matches :math:`(M, 2)`.
        correct: which matches are correct (or consistent) :math:`(M,)` bool.
    """

    name: str
    image0: torch.Tensor
    image1: torch.Tensor
    points0: torch.Tensor
    points1: torch.Tensor
    correct: torch.Tensor


def _pixels(image: torch.Tensor, name: str) -> np.ndarray:
    """An image :math:`(1, C, H, W)` in [0, 1] as an ``(H, W, 3)`` uint8 array."""
    if not isinstance(image, torch.Tensor) or image.ndim != 4 or image.shape[0] != 1 or image.shape[1] not in (1, 3):
        shape = tuple(image.shape) if isinstance(image, torch.Tensor) else type(image).__name__
        raise ValueError(f"match example {name!r}: images must have shape (1, 3, H, W) or (1, 1, H, W), got {shape}")
    image = image[0].detach().float().cpu().clamp(0.0, 1.0).expand(3, -1, -1)
    return (image.permute(1, 2, 0).numpy() * 255.0 + 0.5).astype(np.uint8)


def draw_matches(
    examples: Sequence[MatchExample],
    path: str | Path,
    max_matches: int = 300,
    title: str | None = None,
    verdict: str = "correct",
) -> Path:
    """Draw the pairs one per row, each titled with its name and correct count, and write them as a PNG.

    Args:
        examples: the pairs to draw.
        path: the PNG file (replaced atomically: a failed write leaves an earlier file as it was).
        max_matches: at most this many matches per pair are drawn (evenly spaced), to keep the picture readable.
        title: a line above all rows, e.g. what the picture compares and what the colours mean.
        verdict: what a green match is, in each row's count (``"correct"``, ``"RANSAC inliers"``).

    Returns:
        ``path``.

    Example:
        >>> import tempfile
        >>> points = torch.tensor([[4.0, 4.0], [10.0, 12.0]])
        >>> example = MatchExample("a - b", torch.rand(1, 3, 32, 48), torch.rand(1, 3, 32, 40), points, points,
        ...                        torch.tensor([True, False]))
        >>> draw_matches([example], Path(tempfile.mkdtemp()) / "m.png").is_file()
        True
    """
    rows = [(_pixels(e.image0, e.name), _pixels(e.image1, e.name), e) for e in examples]
    font = ImageFont.load_default()
    header = _TITLE_HEIGHT if title else 0
    width = max([a.shape[1] + _GAP + b.shape[1] for a, b, _ in rows] + [320])
    heights = [_TITLE_HEIGHT + max(a.shape[0], b.shape[0]) for a, b, _ in rows] or [_TITLE_HEIGHT]
    canvas = Image.new("RGB", (width, header + sum(heights)), "white")
    draw = ImageDraw.Draw(canvas)
    if title:
        draw.text((4, 4), title, fill="black", font=font)
    top = header
    for (pixels0, pixels1, example), height in zip(rows, heights):
        correct = example.correct.bool().cpu()
        draw.text(
            (4, top + 4), f"{example.name}: {int(correct.sum())} / {len(correct)} correct", fill="black", font=font
        )
        offset = pixels0.shape[1] + _GAP
        canvas.paste(Image.fromarray(pixels0), (0, top + _TITLE_HEIGHT))
        canvas.paste(Image.fromarray(pixels1), (offset, top + _TITLE_HEIGHT))
        step = max(1, -(-len(correct) // max_matches))
        points0 = example.points0[::step].detach().float().cpu().tolist()
        points1 = example.points1[::step].detach().float().cpu().tolist()
        for (x0, y0), (x1, y1), good in zip(points0, points1, correct[::step].tolist()):
            line = (x0 + 0.5, top + _TITLE_HEIGHT + y0 + 0.5, offset + x1 + 0.5, top + _TITLE_HEIGHT + y1 + 0.5)
            draw.line(line, fill=_CORRECT if good else _WRONG, width=1)
        top += height
    if not rows:
        draw.text((4, header + 4), "no pairs", fill="black", font=font)
    path = Path(path)
    with atomic_output(path) as partial:
        canvas.save(partial, format="PNG")
    return path
