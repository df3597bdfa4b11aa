"""Host and device memory: how much a computation may allocate (:func:`available_memory`, and the error of one
refused before it allocates), and host-memory reuse for CPU inference, an explicit opt-in.

By default glibc serves every allocation above :data:`MMAP_THRESHOLD_MAX` with a fresh ``mmap`` and returns it to
the kernel when the tensor is freed, so each full-resolution activation of FEN is paged in (one fault and one zeroed
4-kB page at a time) on every call (``benchmarks/extraction.py`` times both settings). Keeping freed memory in the
heap, as inference runtimes keep an arena (ONNX Runtime's CPU arena, jemalloc / tcmalloc as PyTorch's tuning guide
recommends), lets the next extraction reuse it.

That setting is process-wide and glibc-only (Linux); elsewhere these functions do nothing and say so. No library
call of rdn_kornia changes it: an application that owns its process opts in (the ``rdn-kornia`` command does).
"""

from __future__ import annotations

import ctypes
import functools
import os
import platform

import torch

__all__ = [
    "FALLBACK_MEMORY",
    "MAX_KEPT_BYTES",
    "MMAP_THRESHOLD_MAX",
    "InsufficientMemoryError",
    "available_memory",
    "keep_freed_memory",
    "release_freed_memory",
]

#: the host memory :func:`available_memory` assumes where the system reports neither the available nor the physical
#: memory
FALLBACK_MEMORY = 8 * 2**30
_MEMINFO = "/proc/meminfo"

# mallopt parameters, from glibc's <malloc.h>
_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4
#: the most free memory at the top of the heap that :func:`keep_freed_memory` keeps (mallopt takes a C int)
MAX_KEPT_BYTES = 2**31 - 1
#: glibc's largest mmap threshold on 64-bit (``DEFAULT_MMAP_THRESHOLD_MAX``): by default every block above it is a
#: fresh ``mmap``, paged in 4 kB at a time, on every call; a block within it is served from the heap once freed
#: blocks of its size have raised the threshold
MMAP_THRESHOLD_MAX = 32 * 2**20


class InsufficientMemoryError(MemoryError, ValueError):
    """A computation refused before it allocates, because its estimated peak exceeds :func:`available_memory`; the
    message names the sizes, the estimate, the memory available and what to change.

    Both a ``MemoryError`` (what it is) and a ``ValueError`` (an input too large for this machine, which the
    ``rdn-kornia`` command reports in one line, as its other bad input).
    """


def available_memory(device: torch.device | str = "cpu") -> int | None:
    """The memory in bytes that tensors on ``device`` may take without swapping or running out.

    On the CPU ``MemAvailable`` of ``/proc/meminfo``, where the system has none the physical memory, else
    :data:`FALLBACK_MEMORY`; on a CUDA device its free memory plus what PyTorch's caching allocator holds unused;
    ``None`` (unknown) on other devices.
    """
    device = torch.device(device)
    if device.type == "cuda":
        free, _ = torch.cuda.mem_get_info(device)
        return free + torch.cuda.memory_reserved(device) - torch.cuda.memory_allocated(device)
    if device.type != "cpu":
        return None
    try:
        with open(_MEMINFO) as meminfo:
            for line in meminfo:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024  # in kB
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, OSError, ValueError):  # no sysconf (Windows), or no such name
        return FALLBACK_MEMORY


@functools.cache
def _glibc() -> ctypes.CDLL | None:
    if platform.libc_ver()[0] != "glibc":
        return None
    return ctypes.CDLL("libc.so.6")  # glibc's soname on every Linux architecture it supports


def keep_freed_memory(max_bytes: int = MAX_KEPT_BYTES) -> bool:
    """Make glibc's ``malloc`` keep freed memory for reuse instead of returning it to the kernel, process-wide.

    Large allocations then come from the heap (``M_MMAP_MAX = 0``), and up to ``max_bytes`` of free memory at its
    top is kept (``M_TRIM_THRESHOLD``). The process's resident memory stays near its peak, as with PyTorch's CUDA
    caching allocator; :func:`release_freed_memory` hands the free part back. Same descriptors, faster repeated
    extraction. It changes ``malloc`` for the whole process: call it only in a program that owns its process.

    Args:
        max_bytes: the free memory kept at the top of the heap, at most :data:`MAX_KEPT_BYTES`.

    Returns:
        whether the setting took effect (``False`` where the C library is not glibc).
    """
    if not 0 <= max_bytes <= MAX_KEPT_BYTES:
        raise ValueError(f"max_bytes must be in [0, {MAX_KEPT_BYTES}], got {max_bytes}")
    libc = _glibc()
    if libc is None:
        return False
    return bool(libc.mallopt(_M_MMAP_MAX, 0)) and bool(libc.mallopt(_M_TRIM_THRESHOLD, max_bytes))


def release_freed_memory() -> bool:
    """Return the heap's free memory to the kernel (glibc's ``malloc_trim(0)``), e.g. after a large image.

    Returns:
        whether any memory was returned (``False`` also where the C library is not glibc).
    """
    libc = _glibc()
    return libc is not None and bool(libc.malloc_trim(0))
