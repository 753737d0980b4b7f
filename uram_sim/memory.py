"""The process's heap: keeping freed memory for reuse instead of handing it back to the OS.

glibc serves each allocation above 128 KB (its default, raised as such blocks are freed) with
its own ``mmap`` and returns it at ``free``; heap memory above 128 KB at the top of an arena is
returned too. The next allocation of the same size then faults every one of its pages in
again. An S = 10 prediction of the Bayesian UNet allocates and frees a few megabytes of
activations per layer, which came to 1500–2500 page faults per prediction, about 4 of its
22 ms on a 2-core AMD EPYC (8 faults with the settings below, and the same peak memory).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools

MMAP_THRESHOLD_BYTES = 32 << 20  # glibc's largest allowed on 64-bit; bigger blocks still get their own mmap
TRIM_THRESHOLD_BYTES = 256 << 20  # free memory an arena keeps at its top before returning it

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # mallopt's parameter numbers (malloc.h)


@functools.cache
def retain_freed_heap() -> bool:
    """Have glibc's allocator keep freed blocks below 32 MB for reuse, for the whole process.

    Idempotent. Returns False, and changes nothing, where the C library is not glibc.
    """
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
        libc.gnu_get_libc_version  # noqa: B018 - glibc only: musl and macOS have no such symbol
    except (OSError, AttributeError, TypeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES) and mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES))
