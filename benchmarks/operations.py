"""How many ATen operations one extraction runs, and how many of them are large enough to run in parallel.

    python benchmarks/operations.py                      # the shipped default and XFeat at 480x640
    python benchmarks/operations.py --sizes 1200x1600 --list   # and every operation, in order

One call after a warm-up, under ``torch.inference_mode()`` with 2 threads, recorded by ``torch.profiler``. Counted are
the top-level ATen operations (not those another ATen operation calls), without views and allocations (``view``,
``slice``, ``empty``, ...). "parallel" counts those whose largest input holds more than 32,768 elements, ATen's grain
size: below it an elementwise operation runs on one thread, above it every thread takes a share and waits for the
others at its end, a wait that grows when the CPU is oversubscribed (``extraction.py --busy-loops``). The count of a
list input (``cat``) is not known to the profiler: it counts as serial.
"""

from __future__ import annotations

import argparse
import math

import torch
from bench_common import astronaut, parse_size, xfeat_missing
from torch.profiler import ProfilerActivity, profile

from rdn_kornia import RDNFeature

GRAIN_SIZE = 32768  # at::internal::GRAIN_SIZE
NOT_COMPUTE = {
    "_reshape_alias", "_unsafe_view", "alias", "as_strided", "chunk", "contiguous", "detach", "empty", "empty_like",
    "empty_strided", "expand", "expand_as", "flatten", "is_nonzero", "item", "_local_scalar_dense", "lift_fresh",
    "narrow", "new_empty", "new_empty_strided", "permute", "reshape", "resize_", "result_type", "select", "slice",
    "split", "squeeze", "t", "to", "transpose", "unbind", "unflatten", "unsqueeze", "view", "view_as",
}  # fmt: skip


def operations(extract, image: torch.Tensor) -> list[tuple[str, int]]:
    """The top-level computing ATen operations of ``extract(image)``, in order: (name, largest input's size)."""
    with torch.inference_mode():
        extract(image)
        with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
            extract(image)
    events = sorted((e for e in prof.events() if e.name.startswith("aten::")), key=lambda e: e.time_range.start)
    top = [e for e in events if e.cpu_parent is None or not e.cpu_parent.name.startswith("aten::")]
    found = []
    for event in top:
        name = event.name.removeprefix("aten::")
        if name not in NOT_COMPUTE:
            found.append((name, max((math.prod(shape) for shape in event.input_shapes if shape), default=0)))
    return found


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=parse_size, nargs="+", default=[(480, 640)], help="HxW")
    parser.add_argument("--list", action="store_true", help="also print every operation")
    args = parser.parse_args()
    torch.set_num_threads(2)
    extractors = {"RDN shipped (from_pretrained())": RDNFeature.from_pretrained()}
    if xfeat_missing() is None:
        from rdn_kornia.evaluation.xfeat import XFeatFeature

        extractors["XFeat"] = XFeatFeature()
    print("| method | size | operations | parallel (> 32,768 elements) |\n|---|---|---|---|")
    listings = []
    for height, width in args.sizes:
        image = astronaut(height, width)
        for label, extract in extractors.items():
            found = operations(extract, image)
            parallel = sum(size > GRAIN_SIZE for _, size in found)
            print(f"| {label} | {height}x{width} | {len(found)} | {parallel} |")
            listings.append((label, found))
    if args.list:
        for label, found in listings:
            print(f"\n{label}:")
            print("\n".join(f"  {'P' if size > GRAIN_SIZE else ' '} {name} {size}" for name, size in found))


if __name__ == "__main__":
    main()
