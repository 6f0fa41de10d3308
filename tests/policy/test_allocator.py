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


# Allocates 256 MB in 64 KiB blocks (below glibc's mmap threshold: from the heap, on a thread of its own, as
# the server's loader does), frees all but every 16th (so the heap's top cannot shrink by itself) and prints
# the RSS before and after release_freed_memory().
RELEASE_PROBE = """
import threading
from flowpolicy.policy.allocator import release_freed_memory
def rss_mb():
    return int(next(l for l in open("/proc/self/status") if l.startswith("VmRSS")).split()[1]) / 1024
kept = []
def churn():
    blocks = [bytearray(64 * 1024) for _ in range(4096)]
    kept.extend(blocks[::16])
    del blocks
t = threading.Thread(target=churn); t.start(); t.join()
before = rss_mb()
released = release_freed_memory()
print(before, rss_mb(), released)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's allocator")
def test_release_hands_a_threads_freed_heap_back_to_the_kernel():
    r = subprocess.run([sys.executable, "-c", RELEASE_PROBE], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    before, after, released = r.stdout.split()
    assert released == "True" and float(before) - float(after) > 128   # most of the 240 MB freed
