"""A processor's clock mapped onto the host's monotonic clock, from its HEARTBEATs.

Every HEARTBEAT carries the processor's timer at emission (WSP/1 0x20) and arrives
with a host receive time. Receive time = emission + delay, and the delay (the
processor's send path, the network, the host's wake-up) is positive and variable,
with rare long spikes. A least-squares line through the pairs would carry the mean
delay and be pulled by every spike; the pairs that arrived fastest lie on the lower
envelope instead, and the classic minimum-delay skew estimate (the linear program
of Moon, Skelly and Towsley, 1999) takes the line under every pair of the window
that minimises the summed height of the pairs above it. That line is an edge of the
window's lower convex hull of (processor_s, host_s - processor_s); the summed height
above a line c + d x is n (mean(y) - (c + d mean(x))), so the best edge is the one
that spans mean(x): one hull pass, O(window), per heartbeat (1 s per processor),
never per sweep.

What it cannot see: the part of the delay that every pair has (the processor's own
emission delay, the network's minimum): the mapping is late by that much. Pure
logic: no clock is read here, the host times are given.
"""

from __future__ import annotations

import statistics
from collections import deque

from wmps_acq.assembler.model import HostClockState

#: Heartbeats kept per processor (1 per second: about 4 minutes). The line's error at the
#: window's newest end, where the cycles are, shrinks about as 1/WINDOW: with the delays
#: of tests/test_host_clock.py (exponential, mean 2 ms, 5 % 50 ms spikes) the worst of 30
#: seeds was 0.43 ms at 64, 0.28 ms at 128 and 0.15 ms at 256. A fit at 256 costs ~0.2-0.3
#: ms of Python per heartbeat (one a second per processor).
WINDOW = 256
#: Heartbeats before a mapping is given: one alone is as late as its own delay was; the
#: fastest of a few is close to the minimum (exponential delays of mean 2 ms: 0.5 ms).
MIN_SAMPLES = 4
#: Processor-time span (s) the window must cover before drift is fitted: below it the
#: delay jitter is a large part of the change drift makes, and the slope of the hull
#: edge is noise; the mapping is then offset-only (drift 0).
MIN_DRIFT_SPAN_S = 10.0


class HostClockFit:
    """Lower-envelope fit of host_monotonic_s = a + b * processor_s over recent heartbeats.

    `mapping` is (a, b), or None before `MIN_SAMPLES` heartbeats since the last reset.
    A reset (the fit starts over) follows a clock that went back (a restart), a
    heartbeat that reports the clock unlocked (its ticks cannot be trusted, and the
    clock may step when it locks again), a tick_hz change (its seconds are rescaled),
    and `reset()` (the assembler's own restart detection, which a sweep sees first).
    """

    def __init__(self, processor: int, window: int = WINDOW) -> None:
        self.processor = processor
        self.mapping: tuple[float, float] | None = None
        self.resets = 0
        # x: processor s since the first pair (full float precision at any timer value),
        # y: host s - processor s
        self._x: deque[float] = deque(maxlen=window)
        self._y: deque[float] = deque(maxlen=window)
        self._origin = 0.0
        self._tick_hz = 0.0
        self._line = (0.0, 0.0)  # (c, d): y = c + d x, in window coordinates

    def reset(self) -> None:
        """Forget every pair (nothing to forget: no reset counted)."""
        if self._x:
            self.resets += 1
        self._x.clear()
        self._y.clear()
        self.mapping = None

    def observe(self, ticks: int, tick_hz: float, host_s: float, unlocked: bool) -> None:
        """One HEARTBEAT: its ticks, the processor's tick_hz, its host receive time (s)."""
        if unlocked or tick_hz != self._tick_hz:
            self.reset()
            self._tick_hz = tick_hz
            if unlocked:
                return
        processor_s = ticks / tick_hz
        if not self._x:
            self._origin = processor_s
        x = processor_s - self._origin
        if self._x and x <= self._x[-1]:
            if x == self._x[-1]:
                return  # the same heartbeat again (a duplicated frame)
            self.reset()  # the clock went back: a restart
            self._origin, x = processor_s, 0.0
        self._x.append(x)
        self._y.append(host_s - processor_s)
        if len(self._x) < MIN_SAMPLES:
            return
        c, d = self._line = self._fit()
        # host = p + c + d (p - origin)
        self.mapping = (c - d * self._origin, 1.0 + d)

    def _fit(self) -> tuple[float, float]:
        """(c, d) of the lower-hull edge under mean(x), or (min(y), 0) before drift."""
        xs, ys = self._x, self._y
        if xs[-1] - xs[0] < MIN_DRIFT_SPAN_S:
            return min(ys), 0.0
        hx: list[float] = []  # Andrew's monotone chain, lower half: vertices' x and y
        hy: list[float] = []
        for x, y in zip(xs, ys, strict=True):
            # drop the last vertex while it is not below the chord from its predecessor
            while len(hx) >= 2 and (hx[-1] - hx[-2]) * (y - hy[-2]) <= (hy[-1] - hy[-2]) * (
                x - hx[-2]
            ):
                hx.pop()
                hy.pop()
            hx.append(x)
            hy.append(y)
        mean_x = sum(xs) / len(xs)
        # the edge that spans the mean (x0 < mean <= x1): the last vertex is the newest pair
        k = next(k for k in range(1, len(hx)) if hx[k] >= mean_x)
        d = (hy[k] - hy[k - 1]) / (hx[k] - hx[k - 1])
        return hy[k - 1] - d * hx[k - 1], d

    def state(self) -> HostClockState:
        """The fit as health reports it."""
        if self.mapping is None:
            return HostClockState(self.processor, len(self._x), self._span(), resets=self.resets)
        c, d = self._line
        at = self._x[-1]
        heights = [y - (c + d * x) for x, y in zip(self._x, self._y, strict=True)]
        return HostClockState(
            self.processor,
            samples=len(self._x),
            span_s=self._span(),
            usable=True,
            offset_s=c + d * at,
            at_s=at + self._origin,
            drift_ppm=d * 1e6,
            delay_spread_s=statistics.median(heights),
            resets=self.resets,
        )

    def _span(self) -> float:
        return self._x[-1] - self._x[0] if self._x else 0.0
