"""Per-(processor, transmitter) revolution tracking: which sweep starts a new revolution,
and the transmitter's rotation period measured from the data.

A processor reports one SWEEP per receiver channel for the same strobe, so the
first sweep of a revolution (a new revolution counter and a later t_sync) is the
one that feeds period tracking and clock alignment; the rest are O(1) no-ops.
"""

from __future__ import annotations

import math

#: The revolution counter is 32-bit and wraps (spec 3, SWEEP).
REVOLUTION_MASK = 0xFFFF_FFFF
#: Weight of a new period sample in the exponential mean (about a 20-revolution memory).
PERIOD_ALPHA = 0.05
#: A strobe this many periods before the newest one means the processor restarted.
RESTART_PERIODS = 8.0
#: Weight of a new squared period change in the jitter's exponential mean (about a
#: 200-revolution memory: 4 s at 50 rev/s), and the samples before it is used and reported
#: (a plain mean until then; from 30 changes its RMS is known to ~13 %, far better than the
#: 100 % of leaving it out).
JITTER_ALPHA = 0.005
JITTER_MIN_SAMPLES = 30
#: Period changes beyond this many of the current sigma count as that many (a strobe seen
#: late, a glitch): the estimate follows the spin's jitter, not single faults.
JITTER_CLIP_SIGMA = 5.0
#: A relative change beyond this is no spin jitter but a missed or spurious strobe (a
#: doubled or split period): left out.
JITTER_MAX_CHANGE = 1e-3
#: `RevolutionTracker.observe` results.
OLD, NEW, RESTARTED = 0, 1, 2


class RevolutionTracker:
    """Newest strobe and mean period, in processor ticks, of one transmitter on one processor,
    and how much the period changes from one revolution to the next.

    The period comes from SWEEP's own `period` field when it is non-zero, else
    from the strobe-to-strobe interval when the revolution counter advanced by
    exactly one (modulo 2**32), so a counter wrap is not a gap.

    The change matters because a scan angle divides by the period of the
    revolution before (WSP/1 section 1): every crossing of revolution k errs by
    ``theta * (P_k / P_(k-1) - 1)``. Its RMS over consecutive revolutions is
    ``sqrt(2)`` times the revolution-to-revolution jitter that ``[solver]
    period_jitter_ppm`` states (for white jitter), which `jitter_ppm` reports,
    measured, so that the configured value can be checked against the transmitter.
    """

    __slots__ = (
        "_change_var", "_last_sample", "change_rms", "jitter_samples", "last_revolution",
        "last_ticks", "period_ticks", "revolutions", "sweeps",
    )  # fmt: skip

    def __init__(self) -> None:
        self.last_revolution = -1
        self.last_ticks = -1
        self.period_ticks = 0.0
        self.revolutions = 0
        self.sweeps = 0  # every sweep of this pair from a configured receiver
        self._last_sample = 0.0  # the previous revolution's period, 0 when not known
        self._change_var = 0.0  # mean square of the relative period change
        self.jitter_samples = 0
        #: RMS relative period change from one revolution to the next, 0 before
        #: `JITTER_MIN_SAMPLES` consecutive revolutions (read for every sweep: kept ready).
        self.change_rms = 0.0

    @property
    def jitter_ppm(self) -> float | None:
        """Measured revolution-to-revolution period jitter (1-sigma, ppm), None before
        `JITTER_MIN_SAMPLES` consecutive revolutions."""
        if self.jitter_samples < JITTER_MIN_SAMPLES:
            return None
        return 1e6 * self.change_rms / math.sqrt(2.0)

    def forget(self) -> None:
        """Drop the timing learnt so far (the processor restarted); counts and the jitter
        estimate (a property of the transmitter) stay."""
        self.last_revolution = -1
        self.last_ticks = -1
        self.period_ticks = 0.0
        self._last_sample = 0.0

    def observe(self, revolution: int, t_sync: int, period: int) -> int:
        """Account one sweep: OLD, NEW (first of a newer revolution) or RESTARTED."""
        status = NEW
        if revolution == self.last_revolution or t_sync <= self.last_ticks:
            if (
                self.period_ticks <= 0.0
                or self.last_ticks - t_sync <= RESTART_PERIODS * self.period_ticks
            ):
                return OLD
            # Ticks jumped far back: the processor restarted. Start over.
            status = RESTARTED
            self.forget()
        sample = float(period)
        consecutive = (
            self.last_ticks >= 0 and (revolution - self.last_revolution) & REVOLUTION_MASK == 1
        )
        if sample <= 0.0 and consecutive:
            sample = float(t_sync - self.last_ticks)
        if sample > 0.0:
            if self.period_ticks <= 0.0:
                self.period_ticks = sample
            else:
                self.period_ticks += PERIOD_ALPHA * (sample - self.period_ticks)
            if consecutive and self._last_sample > 0.0:
                self._add_change(sample / self._last_sample - 1.0)
        self._last_sample = sample
        self.last_revolution = revolution
        self.last_ticks = t_sync
        self.revolutions += 1
        return status

    def _add_change(self, change: float) -> None:
        """One relative period change into the jitter's running mean square (clipped)."""
        if abs(change) > JITTER_MAX_CHANGE:
            return
        sq = change * change
        n = self.jitter_samples = self.jitter_samples + 1
        if n <= JITTER_MIN_SAMPLES:  # plain mean until the exponential one takes over
            self._change_var += (sq - self._change_var) / n
        else:
            sq = min(sq, JITTER_CLIP_SIGMA**2 * self._change_var)
            self._change_var += JITTER_ALPHA * (sq - self._change_var)
        if n >= JITTER_MIN_SAMPLES:
            self.change_rms = math.sqrt(self._change_var)
