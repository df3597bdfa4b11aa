"""What RDNMatcher's guided matching keeps of brute-force mutual NN on the same grid descriptors, on real photos.

View ``--view`` of the first ``--pairs`` real-photo viewpoint sequences ``v_*_0`` (one per photo) against view 1, with
the shipped weights (``--weights``), grid keypoints (no refinement): correct matches (within 3 px of the true
homography), matches, precision, how many of brute force's correct matches each keeps, and the wall time of
``match_grids`` (one thread, best of ``--repeats``; descriptors computed beforehand). Brute force is kornia's
``match_mnn`` on the flattened grids. ``--against REV`` adds the ``RDNMatcher`` of ``rdn_kornia/matcher.py`` at a
git revision (e.g. ``0170402``, the last translation-only guidance); ``--radius`` and ``--neighbours`` compare
settings (every combination).

    python benchmarks/guidance.py --root data/realphoto --view 6 --against 0170402
    python benchmarks/guidance.py --radius 1 2 3   # the guided windows' margin, in grid points
    python benchmarks/guidance.py --neighbours 8 12 16   # the coarse matches each block's similarity is fitted to
"""

from __future__ import annotations

import argparse
import importlib.util
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from bench_common import cpu_name
from kornia.feature import match_mnn
from kornia.geometry import transform_points

from rdn_kornia import RDNFeature
from rdn_kornia.image import read_image
from rdn_kornia.matcher import RDNMatcher
from rdn_kornia.weights import DEFAULT_WEIGHTS

REPOSITORY = Path(__file__).resolve().parent.parent


def matcher_at(revision: str) -> type:
    """``RDNMatcher`` of ``rdn_kornia/matcher.py`` at a git revision, imported beside today's package."""
    source = subprocess.run(
        ["git", "show", f"{revision}:rdn_kornia/matcher.py"],
        cwd=REPOSITORY,
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    with tempfile.NamedTemporaryFile("w", suffix=".py", delete=False) as file:
        file.write(source.replace("from .", "from rdn_kornia."))
    spec = importlib.util.spec_from_file_location(f"rdn_kornia_matcher_{revision}", file.name)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module.RDNMatcher


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", type=Path, default=Path("data/realphoto"), help="the real-photo benchmark")
    parser.add_argument("--weights", default=DEFAULT_WEIGHTS, help="shipped weights by name, or a checkpoint")
    parser.add_argument("--view", type=int, default=6, help="the view (2-6) matched against view 1")
    parser.add_argument("--pairs", type=int, default=10, help="sequences, one per photo")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs, best reported")
    parser.add_argument("--against", help="also the RDNMatcher of this git revision")
    parser.add_argument("--radius", type=int, nargs="+", default=[3], help="guided windows' margins to compare")
    parser.add_argument("--neighbours", type=int, nargs="+", default=[16], help="coarse matches per block's fit")
    args = parser.parse_args()
    torch.set_num_threads(1)
    feature = RDNFeature.from_pretrained(args.weights)
    methods = {
        f"guided r={radius} k={count}": RDNMatcher(feature, refine=False, radius=radius, neighbours=count)
        for radius in args.radius
        for count in args.neighbours
    }
    if args.against:
        methods[args.against] = matcher_at(args.against)(feature, refine=False)
    sequences = sorted(args.root.glob("v_*_0"))[: args.pairs]
    if not sequences:
        raise SystemExit(f"no viewpoint sequences v_*_0 in {args.root}: build it with rdn-kornia corpus --benchmark")
    names = ("brute", *methods)
    totals = {name: np.zeros(4) for name in names}  # correct, matches, kept of brute's correct, seconds
    print(f"view {args.view}; per pair: correct / matches, precision, match_grids seconds; {cpu_name()}")
    print(f"{'pair':24s} " + " ".join(f"{name:>28s}" for name in names))
    for sequence in sequences:
        image0, image1 = read_image(sequence / "1.ppm"), read_image(sequence / f"{args.view}.ppm")
        homography = torch.from_numpy(np.loadtxt(sequence / f"H_1_{args.view}")).float()
        with torch.inference_mode():
            points = [next(iter(methods.values())).grid(image) for image in (image0, image1)]
            descriptors = [
                feature.descriptor.describe(feature.descriptor.encode(image), grid.reshape(1, -1, 2)).reshape(
                    *grid.shape[:2], -1
                )
                for image, grid in zip((image0, image1), points)
            ]
            row, correct_sets = [], {}
            for name in names:
                best = float("inf")
                for _ in range(args.repeats):
                    start = time.perf_counter()
                    if name == "brute":
                        _, pairs = match_mnn(descriptors[0].flatten(0, 1), descriptors[1].flatten(0, 1))
                        index0, index1 = pairs[:, 0], pairs[:, 1]
                    else:
                        index0, index1, _ = methods[name].match_grids(
                            *descriptors[:1], points[0], descriptors[1], points[1]
                        )
                    best = min(best, time.perf_counter() - start)
                keypoints0, keypoints1 = points[0].reshape(-1, 2)[index0], points[1].reshape(-1, 2)[index1]
                error = (transform_points(homography[None], keypoints0[None])[0] - keypoints1).norm(dim=-1)
                near = error < 3.0
                correct_sets[name] = set(zip(index0[near].tolist(), index1[near].tolist()))
                correct = len(correct_sets[name])
                kept = len(correct_sets[name] & correct_sets["brute"])
                totals[name] += (correct, len(index0), kept, best)
                row.append(f"{correct:5d}/{len(index0):5d} {correct / max(len(index0), 1):5.1%} {best:6.3f}s")
        print(f"{sequence.name:24s} " + " ".join(f"{cell:>28s}" for cell in row), flush=True)
    print(f"total over {len(sequences)} pairs:")
    for name, (correct, matches, kept, seconds) in totals.items():
        print(
            f"  {name:16s} correct {int(correct):6d}  matches {int(matches):6d}  precision {correct / matches:5.1%}  "
            f"keeps {kept / totals['brute'][0]:6.1%} of brute force's correct  "
            f"match_grids {seconds / len(sequences):.3f} s/pair"
        )


if __name__ == "__main__":
    main()
