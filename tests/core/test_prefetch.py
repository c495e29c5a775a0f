"""gasmap.io.prefetch: read-ahead on a thread keeps order, bounds memory, re-raises at the item."""

from __future__ import annotations

import threading
import time

import pytest

from gasmap.io import prefetch


def test_prefetch_keeps_order_and_reads_ahead_boundedly():
    produced = []

    def items():
        for i in range(20):
            produced.append(i)
            yield i

    seen = []
    for x in prefetch(items(), ahead=2):
        time.sleep(0.002)
        assert len(produced) <= x + 1 + 3      # at most `ahead` queued + one being produced
        seen.append(x)
    assert seen == list(range(20))
    assert list(prefetch(iter(range(5)), ahead=0)) == list(range(5))


def test_prefetch_reraises_at_the_failing_item():
    def items():
        yield 1
        yield 2
        raise ValueError("frame 3 is corrupt")

    got = []
    with pytest.raises(ValueError, match="frame 3"):
        for x in prefetch(items()):
            got.append(x)
    assert got == [1, 2]


def test_prefetch_stops_its_thread_when_the_consumer_stops():
    def endless():
        i = 0
        while True:
            i += 1
            yield i

    before = threading.active_count()
    for x in prefetch(endless(), ahead=2):
        if x == 3:
            break
    deadline = time.time() + 5
    while threading.active_count() > before and time.time() < deadline:
        time.sleep(0.01)
    assert threading.active_count() == before
