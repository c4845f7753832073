"""glibc's allocator set to keep freed memory for the next frame's arrays.

A localization step allocates and frees arrays of 0.2–1 MB per frame: the decoded picture,
the query's shifted windows, the prepared query and its pickle, the gathered key frames.
glibc serves such sizes with ``mmap`` and returns them with ``munmap``, or trims them off the
heap's top once more than a megabyte is free there, so every frame faults its pages in afresh
(measured: 245 page faults per frame in the query preparation alone, a fifth of the
describing process's CPU time spent in the kernel). :func:`keep_freed_memory` raises the mmap
threshold to 8 MB and lets the heap keep up to 32 MB free at its top: the same pages serve
frame after frame. The memory kept is bounded by those figures; a process's results do not
change.

It changes the whole process's allocator, so it is called where a process does a run's
frame work: the describing child, and the process computing the filter's steps. Elsewhere
than glibc (no ``mallopt``) it does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools

_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3
MMAP_THRESHOLD_BYTES = 8 << 20
TRIM_THRESHOLD_BYTES = 32 << 20
TOP_PAD_BYTES = 16 << 20


@functools.cache
def keep_freed_memory() -> bool:
    """Set the thresholds once per process; True when glibc took them."""
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        mallopt = ctypes.CDLL(name).mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    settings = (
        (_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES),
        (_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES),
        (_M_TOP_PAD, TOP_PAD_BYTES),
    )
    return all(mallopt(param, value) == 1 for param, value in settings)
