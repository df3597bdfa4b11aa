"""How close FEN's forward pass comes to the CPU's fp32 GEMM throughput, and which CPU options bring it closer.

    python benchmarks/fen_efficiency.py                       # 480x640, mchan 1 2 4, every option, 2 threads
    python benchmarks/fen_efficiency.py --options plain bn-fold channels-last --mchan 4
    python benchmarks/fen_efficiency.py --size 120x160 --repeats 1 --gemm-size 1024 --mchan 1   # a quick smoke test
    python benchmarks/fen_efficiency.py --keep-freed-memory   # glibc keeps freed memory, as the rdn-kornia command

FEN's work is counted analytically from its modules: each ``Conv2d`` costs ``(2 Cin Cout kh kw / groups + bias) H W``
FLOPs, its output being ``H x W`` like its input (FEN never downsamples); batch norm, ReLU and the normalisations are
not counted. FEN's forward time (median of ``--repeats`` calls after ``--warmup`` calls, ``torch.inference_mode()``,
``torch.set_num_threads(--threads)``) turns that into GFLOP/s, compared with a square fp32 ``torch.mm`` of
``--gemm-size`` measured in the same run.

FEN has random weights; its batch-norm statistics are set from one image (train-mode forward with cumulative
averaging), so activations have realistic scales and the folded batch norm is not the identity. Each option's
descriptors are compared with the plain forward pass (max absolute difference of the unit descriptors; within
1e-4 expected, bf16 excepted).

Options (``--options``):

- ``plain``: ``FEN.eval()`` as the library ships it.
- ``channels-last``: model and input in ``torch.channels_last``.
- ``bn-fold``: the library's ``fold_batch_norm`` (batch norm folded into the conv before it); ``bn-fold-cl`` adds
  channels-last: ``optimize_for_inference``, what ``RDNFeature.from_pretrained()`` uses.
- ``jit-freeze``: ``torch.jit.trace`` + ``torch.jit.freeze`` (folds conv + BN, constant weights);
  ``jit-inference``: ``torch.jit.optimize_for_inference`` (freeze + oneDNN layouts and fusions). A trace holds for
  the traced size only.
- ``compile``: ``torch.compile`` (inductor); its compile time is the "setup" column. ``bn-fold-cl-compile``:
  ``optimize_for_inference(fen, compile=True)``, i.e. ``bn-fold-cl`` then ``torch.compile`` with inductor's weight
  freezing (``RDNFeature.from_pretrained(compile=True)``).
- ``bf16`` and ``bf16-cl``: ``torch.autocast("cpu", dtype=torch.bfloat16)``, plain and channels-last, when the CPU
  has native bf16 (``avx512_bf16`` or ``amx_bf16``) and oneDNN; otherwise reported as not supported.

The "setup" column is the time to prepare the option (trace, freeze, compile) plus its first call; inductor keeps
compiled kernels in an on-disk cache, so ``compile`` sets up faster on a second run. bf16 rows are compared with the
fp32 GEMM, so they can exceed 100 %.
"""

from __future__ import annotations

import argparse
import copy
import functools
import statistics
import time
import warnings
from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
from pathlib import Path

import torch
from bench_common import astronaut, cpu_name, parse_size
from torch import nn

from rdn_kornia import FEN
from rdn_kornia.memory import keep_freed_memory
from rdn_kornia.models import fold_batch_norm, optimize_for_inference

TOLERANCE = 1e-4
OPTIONS = (
    "plain",
    "channels-last",
    "bn-fold",
    "bn-fold-cl",
    "jit-freeze",
    "jit-inference",
    "compile",
    "bn-fold-cl-compile",
    "bf16",
    "bf16-cl",
)


def conv_flops(fen: FEN, height: int, width: int) -> int:
    """FLOPs of FEN's convolutions on one ``height`` x ``width`` image (multiply and add counted apart)."""
    flops = 0
    for conv in fen.modules():
        if isinstance(conv, nn.Conv2d):
            kernel_h, kernel_w = conv.kernel_size
            per_pixel = 2 * conv.in_channels * conv.out_channels * kernel_h * kernel_w // conv.groups
            flops += (per_pixel + (conv.bias is not None) * conv.out_channels) * height * width
    return flops


def calibrate_batch_norm(fen: FEN, image: torch.Tensor) -> FEN:
    """Set every batch norm's running statistics to those of ``fen``'s activations on ``image``; eval mode."""
    for module in fen.modules():
        if isinstance(module, nn.BatchNorm2d):
            module.reset_running_stats()
            module.momentum = None  # cumulative average: after one batch, that batch's statistics
    fen.train()
    with torch.no_grad():
        fen(image)
    return fen.eval()


def bf16_supported() -> bool:
    flags = set()
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("flags"):
            flags.update(line.split(":", 1)[1].split())
    return torch.backends.mkldnn.is_available() and bool({"avx512_bf16", "amx_bf16"} & flags)


def median_time(call: Callable[[], object], warmup: int, repeats: int) -> float:
    for _ in range(warmup):
        call()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        call()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def gemm_gflops(size: int, warmup: int, repeats: int) -> float:
    """Achieved GFLOP/s of a ``size`` x ``size`` fp32 ``torch.mm`` (median time)."""
    a, b = torch.randn(size, size), torch.randn(size, size)
    out = torch.empty(size, size)
    seconds = median_time(lambda: torch.mm(a, b, out=out), max(warmup, 1), repeats)
    return 2 * size**3 / seconds / 1e9


@dataclass
class Prepared:
    """An option ready to time: the forward call, its autocast context, and the input it runs on."""

    model: Callable[[torch.Tensor], torch.Tensor]
    image: torch.Tensor
    context: Callable[[], AbstractContextManager] = nullcontext


def prepare(option: str, fen: FEN, image: torch.Tensor) -> Prepared:
    """Build ``option`` from a calibrated eval ``fen`` (left unchanged) and the plain input ``image``."""
    channels_last = image.contiguous(memory_format=torch.channels_last)
    if option == "plain":
        return Prepared(fen, image)
    if option == "channels-last":
        return Prepared(copy.deepcopy(fen).to(memory_format=torch.channels_last), channels_last)
    if option == "bn-fold":
        return Prepared(fold_batch_norm(copy.deepcopy(fen).eval()), image)
    if option == "bn-fold-cl":  # what RDNFeature.from_pretrained() does (optimize_for_inference)
        return Prepared(optimize_for_inference(fen), channels_last)
    if option in ("jit-freeze", "jit-inference"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", torch.jit.TracerWarning)  # shape branches: fixed for the traced size
            traced = torch.jit.trace(copy.deepcopy(fen), image)
        optimise = torch.jit.freeze if option == "jit-freeze" else torch.jit.optimize_for_inference
        return Prepared(optimise(traced), image)
    if option == "compile":
        return Prepared(torch.compile(copy.deepcopy(fen)), image)
    if option == "bn-fold-cl-compile":
        return Prepared(optimize_for_inference(fen, compile=True), channels_last)
    if option in ("bf16", "bf16-cl"):
        autocast = functools.partial(torch.autocast, "cpu", dtype=torch.bfloat16)
        if option == "bf16":
            return Prepared(fen, image, autocast)
        return Prepared(copy.deepcopy(fen).to(memory_format=torch.channels_last), channels_last, autocast)
    raise ValueError(f"unknown option {option!r}")


def run_option(
    option: str, fen: FEN, image: torch.Tensor, reference: torch.Tensor | None, warmup: int, repeats: int
) -> dict[str, float | torch.Tensor]:
    """Prepare, run once (setup time, output), then time ``option``."""
    start = time.perf_counter()
    prepared = prepare(option, fen, image)
    with prepared.context():
        output = prepared.model(prepared.image).float()
    setup_s = time.perf_counter() - start

    def forward() -> torch.Tensor:
        with prepared.context():
            return prepared.model(prepared.image)

    seconds = median_time(forward, max(warmup - 1, 0), repeats)
    deviation = 0.0 if reference is None else (output - reference).abs().max().item()
    return {"time_s": seconds, "setup_s": setup_s, "deviation": deviation, "output": output}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", type=parse_size, default=(480, 640), help="HxW of the FEN input")
    parser.add_argument("--mchan", type=int, nargs="+", default=[1, 2, 4])
    parser.add_argument("--options", nargs="+", choices=OPTIONS, default=list(OPTIONS), help="'plain' always runs")
    parser.add_argument("--repeats", type=int, default=5, help="timed calls (median reported)")
    parser.add_argument("--warmup", type=int, default=2, help="calls before timing, the first one included")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--gemm-size", type=int, default=4096, help="side of the square fp32 GEMM")
    parser.add_argument(
        "--keep-freed-memory", action="store_true", help="keep_freed_memory() first, as the rdn-kornia command"
    )
    args = parser.parse_args()
    if args.repeats < 1 or args.threads < 1 or args.warmup < 1:
        parser.error("--repeats, --warmup and --threads must be >= 1")

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    kept = args.keep_freed_memory and keep_freed_memory()
    height, width = args.size
    image, calibration = astronaut(height, width), astronaut(128, 128)
    options = ["plain"] + [option for option in args.options if option != "plain"]
    has_bf16 = bf16_supported()

    with torch.inference_mode():
        gemm = gemm_gflops(args.gemm_size, args.warmup, args.repeats)
    print(
        f"torch {torch.__version__}, {cpu_name()}, {args.threads} threads, FEN at {height}x{width}, median of "
        f"{args.repeats} calls after {args.warmup} warm-up call(s), freed memory kept: {'yes' if kept else 'no'}\n"
        f"fp32 GEMM {args.gemm_size}^3 (torch.mm): {gemm:.1f} GFLOP/s; native bf16: {'yes' if has_bf16 else 'no'}"
    )
    models = {mchan: calibrate_batch_norm(FEN(mchan=mchan), calibration) for mchan in args.mchan}
    work = {mchan: conv_flops(fen, height, width) / 1e9 for mchan, fen in models.items()}
    print("FEN conv work: " + ", ".join(f"mchan {mchan} {gflop:.1f} GFLOP" for mchan, gflop in work.items()) + "\n")
    print(f"| mchan | option | time (s) | GFLOP/s | % of GEMM | max abs diff | within {TOLERANCE:g} | setup (s) |")
    print("|---|---|---|---|---|---|---|---|")
    for mchan, fen in models.items():
        reference = None
        for option in options:
            if option.startswith("bf16") and not has_bf16:
                print(f"| {mchan} | {option} | not supported (no avx512_bf16 / amx_bf16 or no oneDNN) | | | | | |")
                continue
            try:
                with torch.inference_mode():
                    result = run_option(option, fen, image, reference, args.warmup, args.repeats)
            except Exception as error:  # a backend may be missing (compiler for torch.compile, oneDNN for jit)
                message = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
                print(f"| {mchan} | {option} | failed: {message[:120]} | | | | | |")
                continue
            if reference is None:
                reference = result["output"]
            rate = work[mchan] / result["time_s"]
            within = "bf16" if option.startswith("bf16") else ("yes" if result["deviation"] <= TOLERANCE else "NO")
            print(
                f"| {mchan} | {option} | {result['time_s']:.3f} | {rate:.1f} | {rate / gemm:.0%} "
                f"| {result['deviation']:.1e} | {within} | {result['setup_s']:.2f} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
