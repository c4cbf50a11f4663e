"""lvlgpu.engine.memory: freed buffers are reused, not faulted in again (issue 23)."""

import subprocess
import sys

import pytest

PROBE = r"""
import resource, sys
import numpy as np

def faults(rounds=20):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(rounds):  # a chunk's buffers: four of 2 MB alive at once, then freed
        bufs = [np.ones(2 << 20, np.uint8) for _ in range(4)]
        del bufs
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before

faults(2)
plain = faults()
from lvlgpu.engine.memory import keep_freed_memory
ok = keep_freed_memory()
faults(2)
print(ok, plain, faults())
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_freed_chunk_buffers_are_not_faulted_in_again():
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, check=True)
    ok, plain, kept = out.stdout.split()
    assert ok == "True"
    # 20 rounds x 4 buffers x 512 pages faulted in afresh, against the pages of one round at most
    assert int(plain) > 20_000 and int(kept) < int(plain) / 10, (plain, kept)


def test_keep_freed_memory_answers_the_same_twice():
    from lvlgpu.engine.memory import keep_freed_memory

    assert keep_freed_memory() == keep_freed_memory()
