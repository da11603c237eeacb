"""jaxobs.memory.keep_freed_memory: freed large buffers reused without page faults."""

import platform
import subprocess
import sys

import pytest

from jaxobs._validation import JaxobsError
from jaxobs.memory import keep_freed_memory

# minor page faults of ten 64 MB buffers, each allocated, touched and freed: with the default
# allocator settings, then after keep_freed_memory() (in a fresh process: it is process-wide)
FAULTS = """
import resource
from jaxobs.memory import keep_freed_memory

def faults():
    b = b"x" * (64 << 20); del b
    f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(10):
        b = b"x" * (64 << 20); del b
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0

before = faults()
print(before, keep_freed_memory(), faults())
"""


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc's mallopt")
def test_keep_freed_memory_reuses_large_buffers():
    out = subprocess.run([sys.executable, "-c", FAULTS], capture_output=True, text=True,
                         check=True).stdout.split()
    before, kept, after = int(out[0]), out[1], int(out[2])
    assert kept == "True"
    assert before > 0.9 * 10 * 16384  # a fresh mmap per buffer: a fault per 4 kB page
    assert after < 100


def test_keep_freed_memory_refuses_bad_limit():
    with pytest.raises(JaxobsError, match="limit: expected bytes in"):
        keep_freed_memory(0)
