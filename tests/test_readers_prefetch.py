"""The read-ahead thread: items in order, errors after the items before them, early close, and a
thread that dies without a word is an error, not a hang."""

from __future__ import annotations

import threading
import types

import pytest

from readers import _prefetch
from readers._prefetch import prefetch


def test_items_arrive_in_order_and_an_error_after_the_items_before_it() -> None:
    def items():
        yield from range(10)
        raise ValueError("bad chunk")

    got = []
    with pytest.raises(ValueError, match="bad chunk"):
        for x in prefetch(items(), depth=2):
            got.append(x)
    assert got == list(range(10))


def test_closing_early_stops_the_thread_and_closes_the_source() -> None:
    closed = threading.Event()

    def items():
        try:
            for i in range(10_000):
                yield i
        finally:
            closed.set()

    it = prefetch(items(), depth=2, name="test-prefetch")
    assert next(it) == 0
    it.close()
    assert closed.wait(5)
    assert not any(t.name == "test-prefetch" for t in threading.enumerate())


def test_a_thread_that_dies_outside_its_target_is_an_error(monkeypatch) -> None:
    class Dead(threading.Thread):
        def run(self) -> None:  # ends at once: never runs the target, never hands anything over
            return

    monkeypatch.setattr(_prefetch, "threading",
                        types.SimpleNamespace(Thread=Dead, Event=threading.Event))
    with pytest.raises(RuntimeError, match="stopped without handing over"):
        list(prefetch(iter(range(3)), name="dead-prefetch"))
