import platform
import resource

import pytest
import torch

from rdn_kornia import memory

glibc_only = pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="mallopt is glibc's")


def _page_faults_of_fresh_tensor(num_bytes: int) -> int:
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    tensor = torch.ones(num_bytes // 4)  # writes every page
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
    del tensor
    return faults


@glibc_only
def test_kept_memory_is_reused_without_page_faults():
    assert memory.keep_freed_memory()
    num_bytes = 64 * 2**20  # above glibc's largest mmap threshold (32 MB): mmap-ed and paged in afresh by default
    pages = num_bytes // resource.getpagesize()
    # small allocations in between may split a freed block (the next one then extends the heap) until the heap
    # holds enough free blocks; by default every one of these allocations pages in all its pages
    faults = [_page_faults_of_fresh_tensor(num_bytes) for _ in range(12)]
    assert sum(faults[6:]) < 2 * pages, faults


@glibc_only
def test_release_returns_free_memory():
    memory.keep_freed_memory()
    _page_faults_of_fresh_tensor(64 * 2**20)
    assert memory.release_freed_memory()


def test_without_glibc_nothing_happens(monkeypatch):
    monkeypatch.setattr(memory, "_glibc", lambda: None)
    assert not memory.keep_freed_memory()
    assert not memory.release_freed_memory()


@pytest.mark.parametrize("max_bytes", [-1, 2**31])
def test_max_bytes_out_of_range(max_bytes):
    with pytest.raises(ValueError, match="max_bytes"):
        memory.keep_freed_memory(max_bytes)
