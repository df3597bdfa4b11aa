"""PNG figures of an evaluation: metric curves (MMA per split, pose accuracy) and match visualisations.

Every figure is drawn on a bare matplotlib ``Figure`` (no pyplot, so no backend is chosen for or taken from the
caller) and written through :func:`~rdn_kornia.files.atomic_output`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import torch
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure

from ..files import atomic_output
from .protocol import MatchExample

__all__ = ["Curves", "plot_curves", "plot_curve_panels", "plot_matches"]

Curves = Mapping[str, tuple[Sequence[float], Sequence[float]]]
"""label → ``(x, y)`` of one line."""


def _save(figure: Figure, path: str | Path) -> Path:
    path = Path(path)
    with atomic_output(path) as partial:
        figure.savefig(partial, dpi=100, format="png")
    return path


def plot_curve_panels(panels: Mapping[str, Curves], path: str | Path, xlabel: str, ylabel: str) -> Path:
    """One panel per entry of ``panels`` (title → curves), side by side, y in [0, 1], written to ``path`` as PNG.

    Example:
        >>> import tempfile
        >>> curves = {"rdn": ([1, 2, 3], [0.2, 0.5, 0.7]), "sift": ([1, 2, 3], [0.3, 0.4, 0.6])}
        >>> path = plot_curve_panels({"v": curves, "i": curves}, Path(tempfile.mkdtemp()) / "mma.png",
        ...                          "threshold [px]", "MMA")
        >>> path.is_file()
        True
    """
    figure = Figure(figsize=(5 * max(len(panels), 1), 4))
    axes = figure.subplots(1, max(len(panels), 1), squeeze=False)[0]
    for axis, (title, curves) in zip(axes, panels.items()):
        for label, (x, y) in curves.items():
            axis.plot(x, y, marker="o", markersize=3, label=label)
        axis.set(xlabel=xlabel, ylabel=ylabel, title=title, ylim=(0.0, 1.0))
        axis.grid(alpha=0.3)
        axis.legend()
    figure.tight_layout()
    return _save(figure, path)


def plot_curves(curves: Curves, path: str | Path, xlabel: str, ylabel: str, title: str = "") -> Path:
    """One line per entry of ``curves`` (label → ``(x, y)``) in one panel, y in [0, 1], written as PNG."""
    return plot_curve_panels({title: curves}, path, xlabel, ylabel)


def _check_image(image: torch.Tensor, name: str) -> torch.Tensor:
    if image.ndim != 4 or image.shape[:2] != (1, 3):
        raise ValueError(f"match example {name!r}: images must have shape (1, 3, H, W), got {tuple(image.shape)}")
    return image[0].float().cpu()


def _side_by_side(image0: torch.Tensor, image1: torch.Tensor) -> tuple[torch.Tensor, int]:
    """Both images :math:`(3, H, W)` next to each other on one canvas :math:`(H, W_0 + W_1, 3)`, and the x offset."""
    height = max(image0.shape[1], image1.shape[1])
    canvas = torch.zeros(height, image0.shape[2] + image1.shape[2], 3)
    canvas[: image0.shape[1], : image0.shape[2]] = image0.permute(1, 2, 0)
    canvas[: image1.shape[1], image0.shape[2] :] = image1.permute(1, 2, 0)
    return canvas, image0.shape[2]


def plot_matches(examples: Sequence[MatchExample], path: str | Path, max_matches: int = 300) -> Path:
    """Pairs one per row with their matches as lines, correct ones green and wrong ones red, written as PNG.

    Args:
        examples: the pairs to draw, images :math:`(1, 3, H, W)`.
        path: the PNG file.
        max_matches: at most this many matches per pair are drawn (evenly spaced), to keep the figure readable.
    """
    images = [(_check_image(e.image0, e.name), _check_image(e.image1, e.name)) for e in examples]
    rows = max(len(examples), 1)
    figure = Figure(figsize=(10, 4 * rows))
    axes = figure.subplots(rows, 1, squeeze=False)
    for axis, example, (image0, image1) in zip(axes[:, 0], examples, images):
        canvas, offset = _side_by_side(image0, image1)
        axis.imshow(canvas.clamp(0.0, 1.0).numpy())
        step = max(1, -(-example.points0.shape[0] // max_matches))
        points0, points1 = example.points0[::step], example.points1[::step]
        correct = example.correct[::step]
        segments = torch.stack([points0, points1 + torch.tensor([offset, 0.0])], dim=1).numpy()
        colours = ["lime" if good else "red" for good in correct.tolist()]
        axis.add_collection(LineCollection(segments, colors=colours, linewidths=0.6, alpha=0.8))
        axis.set_title(f"{example.name}: {int(example.correct.sum())} / {example.points0.shape[0]} correct")
        axis.axis("off")
    if not examples:
        axes[0, 0].text(0.5, 0.5, "no pairs", ha="center", va="center")
        axes[0, 0].axis("off")
    figure.tight_layout()
    return _save(figure, path)
