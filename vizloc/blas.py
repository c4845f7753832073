"""One BLAS thread for the small matrix products of a filter step.

A step multiplies a few hundred descriptor rows by a few dozen shifted query windows
(``(S, 2048) @ (2048, 39)``, well under a millisecond on one core). OpenBLAS splits such a
product over every core and spins its threads while it waits for them; beside the process
that decodes the query (and on a machine shared with other work) those threads wait for a
core, and one product took 56 ms (median) instead of 0.35 ms on one thread (measured on the
project's loaded 2-core machine). :func:`one_blas_thread` sets the BLAS libraries numpy
loaded to one thread for a block and restores their count afterwards (about 30 µs).
"""

from __future__ import annotations

import functools
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
from threadpoolctl import ThreadpoolController


@functools.cache
def _blas_libraries() -> tuple[Any, ...]:
    np.ones(1) @ np.ones(1)  # numpy loads its BLAS on first use
    return tuple(ThreadpoolController().select(user_api="blas").lib_controllers)


@contextmanager
def one_blas_thread() -> Iterator[None]:
    """Run the block with every BLAS library numpy uses on one thread."""
    libs = _blas_libraries()
    before = [lib.get_num_threads() for lib in libs]
    for lib in libs:
        lib.set_num_threads(1)
    try:
        yield
    finally:
        for lib, n in zip(libs, before, strict=True):
            lib.set_num_threads(n)
