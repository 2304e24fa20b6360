"""Wall-clock timing shared by the benchmarks (run them as ``python bench/NAME.py``: this folder is on the path)."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable


def wall_times(function: Callable[[], object], repeats: int, warm_up: bool = True,
               clock: Callable[[], float] = time.perf_counter) -> list[float]:
    """Seconds taken by each of ``repeats`` calls of ``function()``, after one untimed warm-up call.

    ``clock`` is wall-clock time by default; ``time.process_time`` gives the CPU time of this process
    instead, which on one intra-op thread does not count the time other processes hold the core (on
    several threads it adds theirs up).
    """
    if warm_up:
        function()
    times = []
    for _ in range(repeats):
        start = clock()
        function()
        times.append(clock() - start)
    return times


def median_time(function: Callable[[], object], repeats: int = 7, warm_up: bool = True) -> float:
    """Median of :func:`wall_times`, in seconds."""
    return statistics.median(wall_times(function, repeats, warm_up))


def timed(function: Callable[[], object], repeats: int) -> tuple[float, float]:
    """(median, best) of :func:`wall_times` after a warm-up, in seconds."""
    times = wall_times(function, repeats)
    return statistics.median(times), min(times)
