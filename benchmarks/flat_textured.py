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
from rdn_kornia.evaluation.metrics import flat_region_mask
from rdn_kornia.matching import match_pair


def split_errors(method: str, pairs: list) -> dict[bool, torch.Tensor]:
    """The pixel errors of ``method``'s matches over ``pairs``, keyed by whether the image-0 keypoint is flat."""
    feature = build_feature(method)
    matcher = build_pair_matcher(method, feature, DescriptorMatcher("mnn"))
    errors: dict[bool, list[torch.Tensor]] = {True: [], False: []}
    with torch.inference_mode():
        for pair in pairs:
            matches = match_pair(matcher, pair.image0, pair.image1)
            truth = transform_points(pair.H_0to1[None], matches.points0.double()[None])[0]
            error = (matches.points1.double() - truth).norm(dim=-1)
            flat = flat_region_mask(pair.image0)[0]
            x = matches.points0[:, 0].round().long().clamp(0, flat.shape[1] - 1)
            y = matches.points0[:, 1].round().long().clamp(0, flat.shape[0] - 1)
            is_flat = flat[y, x]
            for key in errors:
                errors[key].append(error[is_flat == key])
    return {key: torch.cat(parts) for key, parts in errors.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", required=True, help="a benchmark in HPatches' layout (e.g. the built-in one)")
    parser.add_argument("--methods", nargs="+", choices=METHODS, default=["rdn", "xfeat"])
    args = parser.parse_args()
    pairs = [pair for pair in HPatchesSequences(args.root, exclude=()) if pair.kind == "v"]
    print(f"{len(pairs)} viewpoint pairs of {args.root}, matches pooled\n")
    print("| method | textured matches | textured MMA@1 / @3 | flat matches | flat MMA@1 / @3 |\n|---|---|---|---|---|")
    for method in args.methods:
        errors = split_errors(method, pairs)
        cells = []
        for key in (False, True):
            error = errors[key]
            mma = [(error <= threshold).double().mean().item() if error.numel() else 0.0 for threshold in (1, 3)]
            cells += [f"{error.numel():,}", f"{mma[0]:.3f} / {mma[1]:.3f}"]
        print(f"| {method} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
