"""Turn a finished training run into shipped named weights, with the record of how.

    python scripts/ship_default_weights.py runs/rdn_builtin/checkpoints/last.ckpt --output-dir runs/rdn_builtin/ship \
        --recipe "rdn-kornia fit --config conf/rdn_builtin.yaml"
    python scripts/ship_default_weights.py runs/rdn_realphoto/checkpoints/<best>.ckpt --name realphoto \
        --realphoto-root data/realphoto --output-dir runs/rdn_realphoto/ship \
        --recipe "rdn-kornia corpus data/corpus && rdn-kornia fit --config conf/rdn_realphoto.yaml"

1. Runs the built-in benchmark (``rdn-kornia evaluate --dataset builtin``, default settings) for the checkpoint
   through the default pipeline (RDNMatcher), through grid + mutual NN with and without refinement, a randomly
   initialised RDN of the same width, XFeat, kornia SIFTFeature and the grid + DenseSIFT baseline (or only the
   ``--builtin-methods``; the baselines do not depend on the weights); with
   ``--realphoto-root``, also the real-photo benchmark for ``--realphoto-methods`` of the checkpoint (its baselines
   do not depend on the weights and take long: run them apart). Writes ``benchmark.md`` (the tables the README
   quotes, viewpoint and illumination apart). Existing outputs are refused unless ``--overwrite``.
2. Exports the network to ``rdn_kornia/pretrained/rdn_<name>.pt`` (refusing to replace it without
   ``--overwrite``) with the run's config, the ``--recipe`` that reproduces it, the commit, steps, training time,
   the benchmark numbers and the MMA@3 of five fixed reference pairs, and the same record as ``rdn_<name>.json``
   beside it.
"""

from __future__ import annotations

import argparse
import json
import subprocess
from pathlib import Path

from rdn_kornia import RDNFeature
from rdn_kornia.cli import main as cli
from rdn_kornia.evaluation.protocol import reference_pair_accuracy
from rdn_kornia.feature import GRID_STRIDE, MAX_KEYPOINTS
from rdn_kornia.weights import PRETRAINED, export_checkpoint, load_rdn, weights_record

SPLITS = ("v", "i", "all")
LABELS = {
    "rdn": "RDN (trained), RDNMatcher", "rdn_mnn": "RDN (trained), grid + mutual NN",
    "rdn_refined": "RDN (trained), grid + mutual NN + refinement", "xfeat": "XFeat",
    "kornia_sift": "kornia SIFTFeature", "grid_densesift": "grid + DenseSIFT",
}  # fmt: skip


def row(summary: dict, split: str) -> dict[str, float]:
    """The README table's numbers of one split of a ``summary.json``."""
    mma, homography = summary["mma"][split], summary["homography"][split]
    return {
        "MMA@1": mma["1"], "MMA@3": mma["3"], "MMA@5": mma["5"], "H acc@1": homography["accuracy@1"],
        "H acc@3": homography["accuracy@3"], "keypoints": summary["num_keypoints"][split],
        "matches": summary["num_matches"][split], "correct@3": summary["correct"][split],
        "flat correct@3": summary["flat_region_correct"][split], "coverage": summary["coverage"][split],
    }  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("--output-dir", type=Path, required=True, help="benchmark outputs")
    parser.add_argument("--benchmark-root", type=Path, default=Path("data/builtin_benchmark"))
    parser.add_argument("--name", choices=sorted(PRETRAINED), default="builtin", help="the shipped weights to write")
    parser.add_argument(
        "--builtin-methods", nargs="+", default=list(LABELS), choices=list(LABELS), help="methods on the built-in one"
    )
    parser.add_argument("--realphoto-root", type=Path, help="also run the real-photo benchmark written there")
    parser.add_argument("--realphoto-methods", nargs="+", default=["rdn"], help="RDN methods on the real-photo one")
    parser.add_argument("--recipe", required=True, help="the commands that reproduce the run, for the record")
    parser.add_argument("--overwrite", action="store_true")
    args = parser.parse_args()
    args.weights = PRETRAINED[args.name]

    if args.weights.exists() and not args.overwrite:  # before the benchmark, not after it
        raise SystemExit(f"{args.weights} exists; pass --overwrite to replace it")
    mchan = load_rdn(args.checkpoint).config["mchan"]
    labels = {method: LABELS[method] for method in args.builtin_methods}
    builtin = ["--dataset", "builtin", "--root", str(args.benchmark_root)]
    runs = {  # (benchmark, output folder): (label of each method, evaluate arguments)
        ("builtin", "trained"): (labels, [*builtin, "--method", *labels, "--weights", str(args.checkpoint)]),
        ("builtin", "random"): (
            {"rdn_mnn": f"RDN random init (mchan={mchan})"},
            [*builtin, "--method", "rdn_mnn", "--random-init", str(mchan)],
        ),
    }  # fmt: skip
    if args.realphoto_root is not None:
        runs["realphoto", "realphoto"] = (
            {method: LABELS[method] for method in args.realphoto_methods},
            ["--dataset", "realphoto", "--root", str(args.realphoto_root), "--method", *args.realphoto_methods,
             "--weights", str(args.checkpoint)],
        )  # fmt: skip
    tables: dict[str, dict[str, dict[str, dict[str, float]]]] = {}
    for (benchmark, name), (method_labels, arguments) in runs.items():
        folder = args.output_dir / name
        common = ["evaluate", "--no-progress", *(["--overwrite"] if args.overwrite else [])]
        if cli([*common, *arguments, "--output", str(folder)]) != 0:
            raise SystemExit(f"evaluation of {', '.join(method_labels.values())} failed")
        for method_name, label in method_labels.items():
            path = folder / method_name / "summary.json" if len(method_labels) > 1 else folder / "summary.json"
            summary = json.loads(path.read_text())
            tables.setdefault(benchmark, {})[label] = {split: row(summary, split) for split in SPLITS}
    lines = []
    for benchmark, table in tables.items():
        for split in SPLITS:
            columns = list(next(iter(table.values()))[split])
            lines += [f"\n{benchmark}, {split}\n", "| method | " + " | ".join(columns) + " |"]
            lines.append("|---" * (len(columns) + 1) + "|")
            for label, values in table.items():
                cells = [
                    f"{v:.3f}" if k.startswith(("MMA", "H acc", "coverage")) else f"{v:.1f}"
                    for k, v in values[split].items()
                ]
                lines.append(f"| {label} | " + " | ".join(cells) + " |")
    markdown = "\n".join(lines) + "\n"
    (args.output_dir / "benchmark.md").write_text(markdown)
    print(markdown)

    run_dir = args.checkpoint.parent.parent
    config = max(run_dir.glob("csv/version_*/config.yaml"), default=None, key=lambda p: int(p.parent.name[8:]))
    reference = reference_pair_accuracy(RDNFeature.from_pretrained(args.checkpoint))
    metadata = {
        "config": config.read_text() if config else None,
        "recipe": args.recipe,
        "commit": subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip(),
        "checkpoint": str(args.checkpoint),
        "benchmark": tables,
        "reference_pair": {"photo": "coffee", "seeds": 5, "crop_size": 256, "mma@3": reference},
        "grid": {"stride": GRID_STRIDE, "max_keypoints": MAX_KEYPOINTS},
    }
    path = export_checkpoint(args.checkpoint, args.weights, metadata, overwrite=args.overwrite)
    path.with_suffix(".json").write_text(json.dumps(weights_record(path), indent=2) + "\n")
    print(f"wrote {path} ({path.stat().st_size / 1e6:.2f} MB) and {path.with_suffix('.json')}")


if __name__ == "__main__":
    main()
