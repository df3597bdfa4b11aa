"""The ``rdn-kornia evaluate`` subcommand: one or several methods on one benchmark, written to an output folder.

For one method the folder gets ``summary.json`` (all metrics), ``pairs.csv`` (one row per pair), the benchmark's
curve (``mma.png``, or ``pose_accuracy.png`` for MegaDepth-1500) and ``matches.png``. For several methods each gets
its own sub-folder, and the top folder gets ``comparison.md`` (the summaries side by side) and the curves of all
methods in one figure.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

import torch
from kornia.feature import DescriptorMatcher, LocalFeatureMatcher
from torch.utils.data import Dataset, Subset

from ..feature import GRID_STRIDE
from .datasets import HPatchesSequences, MegaDepth1500, write_builtin_benchmark
from .methods import METHODS, RDN_METHODS, build_feature, build_refiner
from .plots import plot_curves, plot_matches
from .protocol import EvaluationResult, evaluate_homography, evaluate_relative_pose

__all__ = ["DATASETS", "add_evaluate_arguments", "run_evaluate", "write_comparison_table", "main"]

DATASETS: tuple[str, ...] = ("hpatches", "megadepth1500", "builtin")
_MATCHERS = ("mnn", "smnn", "snn", "nn")


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return value


def add_evaluate_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the options of ``evaluate`` to ``parser`` (the ``rdn-kornia`` CLI calls this for its subcommand)."""
    parser.add_argument("--dataset", choices=DATASETS, required=True, help="the benchmark")
    parser.add_argument(
        "--root",
        type=Path,
        required=True,
        help="hpatches: hpatches-sequences-release; megadepth1500: the folder the scene-info image paths are relative "
        "to; builtin: where the built-in benchmark is (written there first if absent)",
    )
    parser.add_argument("--method", nargs="+", choices=METHODS, default=["rdn"], help="one or several methods")
    parser.add_argument(
        "--weights", type=Path, help="RDN checkpoint (methods rdn, rdn_refined); default: the shipped weights"
    )
    parser.add_argument("--random-init", action="store_true", help="untrained RDN (method rdn), for smoke tests")
    parser.add_argument(
        "--mchan", type=_positive, default=4, help="width multiplier of an untrained RDN (a checkpoint has its own)"
    )
    parser.add_argument("--stride", type=_positive, default=GRID_STRIDE, help="grid spacing of the grid methods")
    parser.add_argument("--max-keypoints", type=_positive, help="at most this many keypoints per image")
    parser.add_argument("--bf16", action="store_true", help="RDN under bfloat16 autocast (descriptors in float32)")
    parser.add_argument("--matcher", choices=_MATCHERS, default="mnn", help="kornia DescriptorMatcher mode")
    parser.add_argument("--threshold", type=float, default=0.9, help="ratio threshold of snn / smnn")
    parser.add_argument(
        "--max-size",
        type=_positive,
        help="hpatches/builtin: downscale images longer than this; megadepth1500: resize the long side to this "
        "(default 840, LoFTR's)",
    )
    parser.add_argument("--max-pairs", type=_positive, help="evaluate only the first N pairs")
    parser.add_argument("--scene-info", type=Path, help="megadepth1500: the scene-info folder")
    parser.add_argument("--seed", type=int, default=0, help="builtin: seed of the benchmark")
    parser.add_argument("--crop-size", type=_positive, default=256, help="builtin: image size of the benchmark")
    parser.add_argument(
        "--sequences-per-image", type=_positive, default=2, help="builtin: sequences per photo and split"
    )
    parser.add_argument("--builtin-images", nargs="+", help="builtin: a subset of the validation photos")
    parser.add_argument("--num-examples", type=int, default=3, help="pairs drawn in matches.png")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    parser.add_argument("--output", type=Path, required=True, help="output folder")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing summary.json")
    return parser


def _pairs(args: argparse.Namespace) -> Dataset:
    if args.dataset == "megadepth1500":
        dataset: Dataset = MegaDepth1500(args.root, args.scene_info, long_side=args.max_size or 840)
    elif args.dataset == "builtin":
        names = {} if args.builtin_images is None else {"names": tuple(args.builtin_images)}
        write_builtin_benchmark(args.root, args.seed, args.crop_size, args.sequences_per_image, **names)
        dataset = HPatchesSequences(args.root, args.max_size, exclude=())
    else:
        dataset = HPatchesSequences(args.root, args.max_size)
    return dataset if args.max_pairs is None else Subset(dataset, range(min(args.max_pairs, len(dataset))))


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


def _cell(value: object) -> str:
    if value is None:
        return "–"
    return f"{value:.4f}" if isinstance(value, float) else str(value)


def write_comparison_table(summaries: Mapping[str, Mapping], path: str | Path) -> Path:
    """A markdown table of several summaries side by side: one row per metric, one column per summary.

    The run configuration (the ``run`` entry of a ``summary.json``) is left out.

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
    flat = {
        label: _flatten({key: value for key, value in summary.items() if key != "run"})
        for label, summary in summaries.items()
    }
    metrics = list(dict.fromkeys(name for values in flat.values() for name in values))
    lines = ["| metric | " + " | ".join(flat) + " |", "|---" * (len(flat) + 1) + "|"]
    for name in metrics:
        lines.append(f"| {name} | " + " | ".join(_cell(values.get(name)) for values in flat.values()) + " |")
    path = Path(path)
    path.write_text("\n".join(lines) + "\n")
    return path


def _write_csv(rows: Sequence[dict], path: Path) -> None:
    with path.open("w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=list(rows[0]) if rows else ["pair"])
        writer.writeheader()
        writer.writerows({key: "" if value is None else value for key, value in row.items()} for row in rows)


def _curve_file(dataset: str) -> tuple[str, str, str]:
    """File name and axis labels of the benchmark's curve."""
    if dataset == "megadepth1500":
        return "pose_accuracy.png", "pose error threshold [deg]", "fraction of pairs"
    return "mma.png", "threshold [px]", "mean matching accuracy"


def _write_outputs(result: EvaluationResult, run: dict, folder: Path) -> dict:
    folder.mkdir(parents=True, exist_ok=True)
    summary = {"run": run, **result.summary}
    (folder / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    _write_csv(result.rows, folder / "pairs.csv")
    name, xlabel, ylabel = _curve_file(run["dataset"])
    plot_curves(result.curves, folder / name, xlabel, ylabel, f"{run['method']} on {run['dataset']}")
    plot_matches(result.examples, folder / "matches.png")
    return summary


def _matcher(args: argparse.Namespace, method: str) -> LocalFeatureMatcher:
    feature = build_feature(
        method,
        weights=args.weights if method in RDN_METHODS else None,
        random_init=args.random_init and method in RDN_METHODS,
        mchan=args.mchan,
        stride=args.stride,
        max_keypoints=args.max_keypoints,
        bf16=args.bf16 and method in RDN_METHODS,
    ).to(args.device)
    return LocalFeatureMatcher(feature, DescriptorMatcher(args.matcher, args.threshold))


def _headline(method: str, summary: Mapping, folder: Path) -> str:
    """One line of the main numbers of a summary, for the terminal."""
    split = "all" if "all" in summary.get("mma", {}) else None
    if split is None:  # relative pose
        auc = summary["auc"]
        return f"{method}: pose AUC {', '.join(f'@{k} {v:.3f}' for k, v in auc.items())} -> {folder}"
    mma = summary["mma"][split]
    return (
        f"{method}: MMA@1 {mma['1']:.3f}  MMA@3 {mma['3']:.3f}  MMA@5 {mma['5']:.3f}  "
        f"H acc@3 {summary['homography'][split]['accuracy@3']:.3f}  "
        f"{summary['num_keypoints'][split]:.0f} keypoints  {summary['num_matches'][split]:.0f} matches -> {folder}"
    )


def run_evaluate(args: argparse.Namespace) -> int:
    """Run ``evaluate`` with parsed arguments; returns the exit status (0 on success, 2 on a refused or bad input)."""
    methods = list(dict.fromkeys(args.method))
    folders = {method: args.output if len(methods) == 1 else args.output / method for method in methods}
    existing = [folder / "summary.json" for folder in folders.values() if (folder / "summary.json").exists()]
    if existing and not args.overwrite:
        print(f"error: {', '.join(map(str, existing))} exists; pass --overwrite to replace it", file=sys.stderr)
        return 2
    try:
        matchers = {method: _matcher(args, method) for method in methods}
        pairs = _pairs(args)
    except (OSError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    run = {
        "dataset": args.dataset,
        "root": str(args.root),
        "matcher": {"mode": args.matcher, "threshold": args.threshold if args.matcher in ("snn", "smnn") else None},
        "max_size": args.max_size,
        "max_pairs": args.max_pairs,
        "stride": args.stride,
        "max_keypoints": args.max_keypoints,
        "bf16": args.bf16,
    }
    summaries, curves = {}, {}
    evaluate = evaluate_relative_pose if args.dataset == "megadepth1500" else evaluate_homography
    for method, matcher in matchers.items():
        refiner = build_refiner(method, matcher.local_feature)
        result = evaluate(
            pairs, matcher, num_examples=args.num_examples, progress=not args.no_progress, refiner=refiner
        )
        weights = (
            None if method not in RDN_METHODS else ("random" if args.random_init else str(args.weights or "shipped"))
        )
        summaries[method] = _write_outputs(result, {**run, "method": method, "weights": weights}, folders[method])
        print(_headline(method, summaries[method], folders[method]))
        # the last curve is the overall one: split "all" of a homography benchmark, or the pose curve
        label, curve = list(result.curves.items())[-1]
        curves[f"{method} ({label})"] = curve
    if len(methods) > 1:
        write_comparison_table(summaries, args.output / "comparison.md")
        name, xlabel, ylabel = _curve_file(args.dataset)
        plot_curves(curves, args.output / name, xlabel, ylabel, f"methods on {args.dataset}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m rdn_kornia.evaluation.command ...``: the same as ``rdn-kornia evaluate ...``."""
    parser = add_evaluate_arguments(argparse.ArgumentParser(prog="rdn-kornia evaluate", description=__doc__))
    return run_evaluate(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
