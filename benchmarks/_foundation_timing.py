"""Timing helper shared by the foundation benchmarks (scripts, not tests)."""

from __future__ import annotations

import time
from typing import Callable, NamedTuple, TypeVar

T = TypeVar("T")


class Timing(NamedTuple):
    """Best wall-clock and best process CPU time (all threads) of repeated runs, in s."""

    wall: float
    cpu: float


def best_of(fn: Callable[[], T], repeats: int) -> tuple[Timing, T]:
    """Run ``fn`` ``repeats`` times (at least once); return the best times and a result.

    The minimum is the least disturbed run on a shared machine. CPU time divided by the thread
    count estimates the wall time on otherwise idle cores when the machine is busy.
    """
    wall, cpu, out = float("inf"), float("inf"), None
    for _ in range(max(1, repeats)):
        w0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        wall = min(wall, time.perf_counter() - w0)
        cpu = min(cpu, time.process_time() - c0)
    return Timing(wall, cpu), out  # type: ignore[return-value]
