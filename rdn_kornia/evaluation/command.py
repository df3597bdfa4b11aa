"""Evaluating one or several methods on one benchmark and writing the results to an output folder.

For one method the folder gets ``summary.json`` (all metrics), ``pairs.csv`` (one row per pair), the benchmark's
curve (``mma.png``, or ``pose_accuracy.png`` for the relative-pose protocol) and ``matches.png``. For several methods
each gets its own sub-folder, and the top folder gets ``comparison.md`` (the methods side by side, one table per
split of a homography benchmark) and the curves of all methods in one figure. Every file is written through
:func:`~rdn_kornia.files.atomic_output`. The ``rdn-kornia evaluate`` command (:mod:`rdn_kornia.cli`) builds the
pairs and the methods and calls :func:`evaluate_methods`, then prints :func:`headline` per method.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

from kornia.feature import LocalFeatureMatcher

from ..files import atomic_output, refuse_existing
from ..matching import Refiner
from ..viz import draw_matches
from .datasets import HomographyPair, PosePair
from .plots import Curves, plot_curve_panels, plot_curves
from .protocol import EvaluationResult, evaluate_homography, evaluate_relative_pose

__all__ = [
    "PROTOCOLS",
    "comparison_markdown",
    "evaluate_methods",
    "headline",
    "output_folders",
    "write_comparison_table",
]

PROTOCOLS: tuple[str, ...] = ("homography", "relative_pose")
_EVALUATE = {"homography": evaluate_homography, "relative_pose": evaluate_relative_pose}
_CURVE_FILES = {  # file name and axis labels of each protocol's curve
    "homography": ("mma.png", "threshold [px]", "mean matching accuracy"),
    "relative_pose": ("pose_accuracy.png", "pose error threshold [deg]", "fraction of pairs"),
}
_SPLIT_NAMES = {"i": "illumination (i)", "v": "viewpoint (v)", "all": "all"}


def output_folders(output: str | Path, methods: Sequence[str]) -> dict[str, Path]:
    """Where each method's results go: ``output`` itself for one method, ``output/<method>`` for several."""
    output = Path(output)
    return {method: output if len(methods) == 1 else output / method for method in methods}


def evaluate_methods(
    pairs: Iterable[HomographyPair] | Iterable[PosePair],
    methods: Mapping[str, tuple[LocalFeatureMatcher, Refiner | None]],
    output: str | Path,
    run: Mapping[str, object],
    protocol: str = "homography",
    num_examples: int = 3,
    progress: bool = True,
    overwrite: bool = False,
    method_runs: Mapping[str, Mapping[str, object]] | None = None,
) -> dict[str, dict]:
    """Evaluate every method on the same pairs and write the results (see the module docstring for the files).

    Args:
        pairs: the benchmark's pairs, images :math:`(1, 3, H, W)`; iterated once per method.
        methods: name → ``(matcher, refiner or None)``, in the order of the tables.
        output: the output folder.
        run: the run's configuration (dataset, options), stored as ``run`` in every ``summary.json``.
        protocol: one of :data:`PROTOCOLS`: ``homography`` for HPatches-style pairs, ``relative_pose`` for
            MegaDepth-style ones.
        num_examples: pairs drawn in each ``matches.png``.
        progress: show a tqdm progress bar.
        overwrite: replace existing results; without it an existing ``summary.json`` is refused before any work.
        method_runs: per-method entries added to ``run`` (for instance ``{"rdn": {"weights": "shipped"}}``).

    Returns:
        The summaries by method, as written to their ``summary.json``.

    Raises:
        ValueError: an unknown protocol, or no method.
        FileExistsError: a ``summary.json`` exists and ``overwrite`` is False (the message names it).
    """
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol must be one of {', '.join(PROTOCOLS)}, got {protocol!r}")
    if not methods:
        raise ValueError("methods is empty: evaluate needs at least one method")
    folders = output_folders(output, list(methods))
    for folder in folders.values():
        refuse_existing(folder / "summary.json", overwrite)
    method_runs = method_runs or {}
    summaries: dict[str, dict] = {}
    results: dict[str, EvaluationResult] = {}
    for method, (matcher, refiner) in methods.items():
        results[method] = _EVALUATE[protocol](
            pairs, matcher, num_examples=num_examples, progress=progress, refiner=refiner
        )
        method_run = {**run, "method": method, **method_runs.get(method, {})}
        summaries[method] = _write_method(results[method], method_run, protocol, folders[method])
    if len(methods) > 1:
        write_comparison_table(summaries, Path(output) / "comparison.md")
        name, xlabel, ylabel = _CURVE_FILES[protocol]
        plot_curve_panels(_panels(results), Path(output) / name, xlabel, ylabel)
    return summaries


def _write_method(result: EvaluationResult, run: Mapping[str, object], protocol: str, folder: Path) -> dict:
    summary = {"run": dict(run), **result.summary}
    with atomic_output(folder / "summary.json") as partial:
        partial.write_text(json.dumps(summary, indent=2) + "\n")
    _write_csv(result.rows, folder / "pairs.csv")
    name, xlabel, ylabel = _CURVE_FILES[protocol]
    title = f"{run['method']} on {run['dataset']}" if "dataset" in run else str(run["method"])
    plot_curves(result.curves, folder / name, xlabel, ylabel, title)
    draw_matches(result.examples, folder / "matches.png")
    return summary


def _write_csv(rows: Sequence[Mapping[str, object]], path: Path) -> None:
    with atomic_output(path) as partial, partial.open("w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=list(rows[0]) if rows else ["pair"])
        writer.writeheader()
        writer.writerows({key: "" if value is None else value for key, value in row.items()} for row in rows)


def _panels(results: Mapping[str, EvaluationResult]) -> dict[str, Curves]:
    """Split (or ``pose``) → method → curve: the methods side by side, one panel per split."""
    panels: dict[str, dict] = {}
    for method, result in results.items():
        for split, curve in result.curves.items():
            panels.setdefault(_SPLIT_NAMES.get(split, split), {})[method] = curve
    return panels


def _split_headline(summary: Mapping, split: str) -> str:
    mma = "/".join(f"{summary['mma'][split][threshold]:.3f}" for threshold in ("1", "3", "5"))
    return f"{split} MMA@1/3/5 {mma} H@3 {summary['homography'][split]['accuracy@3']:.3f}"


def headline(method: str, summary: Mapping) -> str:
    r"""One line of a summary's main numbers for the terminal, viewpoint and illumination apart.

    Example:
        >>> split = {"mma": {"1": 0.5, "3": 0.8, "5": 0.9}, "homography": {"accuracy@3": 0.75}}
        >>> summary = {key: {"v": value, "all": value} for key, value in split.items()}
        >>> summary.update(num_keypoints={"all": 4096.0}, num_matches={"all": 2000.0}, seconds_per_pair={"all": 0.5})
        >>> print(headline("rdn", summary).replace(" | ", "\n"))
        rdn: v MMA@1/3/5 0.500/0.800/0.900 H@3 0.750
        all MMA@1/3/5 0.500/0.800/0.900 H@3 0.750
        4096 keypoints, 2000 matches, 0.500 s/pair
    """
    if "auc" in summary:  # relative pose
        auc = ", ".join(f"@{threshold} {value:.3f}" for threshold, value in summary["auc"].items())
        counts = f"{summary['num_keypoints']:.0f} keypoints, {summary['num_matches']:.0f} matches"
        return f"{method}: pose AUC {auc} | {counts}, {summary['seconds_per_pair']:.3f} s/pair"
    splits = [_split_headline(summary, split) for split in ("v", "i", "all") if split in summary["mma"]]
    counts = f"{summary['num_keypoints']['all']:.0f} keypoints, {summary['num_matches']['all']:.0f} matches"
    return f"{method}: {' | '.join(splits)} | {counts}, {summary['seconds_per_pair']['all']:.3f} s/pair"


def _flatten(summary: Mapping, prefix: str = "") -> dict[str, object]:
    """Nested summary → ``{"mma/all/3": value, ...}`` for the numeric leaves (and ``None``)."""
    flat: dict[str, object] = {}
    for key, value in summary.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            flat.update(_flatten(value, f"{name}/"))
        elif value is None or (isinstance(value, (int, float)) and not isinstance(value, bool)):
            flat[name] = value
    return flat


def _cell(value: object, decimals: int = 4) -> str:
    if value is None:
        return "–"
    return f"{value:.{decimals}f}" if isinstance(value, float) else str(value)


def _metric_table(summaries: Mapping[str, Mapping]) -> list[str]:
    """One row per metric, one column per summary; the run configuration left out."""
    flat = {label: _flatten({k: v for k, v in summary.items() if k != "run"}) for label, summary in summaries.items()}
    metrics = list(dict.fromkeys(name for values in flat.values() for name in values))
    lines = ["| metric | " + " | ".join(flat) + " |", "|---" * (len(flat) + 1) + "|"]
    for name in metrics:
        lines.append(f"| {name} | " + " | ".join(_cell(values.get(name)) for values in flat.values()) + " |")
    return lines


# column header → (summary key path below the split, decimals)
_SPLIT_COLUMNS: dict[str, tuple[tuple[str, ...], int]] = {
    "MMA@1": (("mma", "1"), 3),
    "MMA@3": (("mma", "3"), 3),
    "MMA@5": (("mma", "5"), 3),
    "H acc@1": (("homography", "accuracy@1"), 3),
    "H acc@3": (("homography", "accuracy@3"), 3),
    "H acc@5": (("homography", "accuracy@5"), 3),
    "correct@3": (("correct",), 1),
    "flat correct@3": (("flat_region_correct",), 1),
    "coverage@3": (("coverage",), 3),
    "keypoints": (("num_keypoints",), 0),
    "matches": (("num_matches",), 1),
    "s / pair": (("seconds_per_pair",), 3),
}


def _split_value(summary: Mapping, split: str, key: tuple[str, ...]) -> object:
    value = summary[key[0]][split]
    return value[key[1]] if len(key) > 1 else value


def _split_tables(summaries: Mapping[str, Mapping]) -> list[str]:
    """For each split of homography summaries, one table: a row per method, the split's main metrics as columns."""
    splits = list(dict.fromkeys(split for summary in summaries.values() for split in summary["pairs"]))
    lines: list[str] = []
    order = list(_SPLIT_NAMES)
    for split in sorted(splits, key=lambda name: order.index(name) if name in order else -1):
        pairs = {summary["pairs"][split] for summary in summaries.values() if split in summary["pairs"]}
        lines += [f"## {_SPLIT_NAMES.get(split, split)}, {'/'.join(map(str, sorted(pairs)))} pairs", ""]
        lines += ["| method | " + " | ".join(_SPLIT_COLUMNS) + " |", "|---" * (len(_SPLIT_COLUMNS) + 1) + "|"]
        for method, summary in summaries.items():
            if split in summary["pairs"]:
                cells = [_cell(_split_value(summary, split, key), d) for key, d in _SPLIT_COLUMNS.values()]
                lines.append(f"| {method} | " + " | ".join(cells) + " |")
        lines.append("")
    return lines


def comparison_markdown(summaries: Mapping[str, Mapping]) -> str:
    """The markdown of ``comparison.md``: for homography summaries one table per split (``i``, ``v``, ``all``, a
    row per method), then every metric of every summary side by side (a row per metric, a column per summary)."""
    homography = {label: s for label, s in summaries.items() if s.get("protocol") == "homography"}
    if not homography:
        return "\n".join(_metric_table(summaries)) + "\n"
    return "\n".join([*_split_tables(homography), "## every metric", "", *_metric_table(summaries)]) + "\n"


def write_comparison_table(summaries: Mapping[str, Mapping], path: str | Path) -> Path:
    """Write :func:`comparison_markdown` of several summaries to ``path``.

    Args:
        summaries: column label (e.g. the method) → a ``summary.json`` dict.
        path: the markdown file to write.

    Example:
        >>> import tempfile
        >>> path = Path(tempfile.mkdtemp()) / "comparison.md"
        >>> _ = write_comparison_table({"a": {"mma": {"all": {"3": 0.5}}}, "b": {"mma": {"all": {"3": 0.25}}}}, path)
        >>> print(path.read_text())
        | metric | a | b |
        |---|---|---|
        | mma/all/3 | 0.5000 | 0.2500 |
        <BLANKLINE>
    """
    path = Path(path)
    with atomic_output(path) as partial:
        partial.write_text(comparison_markdown(summaries))
    return path
