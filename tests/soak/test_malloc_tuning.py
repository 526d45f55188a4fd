"""labflow's glibc malloc settings (labflow.cli): large blocks stay mapped on their own.

glibc's default raises its mmap threshold after each large free, so the next slide-sized
array comes from the heap instead; labflow fixes the threshold at 1 MiB. Seen here through
glibc's own count of mapped blocks (mallinfo2), in a fresh interpreter each time.
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

PROBE = """
import ctypes, sys
from labflow.cli import _tune_malloc

class MallInfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd",
                "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")]

_tune_malloc()
libc = ctypes.CDLL("libc.so.6")
libc.malloc.restype = ctypes.c_void_p
libc.free.argtypes = [ctypes.c_void_p]
libc.mallinfo2.restype = MallInfo2
libc.free(libc.malloc(8 << 20))  # a large free: glibc's default raises its threshold here
before = libc.mallinfo2().hblks
block = libc.malloc(2 << 20)
print(libc.mallinfo2().hblks - before)
"""


def mapped_after_a_large_free(env: dict[str, str]) -> int:
    clean = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    out = subprocess.run([sys.executable, "-c", PROBE], env={**clean, **env},
                         capture_output=True, text=True, check=True)
    return int(out.stdout)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc only")
def test_a_2_mib_block_is_mapped_on_its_own_even_after_a_larger_free():
    assert mapped_after_a_large_free({}) == 1


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc only")
def test_a_glibc_malloc_variable_leaves_glibc_to_its_defaults():
    # MALLOC_ARENA_MAX=0 is glibc's default; labflow then leaves the threshold dynamic too.
    assert mapped_after_a_large_free({"MALLOC_ARENA_MAX": "0"}) == 0
