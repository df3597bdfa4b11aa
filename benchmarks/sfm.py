"""SfM through ``rdn-kornia sfm``: RDN's default against XFeat on the same COLMAP mapper, median of several runs.

    python benchmarks/sfm.py --scenes data/posebench/scenes --split test            # the pose benchmark's test scenes
    python benchmarks/sfm.py --scenes data/posebench/scenes --names sceaux_castle --runs 1 --features rdn
    python benchmarks/sfm.py --scenes data/posebench/scenes --split validation --runs 1 \
        --rdn-options "" "--max-residual 2" "--no-both-ways "       # RDN variants: options of rdn-kornia sfm
    python benchmarks/sfm.py --scenes data/posebench/scenes --split validation --runs 1 \
        --xfeat-options "" "--mapping-share none"                  # XFeat variants, the same way
    python benchmarks/sfm.py --scenes data/posebench/scenes --split validation --runs 1 --features rdn-grid \
        --rdn-options "--max-keypoints 8000"       # RDN's grid features matched as a detector's, at most 8,000

Each scene is a folder of ``rdn-kornia posebench``'s output (``<scene>/sfm/images``, ``<scene>/quality.json`` for its
split). Every run is the command as a user types it, in a fresh process, into ``--output/<scene>/<features>-<run>``
(a new folder each time; an existing one is refused). COLMAP's mapper is not deterministic across threads, so each
cell of the table is the median of ``--runs`` runs: registered images, 3D points, mean track length (observations
a point), mean distinct images a point, mean reprojection error and total seconds (features, matches, import,
verification, mapping, triangulation).
"""

from __future__ import annotations

import argparse
import json
import re
import shlex
import statistics
import subprocess
import sys
from pathlib import Path

from bench_common import cpu_name, write_json

FIELDS = ("registered_images", "points3D", "mean_track_length", "mean_track_images", "mean_reprojection_error")


def run_once(images: Path, output: Path, features: str, options: list[str]) -> dict:
    """One ``rdn-kornia sfm`` run (with ``options``); its ``summary.json``."""
    command = ["rdn-kornia", "sfm", "--image-dir", str(images), "--output", str(output), "--features", features]
    command += options
    result = subprocess.run([*command, "--no-progress"], capture_output=True, text=True)
    if not (output / "summary.json").is_file():
        raise RuntimeError(f"{' '.join(command)} failed ({result.returncode}):\n{result.stderr[-2000:]}")
    return json.loads((output / "summary.json").read_text())


def row(summaries: list[dict]) -> dict:
    """The median of each field over the runs (a run without a model counts 0 images and points)."""
    models = [summary["model"] or dict.fromkeys(FIELDS, 0.0) for summary in summaries]
    medians = {field: statistics.median(model[field] for model in models) for field in FIELDS}
    medians["seconds"] = statistics.median(summary["seconds"]["total"] for summary in summaries)
    medians["images"] = summaries[0]["images"]
    return medians


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=Path, required=True, help="rdn-kornia posebench's scenes/ folder")
    parser.add_argument("--split", choices=("validation", "test"), help="the scenes of this split")
    parser.add_argument("--names", nargs="+", help="these scenes (default: all of --split)")
    parser.add_argument("--features", nargs="+", choices=("rdn", "rdn-grid", "xfeat"), default=["rdn", "xfeat"])
    parser.add_argument("--runs", type=int, default=3, help="runs per scene and features (default 3)")
    parser.add_argument("--output", type=Path, default=Path("out/sfm"), help="runs go to OUTPUT/<scene>/<features>-N")
    parser.add_argument("--json", type=Path, help="also write every run's summary here")
    parser.add_argument(
        "--rdn-options",
        nargs="+",
        default=[""],
        help="rdn and rdn-grid: one variant per value, each a string of rdn-kornia sfm options (default: one, its "
        "defaults; a lone flag needs a space, '--no-both-ways ', or the form --rdn-options=--no-both-ways)",
    )
    parser.add_argument(
        "--xfeat-options",
        nargs="+",
        default=[""],
        help="xfeat: one variant per value, as --rdn-options (default: one, its defaults)",
    )
    args = parser.parse_args()
    names = args.names or sorted(
        folder.name
        for folder in args.scenes.iterdir()
        if (folder / "quality.json").is_file()
        and (args.split is None or json.loads((folder / "quality.json").read_text())["split"] == args.split)
    )
    if not names:
        sys.exit(f"no scenes of split {args.split} under {args.scenes}")
    print(f"CPU: {cpu_name()}; rdn-kornia sfm defaults, median of {args.runs} runs")
    print("| scene | features | registered | 3D points | track | images a point | reprojection (px) | total (s) |")
    print("|---|---|---|---|---|---|---|---|")
    record = {"cpu": cpu_name(), "runs": {}}
    for name in names:
        variants = [
            (features, options)
            for features in args.features
            for options in (args.xfeat_options if features == "xfeat" else args.rdn_options)
        ]
        for features, options in variants:
            label = f"{features}, {options}" if options else features
            folder = features + re.sub(r"[^A-Za-z0-9.]+", "-", f" {options}".rstrip())
            summaries = [
                run_once(
                    args.scenes / name / "sfm" / "images",
                    args.output / name / f"{folder}-{run}",
                    features,
                    shlex.split(options),
                )
                for run in range(args.runs)
            ]
            record["runs"][f"{name}/{label}"] = summaries
            medians = row(summaries)
            print(
                f"| {name} | {label} | {medians['registered_images']:.0f}/{medians['images']} | "
                f"{medians['points3D']:,.0f} | {medians['mean_track_length']:.2f} | "
                f"{medians['mean_track_images']:.2f} | "
                f"{medians['mean_reprojection_error']:.2f} | {medians['seconds']:.1f} |",
                flush=True,
            )
    if args.json:
        write_json(args.json, record)


if __name__ == "__main__":
    main()
