"""retain_freed_memory: a freed large buffer is reused without page faults (glibc), not mapped again."""

import subprocess
import sys

import pytest

# Allocates and frees a 64 MB tensor (above glibc's mmap threshold) 16 times and prints the minor page faults of
# each round. By default every round maps the buffer again and faults all 16k pages in; with the heap kept,
# rounds reuse the same pages (a few early rounds may still fault while the heap settles).
PROBE = """
import resource, sys, torch
if sys.argv[1] == "retain":
    from flowpolicy.policy.allocator import retain_freed_memory
    assert retain_freed_memory()
faults = []
for _ in range(16):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    torch.ones(16 * 1024 * 1024)
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
print(" ".join(map(str, faults)))
"""
PAGES = 16 * 1024 * 1024 * 4 // 4096


def _faults(mode: str) -> list[int]:
    r = subprocess.run([sys.executable, "-c", PROBE, mode], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return [int(x) for x in r.stdout.split()]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's allocator")
def test_freed_buffers_are_reused_without_faulting_them_in_again():
    assert sum(_faults("default")[-4:]) >= 4 * PAGES * 0.9    # mapped and zeroed again every round
    assert sum(_faults("retain")[-4:]) < PAGES // 10          # the same pages, reused
