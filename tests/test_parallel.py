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
