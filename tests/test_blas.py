"""vizloc.blas: a block on one BLAS thread, the thread count restored after it (also on error)."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from threadpoolctl import ThreadpoolController, threadpool_limits

from vizloc.blas import one_blas_thread


def _counts() -> list[int]:
    np.ones(2) @ np.ones(2)
    return [
        lib.num_threads for lib in ThreadpoolController().select(user_api="blas").lib_controllers
    ]


def test_one_blas_thread_inside_and_the_count_restored_after() -> None:
    before = _counts()
    assert before, "numpy loaded no BLAS library threadpoolctl knows"
    with one_blas_thread():
        assert _counts() == [1] * len(before)
    assert _counts() == before
    with pytest.raises(RuntimeError), one_blas_thread():
        raise RuntimeError("a failing step")
    assert _counts() == before


def _operands() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)  # a step's LCN product: (S, 2048) @ (2048, 39)
    a = rng.standard_normal((200, 2048)).astype(np.float32)
    return a, rng.standard_normal((2048, 39)).astype(np.float32)


def test_a_product_inside_is_the_one_thread_product_on_any_thread() -> None:
    # A run computed on a server's thread must give the steps it gives in a child. NumPy's
    # OpenBLAS ignored a process-wide count set from such a thread once the main thread had
    # set one: the thread's products were summed by two threads, in another order.
    a, b = _operands()
    with threadpool_limits(1, user_api="blas"):
        want = a @ b
    got: dict[str, np.ndarray] = {}
    with threadpool_limits(2, user_api="blas"):
        assert not np.array_equal(a @ b, want)  # two threads sum in another order
        with one_blas_thread():  # the main thread has set the count once
            got["main"] = a @ b

        def on_thread() -> None:
            with one_blas_thread():
                got["thread"] = a @ b

        t = threading.Thread(target=on_thread)
        t.start()
        t.join(30)
        assert np.array_equal(a @ b, got["main"]) is False  # restored to two threads after
    assert np.array_equal(got["main"], want) and np.array_equal(got["thread"], want)


def test_a_block_still_inside_keeps_one_thread_when_another_leaves_first() -> None:
    a, b = _operands()
    with threadpool_limits(1, user_api="blas"):
        want = a @ b
    first_in, second_in, first_out = threading.Event(), threading.Event(), threading.Event()
    got: list[np.ndarray] = []

    def first() -> None:
        with one_blas_thread():
            first_in.set()
            second_in.wait(10)
        first_out.set()

    with threadpool_limits(2, user_api="blas"):
        t = threading.Thread(target=first)
        t.start()
        first_in.wait(10)
        with one_blas_thread():
            second_in.set()
            first_out.wait(10)
            got.append(a @ b)  # the first block has left; this one has not
        t.join(10)
    assert np.array_equal(got[0], want)
