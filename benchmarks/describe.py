"""Time of ``RDN.describe`` at the whole stride-4 grid (the lattice path) against the same grid less its last point
(the path that gathers pixels), in one process and in alternation, so that both see the same machine.

    python benchmarks/describe.py                                   # the shipped default at 480x640, 15 rounds
    python benchmarks/describe.py --sizes 480x640 840x630 --rounds 25 --weights parallax_m1

The network is ``RDNFeature.from_pretrained(weights)`` with the library's defaults (bf16 where native, else int8
FEN), its maps encoded once from scikit-image's ``astronaut`` at each size; each round times one call of each path
under ``torch.inference_mode()`` with ``torch.set_num_threads(--threads)``, after one warm-up call of each. Printed:
the medians and their ratio, and the largest difference of the descriptors the two paths share.
"""

from __future__ import annotations

import argparse
import time

import torch
from bench_common import astronaut, cpu_name, parse_size

from rdn_kornia import RDNFeature
from rdn_kornia.geometry import grid_points
from rdn_kornia.weights import DEFAULT_WEIGHTS, PRETRAINED


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", nargs="+", type=parse_size, default=[(480, 640)])
    parser.add_argument("--weights", default=DEFAULT_WEIGHTS, choices=sorted(PRETRAINED))
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    if args.rounds < 1 or args.threads < 1:
        parser.error("--rounds and --threads must be >= 1")
    torch.set_num_threads(args.threads)
    descriptor = RDNFeature.from_pretrained(args.weights).descriptor
    print(f"{args.weights!r}, {cpu_name()}, {args.threads} threads, medians of {args.rounds} alternating rounds")
    print("| size | grid points | whole grid (ms) | all but one point (ms) | ratio | max difference |")
    print("|---|---|---|---|---|---|")
    for height, width in args.sizes:
        points = grid_points(height, width, 4)[None]
        with torch.inference_mode():
            maps = descriptor.encode(astronaut(height, width))
            paths = {"whole": points, "gathered": points[:, :-1]}
            outputs = {name: descriptor.describe(maps, chosen) for name, chosen in paths.items()}  # the warm-up
            times: dict[str, list[float]] = {name: [] for name in paths}
            for _ in range(args.rounds):
                for name, chosen in paths.items():
                    start = time.perf_counter()
                    descriptor.describe(maps, chosen)
                    times[name].append(time.perf_counter() - start)
        whole, gathered = (1000 * torch.tensor(times[name]).median().item() for name in paths)
        difference = (outputs["whole"][:, :-1] - outputs["gathered"]).abs().max().item()
        print(
            f"| {height}x{width} | {points.shape[1]} | {whole:.1f} | {gathered:.1f} | {gathered / whole:.2f} "
            f"| {difference:.1e} |"
        )


if __name__ == "__main__":
    main()
