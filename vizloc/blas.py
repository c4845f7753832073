"""One BLAS thread for the small matrix products of a filter step.

A step multiplies a few hundred descriptor rows by a few dozen shifted query windows
(``(S, 2048) @ (2048, 39)``, well under a millisecond on one core). OpenBLAS splits such a
product over every core and spins its threads while it waits for them; beside the process
that decodes the query (and on a machine shared with other work) those threads wait for a
core, and one product took 56 ms (median) instead of 0.35 ms on one thread (measured on the
project's loaded 2-core machine). :func:`one_blas_thread` puts the BLAS libraries numpy and
OpenCV loaded on one thread for a block and restores their count afterwards (about 30 µs).

It also makes a step's results independent of where it runs: OpenBLAS sums a product split
over threads in another order (a run's particles differ from step ~30 on with two threads).
So the setting must hold on whichever thread computes. OpenBLAS (pthreads build) has one
thread pool per process, and threadpoolctl lets only one Python thread set its size (the
first to set it; the others' calls silently do nothing): a run computed on a server's thread,
after the main thread had set the size once, used every core. Here the blocks of every thread
share one setting: the first block to enter sets one thread (taking threadpoolctl's control
for itself), the last to leave restores the count.
"""

from __future__ import annotations

import functools
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
from threadpoolctl import ThreadpoolController


@functools.cache
def _blas_libraries() -> tuple[Any, ...]:
    np.ones(1) @ np.ones(1)  # numpy loads its BLAS on first use
    return tuple(ThreadpoolController().select(user_api="blas").lib_controllers)


def _set(libs: tuple[Any, ...], counts: list[int]) -> None:
    """Set each library's count from this thread, whichever thread threadpoolctl let set it
    before (OpenBLAS: only the controlling thread's limit is applied); control is released
    after, so that any thread (a ``threadpool_limits`` block) can set it next."""
    for lib, n in zip(libs, counts, strict=True):
        control = getattr(lib, "clear_controlling_thread", None)
        if control is not None:
            control(force=True)
        lib.set_num_threads(n)
        if control is not None:
            control()


_lock = threading.Lock()
_holders = 0  # blocks inside one_blas_thread now, on every thread
_restore: list[int] = []  # the counts from before the first of them


@contextmanager
def one_blas_thread() -> Iterator[None]:
    """Run the block with every BLAS library numpy and OpenCV use on one thread."""
    global _holders, _restore
    libs = _blas_libraries()
    with _lock:
        if _holders == 0:
            _restore = [lib.get_num_threads() for lib in libs]
            _set(libs, [1] * len(libs))
        _holders += 1
    try:
        yield
    finally:
        with _lock:
            _holders -= 1
            if _holders == 0:
                _set(libs, _restore)
