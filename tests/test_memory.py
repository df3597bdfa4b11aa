import platform
import resource
import subprocess
import sys

import pytest

from rdn_kornia import memory

glibc_only = pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="mallopt is glibc's")


_FAULTS_PER_ALLOCATION = """
import resource, sys, torch
from rdn_kornia import memory
if sys.argv[1] == "keep":
    assert memory.keep_freed_memory()
def faults():
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    tensor = torch.ones(2**24)  # 64 MB, above glibc's largest mmap threshold (32 MB); writes every page
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
print(*[faults() for _ in range(10)])
"""


def _faults_per_allocation(mode: str) -> list[int]:
    """Minor page faults of 10 successive 64-MB tensors in a fresh process (a heap that earlier tests did not
    fragment)."""
    command = [sys.executable, "-c", _FAULTS_PER_ALLOCATION, mode]
    return [int(count) for count in subprocess.run(command, capture_output=True, text=True, check=True).stdout.split()]


@glibc_only
def test_kept_memory_is_reused_without_page_faults():
    pages = 2**26 // resource.getpagesize()
    # by default each allocation is a fresh mmap, paged in again; kept memory is reused after the heap has grown
    assert all(count > 0.9 * pages for count in _faults_per_allocation("default"))
    kept = _faults_per_allocation("keep")
    assert sum(kept[5:]) < 0.1 * pages, kept


_RELEASE = """
import torch
from rdn_kornia import memory
assert memory.keep_freed_memory()
tensor = torch.ones(2**24)
del tensor  # 64 MB now free in the heap
print(memory.release_freed_memory())
"""


@glibc_only
def test_release_returns_free_memory():
    result = subprocess.run([sys.executable, "-c", _RELEASE], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "True"


def test_building_a_feature_leaves_malloc_alone(monkeypatch):
    """A library call never retunes the host process's allocator: only an explicit keep_freed_memory() does."""
    calls = []
    monkeypatch.setattr(memory, "_glibc", lambda: calls.append("libc") or None)
    from rdn_kornia import RDNFeature

    RDNFeature.from_pretrained()
    assert calls == []


def test_without_glibc_nothing_happens(monkeypatch):
    monkeypatch.setattr(memory, "_glibc", lambda: None)
    assert not memory.keep_freed_memory()
    assert not memory.release_freed_memory()


@pytest.mark.parametrize("max_bytes", [-1, 2**31])
def test_max_bytes_out_of_range(max_bytes):
    with pytest.raises(ValueError, match="max_bytes"):
        memory.keep_freed_memory(max_bytes)
