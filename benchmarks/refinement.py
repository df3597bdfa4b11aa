"""RDNMatcher's two refinements on the same weights: the learned offset head against the parabola fits.

    python benchmarks/refinement.py --weights runs/rdn_realphoto_wide/checkpoints/epoch=12-step=1300.ckpt \\
        --root data/builtin_benchmark --output out/refinement_builtin
    python benchmarks/refinement.py --weights realphoto --root data/realphoto --sequences "v_*_0" \\
        --refinements parabola --output out/refinement_realphoto

Runs ``rdn-kornia evaluate``'s protocol (:func:`~rdn_kornia.evaluation.command.evaluate_methods`) on an HPatches-layout
benchmark (``--sequences`` keeps the sequence folders matching a glob) for ``RDNMatcher(feature)`` (``head``: the
offset head, where the weights carry one) and ``RDNMatcher(feature, offset_head=False)`` (``parabola``), and prints
MMA@1/3/5, homography accuracy at 1/3 px, correct matches, coverage and seconds per pair for each split. The
outputs (``summary.json`` per refinement, ``comparison.md``) go to ``--output``.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import torch

from rdn_kornia import RDNFeature
from rdn_kornia.evaluation.command import evaluate_methods
from rdn_kornia.evaluation.datasets import HPatchesSequences
from rdn_kornia.matcher import RDNMatcher
from rdn_kornia.weights import DEFAULT_WEIGHTS


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--weights", default=DEFAULT_WEIGHTS, help="shipped weights by name, or a checkpoint")
    parser.add_argument("--root", type=Path, required=True, help="an HPatches-layout benchmark")
    parser.add_argument("--sequences", default="*", help="a glob of the sequence folders to use")
    parser.add_argument("--refinements", nargs="+", choices=("head", "parabola"), default=["head", "parabola"])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--output", type=Path, required=True)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    feature = RDNFeature.from_pretrained(args.weights)
    if "head" in args.refinements and not feature.descriptor.has_offset_head:
        raise SystemExit(f"{args.weights} carry no offset head: use --refinements parabola")
    matchers = {  # without the neighbours' check, which would hide the refinements' errors
        "head": RDNMatcher(feature, max_residual=None),
        "parabola": RDNMatcher(feature, offset_head=False, max_residual=None),
    }
    methods = {name: (matchers[name], None) for name in args.refinements}
    with tempfile.TemporaryDirectory() as folder:  # the chosen sequences, linked
        for sequence in sorted(args.root.glob(args.sequences)):
            if sequence.is_dir():
                (Path(folder) / sequence.name).symlink_to(sequence.resolve())
        pairs = HPatchesSequences(folder, None, exclude=())
        run = {"weights": str(args.weights), "root": str(args.root), "sequences": args.sequences}
        summaries = evaluate_methods(pairs, methods, args.output, run, progress=False)
    for name, summary in summaries.items():
        for split in sorted(set(summary["mma"]) - {"all"}):
            mma, homography = summary["mma"][split], summary["homography"][split]
            print(
                f"{name} {split}: MMA@1/3/5 {mma['1']:.3f} {mma['3']:.3f} {mma['5']:.3f}, "
                f"H acc@1/3 {homography['accuracy@1']:.3f} {homography['accuracy@3']:.3f}, "
                f"correct@3 {summary['correct'][split]:.0f}, coverage {summary['coverage'][split]:.3f}, "
                f"{summary['seconds_per_pair'][split]:.3f} s/pair"
            )


if __name__ == "__main__":
    main()
