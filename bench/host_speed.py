"""How fast this host runs the kind of code the service's hot path is made of, right now.

The development machines are shared virtual machines: the same commit's stage
bench took 15-18 % of a core on one session's host and 38-56 % on another's,
and a host's speed swings within minutes. A CPU share means little without the
host's speed beside it, so the benchmarks print this probe with their results:
the best of several timings of a fixed workload mixing what a cycle spends its
time on (interpreter loops and calls, small numpy operations). Compare
benchmark numbers across hosts only as far as their probes agree.

Run alone: .venv/bin/python bench/host_speed.py
"""

from __future__ import annotations

import time

import numpy as np

#: Timings of the workload; the least is reported (the others include the host's pauses).
REPEAT = 7


def _workload() -> float:
    """A sum over 1,000 ints and 200 numpy operations on 12-element arrays."""
    total = float(sum(range(1000)))
    x = np.arange(12.0)
    for _ in range(50):
        y = x * 2.0
        y += x
        total += float(y.sum()) + float(np.dot(x, y))
    return total


def reference_us(repeat: int = REPEAT) -> float:
    """The workload's best wall time of ``repeat``, in microseconds (lower is faster)."""
    best = float("inf")
    for _ in range(repeat):
        start = time.perf_counter()
        _workload()
        best = min(best, time.perf_counter() - start)
    return best * 1e6


def describe() -> str:
    """One line for a benchmark's output."""
    return f"host speed probe (bench/host_speed.py): {reference_us():.0f} us (lower is faster)"


if __name__ == "__main__":
    print(describe())
