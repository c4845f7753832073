"""The read-ahead iterator: order, errors in the producer, early stop."""

import threading
import time

import pytest

from vizloc.io.prefetch import prefetch


def test_items_come_in_order():
    assert list(prefetch(range(1000), depth=4)) == list(range(1000))


def test_an_error_in_the_producer_reaches_the_consumer_after_the_good_items():
    def gen():
        yield 1
        yield 2
        raise ValueError("frame 3 is corrupt")

    got = []
    with pytest.raises(ValueError, match="frame 3"):
        for x in prefetch(gen()):
            got.append(x)
    assert got == [1, 2]


def test_leaving_early_stops_the_producer_thread():
    produced = []

    def gen():
        for i in range(10_000):
            produced.append(i)
            yield i

    it = prefetch(gen(), depth=2)
    assert next(it) == 0
    it.close()
    time.sleep(0.2)
    assert len(produced) < 10
    assert not [t for t in threading.enumerate() if t.name == "vizloc-prefetch"]
