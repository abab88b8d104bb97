"""harness.parallel: worker processes give the same results as one process, in order, and can be cancelled."""

from __future__ import annotations

import time

import pytest

from harness.cancel import Cancelled, CancelToken
from harness.parallel import default_workers, process_map


def square_slowly(x: int) -> int:
    time.sleep(0.05)
    return x * x


def test_same_results_in_order():
    items = list(range(9))
    seen: list[int] = []
    assert process_map(square_slowly, items, workers=2, done=seen.append) == [x * x for x in items]
    assert seen[-1] == 9 and seen == sorted(seen)
    assert process_map(square_slowly, items, workers=1) == [x * x for x in items]
    assert default_workers() >= 1


def test_cancel_stops_handing_out_work():
    token = CancelToken()
    token.cancel()
    with pytest.raises(Cancelled):
        process_map(square_slowly, list(range(50)), workers=2, cancel=token)
    with pytest.raises(Cancelled):
        process_map(square_slowly, list(range(50)), workers=1, cancel=token)


def test_worker_exception_propagates():
    with pytest.raises(ZeroDivisionError):
        process_map(_inverse, [1, 0, 2], workers=2)


def _inverse(x: int) -> float:
    return 1 / x


def count_and_report(n: int, context) -> int:
    """Sends n messages (then its result) and checks its token between them."""
    for k in range(n):
        context.send((n, k))
        if context.cancel is not None:
            context.cancel.check()
    return n


def wait_for_cancel(n: int, context) -> int:
    """Runs until its token is set (at most 30 s), reporting that it started."""
    context.send(("started", n))
    t0 = time.monotonic()
    while time.monotonic() - t0 < 30:
        context.cancel.check()
        time.sleep(0.01)
    return -1


@pytest.mark.parametrize("workers", [1, 2])
def test_messages_and_results_reach_the_parent(workers):
    """Every message of every job arrives (in order per job), results arrive once each by index."""
    got: list[tuple[int, int]] = []
    results: dict[int, int] = {}
    out = process_map(count_and_report, [3, 5, 2], workers=workers, on_message=got.append,
                      on_result=results.__setitem__)
    assert out == [3, 5, 2] and results == {0: 3, 1: 5, 2: 2}
    for n in (3, 5, 2):
        assert [k for m, k in got if m == n] == list(range(n))


def test_cancel_reaches_running_jobs():
    """A cancellation while two jobs run stops both at their next check (well before their 30 s),
    and the parent raises Cancelled after they ended."""
    token = CancelToken()
    started: list[object] = []

    def on_message(m):
        started.append(m)
        if len(started) == 2:
            token.cancel()

    t0 = time.monotonic()
    with pytest.raises(Cancelled):
        process_map(wait_for_cancel, [1, 2], workers=2, cancel=token, on_message=on_message)
    assert len(started) == 2 and time.monotonic() - t0 < 20


def sleep_long(x: int) -> int:
    time.sleep(30.0)  # stands for one long C call (an LQG sweep), which no check can interrupt
    return x


def test_cancel_ends_running_pure_jobs_at_once():
    """Jobs without a context write nothing: a cancellation kills them instead of waiting 30 s for them."""
    import threading

    token = CancelToken()
    fired: list[float] = []
    threading.Timer(1.0, lambda: (fired.append(time.monotonic()), token.cancel())).start()
    with pytest.raises(Cancelled):
        process_map(sleep_long, [1, 2, 3], workers=2, cancel=token)
    assert time.monotonic() - fired[0] < 2.0
