"""The neighbours' check of RDNMatcher (``max_residual``, ``consistency_radius``) swept on a benchmark's pairs.

    python benchmarks/consistency.py --root data/builtin_benchmark
    python benchmarks/consistency.py --root data/realphoto --radii 1 2 3 4 --thresholds 0.5 0.75 1 1.5 2

Each pair of an HPatches-layout benchmark (``--kinds``: ``v`` viewpoint, ``i`` illumination) is matched once by
``RDNMatcher(feature, max_residual=None)``; every (radius, threshold) then keeps the matches that pass
:meth:`~rdn_kornia.matcher.RDNMatcher.consistent` of ``RDNMatcher(feature, max_residual=threshold,
consistency_radius=radius)`` (what that matcher keeps), and is scored by ``rdn-kornia evaluate``'s protocol. Prints
the default check's median time per pair, then one line per setting and split: MMA@1/3/5, homography accuracy at
1/3/5 px, correct matches (within 3 px), flat-region correct matches and coverage.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch
from bench_common import cpu_name

from rdn_kornia import RDNFeature
from rdn_kornia.evaluation.datasets import HPatchesSequences
from rdn_kornia.evaluation.protocol import score_homography_pair, summarise_homography
from rdn_kornia.matcher import RDNMatcher
from rdn_kornia.matching import Matches
from rdn_kornia.weights import DEFAULT_WEIGHTS


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--weights", default=DEFAULT_WEIGHTS, help="shipped weights by name, or a checkpoint")
    parser.add_argument("--root", type=Path, required=True, help="an HPatches-layout benchmark")
    parser.add_argument("--kinds", default="v", help="the pair kinds to use: v, i or vi")
    parser.add_argument("--radii", type=int, nargs="+", default=[2, 3, 4], help="consistency_radius values")
    parser.add_argument("--thresholds", type=float, nargs="+", default=[0.75, 1.0, 1.5], help="max_residual values")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    matcher = RDNMatcher(RDNFeature.from_pretrained(args.weights), max_residual=None)
    matched = []
    for pair in HPatchesSequences(args.root):
        if pair.kind in args.kinds:
            out = matcher({"image0": pair.image0, "image1": pair.image1})
            points0, points1 = matcher.grid(pair.image0), matcher.grid(pair.image1)
            cell = ((out["keypoints0"] - points0[0, 0]) / (points0[1, 1] - points0[0, 0])).round().long()
            counts = matcher.num_keypoints(pair.image0), matcher.num_keypoints(pair.image1)
            matched.append((pair, out, points0, cell[:, 1] * points0.shape[1] + cell[:, 0], counts, points1))
    seconds = []
    default = RDNMatcher(matcher.feature)
    for _, out, points0, index0, _, points1 in matched:  # the default check's own time
        start = time.perf_counter()
        default.consistent(points0, index0, points1, out["keypoints1"])
        seconds.append(time.perf_counter() - start)
    if seconds:
        sizes = statistics.median(len(item[3]) for item in matched)
        print(
            f"check (radius 3): {1e3 * statistics.median(seconds):.1f} ms per pair (median; {sizes:.0f} matches), "
            f"{cpu_name()}"
        )
    settings = [(None, None)] + [(radius, limit) for radius in args.radii for limit in args.thresholds]
    for radius, limit in settings:
        scores = []
        check = None if radius is None else RDNMatcher(matcher.feature, max_residual=limit, consistency_radius=radius)
        for pair, out, points0, index0, counts, points1 in matched:
            kept = torch.ones(len(index0), dtype=torch.bool)
            if check is not None:
                kept = check.consistent(points0, index0, points1, out["keypoints1"])
            matches = Matches(out["keypoints0"][kept], out["keypoints1"][kept], *counts)
            scores.append(score_homography_pair(pair, matches)[0])
        summary = summarise_homography(scores)
        label = "no check" if radius is None else f"radius {radius} ({2 * radius + 1}x{2 * radius + 1}), {limit:g} px"
        for split in sorted(set(summary["mma"]) - {"all"}):
            mma, homography = summary["mma"][split], summary["homography"][split]
            print(
                f"{label} {split}: MMA@1/3/5 {mma['1']:.3f} {mma['3']:.3f} {mma['5']:.3f}, H acc@1/3/5 "
                f"{homography['accuracy@1']:.3f} {homography['accuracy@3']:.3f} {homography['accuracy@5']:.3f}, "
                f"correct@3 {summary['correct'][split]:.0f}, flat {summary['flat_region_correct'][split]:.0f}, "
                f"coverage {summary['coverage'][split]:.3f}",
                flush=True,
            )


if __name__ == "__main__":
    main()
