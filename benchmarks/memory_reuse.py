"""What keeping freed memory (``rdn_kornia.memory.keep_freed_memory``) gains and costs over a stream of images.

    python benchmarks/memory_reuse.py                                   # 40 extractions, 4 sizes up to 600x800
    python benchmarks/memory_reuse.py --sizes 480x640 --calls 20        # one size

The shipped default (``RDNFeature.from_pretrained()``) extracts ``--calls`` random images, cycling through
``--sizes``, in two fresh processes: one that first calls ``keep_freed_memory()`` (as the ``rdn-kornia`` command
does), and one that does not (the library's default: no library call changes ``malloc``). Reported: the total time
of the stream, the minor page faults per call after the first cycle (each one a fresh 4-kB page the kernel zeroes:
memory that ``malloc`` did not reuse), and the process's resident memory (RSS) after every full cycle of sizes, so
that growth would show.
"""

from __future__ import annotations

import argparse
import json
import resource
import time

import torch
from bench_common import cpu_name, parse_size, proc_status_mb, run_fresh

from rdn_kornia import RDNFeature
from rdn_kornia.memory import keep_freed_memory


def run_stream(keep: bool, sizes: list[tuple[int, int]], calls: int, threads: int) -> dict:
    """In this process: the time of ``calls`` extractions and the RSS after each cycle of ``sizes``."""
    if keep and not keep_freed_memory():
        raise RuntimeError("keep_freed_memory() is not available here (glibc only)")
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    feature = RDNFeature.from_pretrained()
    images = [torch.rand(1, 3, height, width) for height, width in sizes]
    rss, faults = [], []
    start = time.perf_counter()
    with torch.inference_mode():
        for call in range(calls):
            before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
            feature(images[call % len(images)])
            faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
            if call % len(images) == len(images) - 1:
                rss.append(int(proc_status_mb("VmRSS")))
    later = faults[len(images) :] or faults
    return {"seconds": time.perf_counter() - start, "rss_mb": rss, "faults_per_call": sum(later) / len(later)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    default_sizes = [(480, 640), (600, 800), (256, 256), (720, 540)]
    parser.add_argument("--sizes", type=parse_size, nargs="+", default=default_sizes, help="HxW, cycled through")
    parser.add_argument("--calls", type=int, default=40, help="extractions in the stream")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--single", help=argparse.SUPPRESS)  # internal: one stream, {"keep": bool} as JSON
    args = parser.parse_args()
    if args.calls < 1 or args.threads < 1:
        parser.error("--calls and --threads must be >= 1")
    if args.single is not None:
        print(json.dumps(run_stream(json.loads(args.single)["keep"], args.sizes, args.calls, args.threads)))
        return

    sizes = [f"{height}x{width}" for height, width in args.sizes]
    print(
        f"{args.calls} extractions cycling through {', '.join(sizes)}, {args.threads} threads, fresh processes, "
        f"{cpu_name()}\n"
    )
    print("| process | stream time (s) | page faults per call | RSS after each cycle (MB) |\n|---|---|---|---|")
    options = ["--sizes", *sizes, "--calls", str(args.calls), "--threads", str(args.threads)]
    for keep, label in ((True, "calls keep_freed_memory() (the rdn-kornia command)"), (False, "library default")):
        result = run_fresh(__file__, {"keep": keep}, options)
        if "error" in result:
            print(f"| {label} | failed: {result['error']} | | |")
            continue
        rss = ", ".join(str(mb) for mb in result["rss_mb"])
        print(f"| {label} | {result['seconds']:.1f} | {result['faults_per_call']:.0f} | {rss} |")


if __name__ == "__main__":
    main()
