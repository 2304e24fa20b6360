"""A bounded competing CPU load and interleaved timing, for benchmarks that report quiet and loaded figures.

A learner's laptop is rarely idle: a browser, a DataLoader's workers beside the training process. The
benchmarks time each implementation twice, alone and beside :func:`competing_load`, a background process of
their own that keeps ``threads`` cores busy with matrix products (another PyTorch job) for at most
``max_seconds`` and is stopped when the ``with`` block ends.
"""

from __future__ import annotations

import contextlib
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Iterator

from _timing import wall_times

_LOAD_PROGRAM = """
import sys, time, torch
torch.set_num_threads(int(sys.argv[1]))
deadline = time.monotonic() + float(sys.argv[2])
a = torch.randn(512, 512)
while time.monotonic() < deadline:
    a = torch.tanh(a @ a)  # tanh keeps the values bounded
"""


@contextlib.contextmanager
def competing_load(threads: int = 2, max_seconds: float = 600.0) -> Iterator[subprocess.Popen]:
    """Run a ``threads``-thread PyTorch job in a child process while the ``with`` block runs.

    The child stops by itself after ``max_seconds`` and is terminated (then killed) when the block ends,
    so an interrupted benchmark leaves nothing behind for long.
    """
    child = subprocess.Popen([sys.executable, "-c", _LOAD_PROGRAM, str(threads), str(max_seconds)],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(1.0)  # let it start and take its cores
    try:
        yield child
    finally:
        child.terminate()
        try:
            child.wait(timeout=5)
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait()


def interleaved_medians(functions: dict[str, Callable[[], object]], repeats: int,
                        clock: Callable[[], float] = time.perf_counter) -> dict[str, float]:
    """Median seconds of each function, one warm-up call each first, then ``repeats`` rounds interleaved
    (a, b, c, a, b, c, …) so that a change of load hits all of them alike; ``clock`` as in ``wall_times``."""
    for function in functions.values():
        function()
    times: dict[str, list[float]] = {name: [] for name in functions}
    for _ in range(repeats):
        for name, function in functions.items():
            times[name] += wall_times(function, 1, warm_up=False, clock=clock)
    return {name: statistics.median(values) for name, values in times.items()}


def load_average() -> str:
    """The 1-minute load average and the CPU count, for the report."""
    return f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs"


def quiet_and_loaded(functions: dict[str, Callable[[], object]], repeats: int, mode: str,
                     load_threads: int = 2, clock: Callable[[], float] = time.perf_counter
                     ) -> dict[str, dict[str, float]]:
    """Interleaved medians without the competing load and/or with it: ``{"quiet": …, "loaded": …}``.

    ``mode`` is ``"quiet"``, ``"loaded"`` or ``"both"``; ``clock`` as in ``wall_times``.
    """
    results: dict[str, dict[str, float]] = {}
    if mode in ("quiet", "both"):
        results["quiet"] = interleaved_medians(functions, repeats, clock)
    if mode in ("loaded", "both"):
        with competing_load(load_threads):
            results["loaded"] = interleaved_medians(functions, repeats, clock)
    return results
