"""vizloc.blas: a block on one BLAS thread, the thread count restored after it (also on error)."""

from __future__ import annotations

import numpy as np
import pytest
from threadpoolctl import ThreadpoolController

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
