"""Training step time and the data-loading share of it, at 256 x 256 on the built-in homography pairs.

    python benchmarks/training_step.py --mchan 1 2 4 --steps 10 --threads 2
    python benchmarks/training_step.py --mchan 1 2 4 --steps 10 --keep-freed-memory   # as rdn-kornia fit runs

Data loading is timed as the data loader delivering the next batch (``num_workers=0``, so it is all on the main
thread and nothing hides it), the step as forward + loss + backward + Adam; peak memory is the process's maximum
resident set size after the run of each width (it includes the earlier widths' peaks, so run widths in increasing
order).
"""

from __future__ import annotations

import argparse
import resource
import statistics
import time

import torch
from bench_common import cpu_name

from rdn_kornia.data import HomographyDataModule
from rdn_kornia.memory import keep_freed_memory
from rdn_kornia.training import RDNTraining


def measure(mchan: int, crop_size: int, steps: int, batch_size: int) -> dict[str, float]:
    data = HomographyDataModule(crop_size=crop_size, batch_size=batch_size, train_pairs=(steps + 2) * batch_size)
    data.setup("fit")
    module = RDNTraining(mchan=mchan)
    optimizer = module.configure_optimizers()["optimizer"]
    module.train()
    loading, stepping = [], []
    batches = iter(data.train_dataloader())
    for step in range(steps + 2):
        start = time.perf_counter()
        batch = next(batches)
        loaded = time.perf_counter()
        loss = module._step(batch)[0]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        done = time.perf_counter()
        if step >= 2:  # warm-up
            loading.append(loaded - start)
            stepping.append(done - loaded)
    load, compute = statistics.median(loading), statistics.median(stepping)
    return {"load_s": load, "compute_s": compute, "share": load / (load + compute)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--mchan", type=int, nargs="+", default=[1, 2, 4])
    parser.add_argument("--crop-size", type=int, default=256)
    parser.add_argument("--batch-size", type=int, default=1)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--keep-freed-memory", action="store_true", help="keep_freed_memory() first, as rdn-kornia fit")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    kept = args.keep_freed_memory and keep_freed_memory()
    print(
        f"crop {args.crop_size}, batch {args.batch_size} pair(s), {args.threads} threads, median of {args.steps} steps"
        f", freed memory kept: {'yes' if kept else 'no'}, {cpu_name()}"
    )
    print("| mchan | step (s) | data loading (s) | data share | peak RSS (MB) |")
    print("|---|---|---|---|---|")
    for mchan in args.mchan:
        result = measure(mchan, args.crop_size, args.steps, args.batch_size)
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        total = result["load_s"] + result["compute_s"]
        print(f"| {mchan} | {total:.3f} | {result['load_s']:.4f} | {result['share']:.1%} | {peak:.0f} |")


if __name__ == "__main__":
    main()
