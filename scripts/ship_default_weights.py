"""Turn a finished ``conf/rdn_builtin.yaml`` run into the shipped default weights, with the record of how.

    python scripts/ship_default_weights.py runs/rdn_builtin/checkpoints/last.ckpt --output-dir runs/rdn_builtin/ship

1. Runs the built-in benchmark (``rdn-kornia evaluate --dataset builtin``, mutual-NN, default settings) for the
   checkpoint with and without refinement, a randomly initialised RDN of the same width, kornia SIFTFeature and the
   grid + DenseSIFT baseline, and writes ``benchmark.md`` (the table the README quotes). A method whose folder
   already holds a ``summary.json`` is reused, not evaluated again (``--overwrite`` redoes it).
2. Exports the network to ``rdn_kornia/pretrained/rdn_builtin.pt`` (refusing to replace it without
   ``--overwrite``) with the run's config, the commit, steps, training time, the benchmark numbers and the MMA@3 of
   five fixed reference pairs, and the same record as ``rdn_builtin.json`` beside it.
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
from pathlib import Path

from rdn_kornia import RDNFeature
from rdn_kornia.evaluation.command import main as evaluate
from rdn_kornia.evaluation.protocol import reference_pair_accuracy
from rdn_kornia.feature import GRID_STRIDE, MAX_KEYPOINTS
from rdn_kornia.weights import DEFAULT_WEIGHTS, export_checkpoint, load_rdn, weights_record

COLUMNS = ("MMA@1", "MMA@3", "MMA@5", "H acc@3", "keypoints", "matches", "correct@3", "flat correct@3", "coverage")


def row(folder: Path) -> list[float]:
    """The table's numbers from an evaluation folder (``summary.json`` and the per-pair ``pairs.csv``)."""
    summary = json.loads((folder / "summary.json").read_text())
    with (folder / "pairs.csv").open() as file:
        pairs = list(csv.DictReader(file))
    correct = sum(float(p["num_matches"]) * float(p["mma@3"]) for p in pairs) / len(pairs)
    mma = summary["mma"]["all"]
    return [
        mma["1"], mma["3"], mma["5"], summary["homography"]["all"]["accuracy@3"], summary["num_keypoints"]["all"],
        summary["num_matches"]["all"], correct, summary["flat_region_correct"]["all"], summary["coverage"]["all"],
    ]  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("--output-dir", type=Path, required=True, help="benchmark outputs")
    parser.add_argument("--benchmark-root", type=Path, default=Path("data/builtin_benchmark"))
    parser.add_argument("--weights", type=Path, default=DEFAULT_WEIGHTS, help="where to write the shipped weights")
    parser.add_argument("--overwrite", action="store_true")
    args = parser.parse_args()

    if args.weights.exists() and not args.overwrite:  # before the benchmark, not after it
        raise SystemExit(f"{args.weights} exists; pass --overwrite to replace it")
    mchan = load_rdn(args.checkpoint).fen.mchan
    common = ["--dataset", "builtin", "--root", str(args.benchmark_root), "--no-progress"]
    common += ["--overwrite"] if args.overwrite else []
    runs = {  # output folder: (table label, evaluate arguments)
        "rdn": ("RDN (trained)", ["--method", "rdn", "--weights", str(args.checkpoint)]),
        "rdn_refined": ("RDN (trained) + refinement", ["--method", "rdn_refined", "--weights", str(args.checkpoint)]),
        "rdn_random": (f"RDN random init (mchan={mchan})", ["--method", "rdn", "--random-init", "--mchan", str(mchan)]),
        "kornia_sift": ("kornia SIFTFeature", ["--method", "kornia_sift"]),
        "grid_densesift": ("grid + DenseSIFT", ["--method", "grid_densesift"]),
    }
    table = {}
    for name, (label, method) in runs.items():
        folder = args.output_dir / name
        if (folder / "summary.json").exists() and not args.overwrite:
            print(f"{label}: reusing {folder / 'summary.json'}")
        elif evaluate([*common, *method, "--output", str(folder)]) != 0:
            raise SystemExit(f"evaluation of {label} failed")
        table[label] = row(folder)
    lines = ["| method | " + " | ".join(COLUMNS) + " |", "|---" * (len(COLUMNS) + 1) + "|"]
    for label, values in table.items():
        cells = [f"{v:.3f}" if i < 4 or i == 8 else f"{v:.1f}" for i, v in enumerate(values)]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    markdown = "\n".join(lines) + "\n"
    (args.output_dir / "benchmark.md").write_text(markdown)
    print(markdown)

    run_dir = args.checkpoint.parent.parent
    config = max(run_dir.glob("csv/version_*/config.yaml"), default=None, key=lambda p: int(p.parent.name[8:]))
    reference = reference_pair_accuracy(RDNFeature.from_pretrained(args.checkpoint))
    metadata = {
        "config": config.read_text() if config else None,
        "commit": subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip(),
        "checkpoint": str(args.checkpoint),
        "benchmark": {label: dict(zip(COLUMNS, values)) for label, values in table.items()},
        "reference_pair": {"photo": "coffee", "seeds": 5, "crop_size": 256, "mma@3": reference},
        "grid": {"stride": GRID_STRIDE, "max_keypoints": MAX_KEYPOINTS},
    }
    path = export_checkpoint(args.checkpoint, args.weights, metadata, overwrite=args.overwrite)
    path.with_suffix(".json").write_text(json.dumps(weights_record(path), indent=2) + "\n")
    print(f"wrote {path} ({path.stat().st_size / 1e6:.2f} MB) and {path.with_suffix('.json')}")


if __name__ == "__main__":
    main()
