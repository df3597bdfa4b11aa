"""PNG figures of an evaluation: metric curves (MMA per split, pose accuracy); matches are drawn by
:mod:`rdn_kornia.viz`.

Every figure is drawn on a bare matplotlib ``Figure`` (no pyplot, so no backend is chosen for or taken from the
caller) and written through :func:`~rdn_kornia.files.atomic_output`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

from matplotlib.figure import Figure

from ..files import atomic_output

__all__ = ["Curves", "plot_curves", "plot_curve_panels"]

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
