"""scafusion_core.allocator: freed tensor memory is reused instead of faulted in again."""
import os
import platform
import subprocess
import sys

import pytest

from scafusion_core import allocator

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

_PROBE = r'''
import resource, sys, torch
from scafusion_core.allocator import retain_freed_memory
on = sys.argv[1] == '1' and retain_freed_memory()
faults = []
for _ in range(30):
    f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    x = torch.ones(12 << 20)         # 48 MiB, above glibc's largest dynamic mmap threshold
    x = None
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
print(int(on), max(faults[-10:]))    # the heap settles within a few frees
'''


def _probe(flag):
    out = subprocess.run([sys.executable, '-c', _PROBE, flag], cwd=ROOT, check=True,
                         capture_output=True, text=True).stdout.split()
    return int(out[0]), int(out[1])


@pytest.mark.skipif(platform.libc_ver()[0] != 'glibc', reason='mallopt is glibc only')
def test_retained_memory_is_not_faulted_in_again():
    """48 MiB allocated and freed repeatedly: 12,288 page faults each time by default, none
    once freed memory is retained (after the heap settles)."""
    on, faults_on = _probe('1')
    off, faults_off = _probe('0')
    assert on == 1 and off == 0
    assert faults_off > 10000
    assert faults_on < 500


def test_environment_switches_it_off(monkeypatch):
    """SCAFUSION_RETAIN_FREED_MEMORY=0 leaves glibc's defaults (nothing is called)."""
    monkeypatch.setenv(allocator.ENV, '0')
    assert allocator.retain_freed_memory() is False
