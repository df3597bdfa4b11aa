"""MMA of flat-region and textured matches apart, on the viewpoint pairs of a benchmark in HPatches' layout.

    python benchmarks/flat_textured.py --root data/builtin_benchmark --methods rdn xfeat

Each method matches every viewpoint pair (``v_*``) through the evaluation's pipeline (``rdn``: the default
``RDNMatcher``; the others ``LocalFeatureMatcher`` with mutual NN); the matches of all pairs are pooled and split by
whether their image-0 keypoint lies in a flat region (:func:`~rdn_kornia.evaluation.metrics.flat_region_mask`: a
9 x 9 grey standard deviation below 0.03). Printed: the matches and MMA@1 / MMA@3 of each part.
"""

from __future__ import annotations

import argparse

import torch
from kornia.feature import DescriptorMatcher
from kornia.geometry import transform_points

from rdn_kornia.evaluation.datasets import HPatchesSequences
from rdn_kornia.evaluation.methods import METHODS, build_feature, build_pair_matcher
from rdn_kornia.evaluation.metrics import count_flat_region_correct, flat_region_mask, match_errors
from rdn_kornia.matching import match_pair


def pooled_counts(method: str, pairs: list) -> dict[str, dict[str, int]]:
    """``method``'s matches over ``pairs``, pooled: for ``"flat"`` and ``"textured"`` image-0 keypoints, the number of
    matches (``"matches"``) and of those within 1 and 3 px (``"1"``, ``"3"``), counted as the evaluation counts
    flat-region matches (:func:`~rdn_kornia.evaluation.metrics.count_flat_region_correct`)."""
    feature = build_feature(method)
    matcher = build_pair_matcher(method, feature, DescriptorMatcher("mnn"))
    counts = {part: dict.fromkeys(("matches", "1", "3"), 0) for part in ("flat", "textured")}
    with torch.inference_mode():
        for pair in pairs:
            matches = match_pair(matcher, pair.image0, pair.image1)
            truth = transform_points(pair.H_0to1[None], matches.points0.double()[None])[0]
            errors = match_errors(matches.points1, truth)
            flat = flat_region_mask(pair.image0)[0]
            for key, within in (
                ("matches", torch.ones_like(errors, dtype=torch.bool)),
                ("1", errors <= 1),
                ("3", errors <= 3),
            ):
                in_flat = count_flat_region_correct(matches.points0, within, flat)
                counts["flat"][key] += in_flat
                counts["textured"][key] += int(within.sum()) - in_flat
    return counts


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", required=True, help="a benchmark in HPatches' layout (e.g. the built-in one)")
    parser.add_argument("--methods", nargs="+", choices=METHODS, default=["rdn", "xfeat"])
    args = parser.parse_args()
    pairs = [pair for pair in HPatchesSequences(args.root, exclude=()) if pair.kind == "v"]
    print(f"{len(pairs)} viewpoint pairs of {args.root}, matches pooled\n")
    print("| method | textured matches | textured MMA@1 / @3 | flat matches | flat MMA@1 / @3 |\n|---|---|---|---|---|")
    for method in args.methods:
        counts = pooled_counts(method, pairs)
        cells = []
        for part in ("textured", "flat"):
            total = counts[part]["matches"]
            mma = [counts[part][threshold] / total if total else 0.0 for threshold in ("1", "3")]
            cells += [f"{total:,}", f"{mma[0]:.3f} / {mma[1]:.3f}"]
        print(f"| {method} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
