"""What this CPU computes with: whether it has bfloat16 natively or at all, which instruction set torch's kernels
(ATen's and oneDNN's) use, restricted or not (``ATEN_CPU_CAPABILITY``, ``ONEDNN_MAX_CPU_ISA``), and how many of its
cores other processes keep busy (:func:`load_adapted_threads`)."""

from __future__ import annotations

import contextlib
import functools
import os
import platform
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import torch

__all__ = [
    "Bf16Unsupported",
    "CompileUnsupported",
    "Int8Unsupported",
    "bf16_kernels",
    "compile_supported",
    "cpu_report",
    "int8_supported",
    "load_adapted_threads",
    "native_bf16",
    "onednn_isa",
    "other_runnable_threads",
    "require_bf16_kernels",
    "require_compile_support",
    "require_int8_support",
    "threads_for_load",
]

#: the environment variables that restrict torch's CPU kernels to a lower instruction set
RESTRICTIONS = ("ATEN_CPU_CAPABILITY", "ONEDNN_MAX_CPU_ISA")
#: set to ``0`` to keep torch's thread count whatever the load (:func:`load_adapted_threads`)
ADAPTIVE_THREADS = "RDN_KORNIA_ADAPTIVE_THREADS"


class Bf16Unsupported(ValueError):
    """``bf16=True`` on a CPU without oneDNN's bfloat16 convolutions."""


class Int8Unsupported(ValueError):
    """int8 asked for where torch has no oneDNN int8 convolutions (:func:`int8_supported`)."""


class CompileUnsupported(ValueError):
    """``compile=True`` where inductor's compiled FEN gives wrong descriptors (:func:`compile_supported`)."""


def _restriction_allows_bf16() -> bool:
    """Whether ``ONEDNN_MAX_CPU_ISA``, if set, leaves oneDNN an instruction set with bfloat16 (AVX-512, AMX, or
    AVX2_VNNI_2 with AVX-NE-CONVERT); torch's probes read the hardware and ignore it."""
    cap = os.environ.get("ONEDNN_MAX_CPU_ISA", "").strip().upper()
    return not cap or cap == "ALL" or cap.startswith(("AVX512", "AMX", "AVX10", "AVX2_VNNI_2"))


@functools.cache
def native_bf16() -> bool:
    """Whether this CPU computes bfloat16 natively (AMX or AVX512-BF16), where bf16 autocast is faster than
    float32, and ``ONEDNN_MAX_CPU_ISA`` does not restrict oneDNN below it."""
    try:
        native = torch.cpu._is_amx_tile_supported() or torch.cpu._is_avx512_bf16_supported()
    except AttributeError:  # torch.cpu's probes (torch >= 2.1) are private: without them, assume no
        return False
    return bool(native) and _restriction_allows_bf16()


@functools.cache
def bf16_kernels() -> bool:
    """Whether oneDNN has bfloat16 convolutions on this CPU at all (AMX, AVX-512 BW/VL/DQ or AVX-NE-CONVERT, and
    no ``ONEDNN_MAX_CPU_ISA`` below them): without them a fused bfloat16 convolution raises inside torch. True where
    :func:`native_bf16` is."""
    try:
        supported = native_bf16() or bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False
    return supported and _restriction_allows_bf16()


def require_bf16_kernels() -> None:
    """Refuse bfloat16 on a CPU without oneDNN's bfloat16 convolutions (:func:`bf16_kernels`).

    Raises:
        Bf16Unsupported: names the CPU's instruction set and the options that run there.
    """
    if not bf16_kernels():
        raise Bf16Unsupported(
            "bf16=True (--bf16) needs a CPU with bfloat16 convolutions (AMX, AVX-512 BW/VL/DQ or AVX-NE-CONVERT), "
            f"and this one has {torch.backends.cpu.get_cpu_capability()}: leave bf16 unset (bfloat16 only where the "
            "CPU has it natively) or pass bf16=False (--no-bf16) for float32"
        )


def compile_supported() -> bool:
    """Whether inductor's compiled FEN (``compile=True``) computes correct descriptors here: not where
    ``ATEN_CPU_CAPABILITY`` restricts ATen below an AVX-512 CPU's AVX-512, where torch 2.13's compiled FEN returns
    zeros (a test)."""
    return not (_hardware_isa() in ("AMX", "AVX-512") and torch.backends.cpu.get_cpu_capability() != "AVX512")


def require_compile_support() -> None:
    """Refuse ``compile=True`` where :func:`compile_supported` is false.

    Raises:
        CompileUnsupported: names the restriction and what runs instead.
    """
    if not compile_supported():
        raise CompileUnsupported(
            f"compile=True under ATEN_CPU_CAPABILITY={os.environ.get('ATEN_CPU_CAPABILITY', '')} on this AVX-512 CPU "
            "gives wrong descriptors with torch's inductor: unset ATEN_CPU_CAPABILITY, or leave compile=False (eager)"
        )


_ONEDNN_PROBE = """
import torch
image, weight = torch.rand(1, 16, 32, 32), torch.rand(16, 16, 3, 3)
with torch.backends.mkldnn.verbose(torch.backends.mkldnn.VERBOSE_ON):  # a oneDNN convolution, whatever the size
    torch.ops.mkldnn._convolution_pointwise(image, weight, None, [1, 1], [1, 1], [1, 1], 1, "none", [], "")
"""


@functools.cache
def onednn_isa() -> str:
    """The instruction set oneDNN dispatches to in this environment (``ONEDNN_MAX_CPU_ISA`` included), as its
    verbose mode prints it (``"Intel AVX2"``), or ``"unknown"``. Runs one convolution in a child process (about a
    second), since oneDNN prints it once per process."""
    try:
        result = subprocess.run(
            [sys.executable, "-c", _ONEDNN_PROBE], capture_output=True, text=True, timeout=120, env=os.environ.copy()
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    for line in result.stdout.splitlines():
        if ",cpu,isa:" in line:
            return line.split(",cpu,isa:", 1)[1].strip()
    return "unknown"


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _hardware_isa() -> str:
    probes = (("AMX", "_is_amx_tile_supported"), ("AVX-512", "_is_avx512_supported"), ("AVX2", "_is_avx2_supported"))
    for name, probe in probes:
        if getattr(torch.cpu, probe, lambda: False)():
            return name
    return platform.machine()


def cpu_report() -> dict[str, object]:
    """The CPU and the kernels torch runs on it, for benchmark records: ``cpu`` (model name), ``isa`` (the
    hardware's best of AMX / AVX-512 / AVX2), ``aten`` and ``onednn`` (what the kernels use here), ``restricted``
    (the restricting environment variables that are set), ``native_bf16`` and ``label``, one line for a table."""
    restricted = {name: os.environ[name] for name in RESTRICTIONS if os.environ.get(name)}
    report: dict[str, object] = {
        "cpu": _cpu_name(),
        "isa": _hardware_isa(),
        "aten": torch.backends.cpu.get_cpu_capability(),
        "onednn": onednn_isa(),
        "restricted": restricted,
        "native_bf16": native_bf16(),
    }
    kernels = f"ATen {report['aten']}, oneDNN {report['onednn']}"
    where = f"restricted by {', '.join(f'{k}={v}' for k, v in restricted.items())}: " if restricted else ""
    report["label"] = f"{report['cpu']} ({report['isa']}; {where}{kernels})"
    return report


def int8_supported() -> bool:
    """Whether this machine runs oneDNN's int8 convolutions: an x86-64 CPU and a torch built with oneDNN."""
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return False
    if not torch.backends.mkldnn.is_available() or "onednn" not in torch.backends.quantized.supported_engines:
        return False
    return hasattr(torch.ops.onednn, "qconv2d_pointwise") and hasattr(torch.ops.onednn, "qconv_prepack")


def require_int8_support() -> None:
    """Refuse int8 where :func:`int8_supported` is false.

    Raises:
        Int8Unsupported: naming the machine and what it lacks.
    """
    if not int8_supported():
        raise Int8Unsupported(
            f"int8 needs oneDNN's int8 convolutions (an x86-64 CPU and a torch built with oneDNN); this machine is "
            f"{platform.machine()!r} with quantized engines {torch.backends.quantized.supported_engines}: use float32 "
            "(int8=False, or fen.quantize(None) for a FEN quantized elsewhere)"
        )


def other_runnable_threads(proc: Path = Path("/proc")) -> int | None:
    """How many threads of other processes are runnable now (on a core, or waiting for one), host-wide: the kernel's
    count of runnable threads (``procs_running`` of ``/proc/stat``) less this process's own runnable ones
    (``/proc/self/task/*/stat``, its OpenMP workers included). ``None`` where ``proc`` cannot be read (not Linux)."""
    try:
        stat = (proc / "stat").read_text()
        running = next(int(line.split()[1]) for line in stat.splitlines() if line.startswith("procs_running "))
        tasks = list((proc / "self" / "task").iterdir())
    except (OSError, StopIteration, ValueError, IndexError):
        return None
    own = 0
    for task in tasks:
        try:  # bytes: a thread's name need not be UTF-8; it may hold spaces and parentheses, the state follows the last
            own += (task / "stat").read_bytes().rsplit(b")", 1)[1].split()[0] == b"R"
        except (OSError, IndexError):  # a thread that ended meanwhile
            continue
    return max(0, running - own)


def threads_for_load(threads: int, proc: Path = Path("/proc")) -> int:
    """``threads`` torch threads, fewer where other processes keep the machine's cores busy: at most the cores
    (``os.cpu_count()``, host-wide like the count of runnable threads) that their runnable threads
    (:func:`other_runnable_threads`) leave idle, at least 1; ``threads`` where the load cannot be read."""
    others = other_runnable_threads(proc)
    if others is None:
        return threads
    return max(1, min(threads, (os.cpu_count() or 1) - others))


#: per Python thread (torch's thread count is one per thread): whether a block of :func:`load_adapted_threads` runs
_ADAPTING = threading.local()


@contextlib.contextmanager
def load_adapted_threads() -> Iterator[int]:
    """Run a block with torch's intra-op threads lowered to :func:`threads_for_load` of its current count, and set back
    after: on cores that other processes keep busy, threads that wait at every parallel region for a descheduled
    sibling are slower than fewer threads. Yields the count the block runs with.

    The load is read once, when the block starts. torch keeps one count per thread, so each Python thread adapts its
    own; a block inside another of the same thread (RDNMatcher's calls of its feature) keeps the count it finds.
    torch reads the count a thread starts with when the thread first uses torch: a Python thread that does so while a
    block has lowered the count keeps the lowered count. With ``RDN_KORNIA_ADAPTIVE_THREADS=0`` (exactly ``0``) no
    block changes the count.
    """
    if os.environ.get(ADAPTIVE_THREADS, "1") == "0" or getattr(_ADAPTING, "active", False):
        yield torch.get_num_threads()
        return
    _ADAPTING.active = True
    try:
        threads = torch.get_num_threads()
        adapted = threads if threads == 1 else threads_for_load(threads)
        if adapted != threads:
            torch.set_num_threads(adapted)
        try:
            yield adapted
        finally:
            if adapted != threads:
                torch.set_num_threads(threads)
    finally:
        _ADAPTING.active = False
