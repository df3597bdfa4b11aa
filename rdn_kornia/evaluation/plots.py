"""PNG figures of an evaluation: metric curves (MMA per split, pose accuracy) and match visualisations."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import torch
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure

from .protocol import MatchExample

__all__ = ["plot_curves", "plot_matches"]


def plot_curves(
    curves: Mapping[str, tuple[Sequence[float], Sequence[float]]],
    path: str | Path,
    xlabel: str,
    ylabel: str,
    title: str = "",
) -> Path:
    """One line per entry of ``curves`` (label → ``(x, y)``), y in [0, 1], written to ``path`` as PNG.

    Example:
        >>> import tempfile
        >>> path = plot_curves({"all": ([1, 2, 3], [0.2, 0.5, 0.7])}, Path(tempfile.mkdtemp()) / "mma.png",
        ...                    "threshold [px]", "MMA")
        >>> path.is_file()
        True
    """
    # a bare Figure draws to files without pyplot, so no backend is chosen for (or taken from) the caller
    figure = Figure(figsize=(5, 4))
    axis = figure.subplots()
    for label, (x, y) in curves.items():
        axis.plot(x, y, marker="o", markersize=3, label=label)
    axis.set(xlabel=xlabel, ylabel=ylabel, title=title, ylim=(0.0, 1.0))
    axis.grid(alpha=0.3)
    axis.legend()
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    return Path(path)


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
        examples: the pairs to draw.
        path: the PNG file.
        max_matches: at most this many matches per pair are drawn (evenly spaced), to keep the figure readable.
    """
    rows = max(len(examples), 1)
    figure = Figure(figsize=(10, 4 * rows))
    axes = figure.subplots(rows, 1, squeeze=False)
    for axis, example in zip(axes[:, 0], examples):
        canvas, offset = _side_by_side(example.image0.float().cpu(), example.image1.float().cpu())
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
    figure.savefig(path, dpi=100)
    return Path(path)
