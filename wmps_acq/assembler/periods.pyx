# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True, initializedcheck=False
"""Per-(processor, transmitter) revolution tracking: which sweep starts a new revolution,
and the transmitter's rotation period measured from the data.

A processor reports one SWEEP per receiver channel for the same strobe, so the
first sweep of a revolution (a new revolution counter and a later t_sync) is the
one that feeds period tracking and clock alignment; the rest are O(1) no-ops.

Compiled (a `cdef class`, `periods.pxd`): the frame assembler's compiled hot path
reads and updates the tracker of every sweep's (processor, transmitter) without a
Python call. Ticks are unsigned 64-bit as on the wire (spec 3); "no strobe yet" is a
flag, not the -1 it was, and the restart test compares the tick difference with the
period bound exactly, as Python's int/float comparison does.
"""

from libc.math cimport floor, sqrt

#: The revolution counter is 32-bit and wraps (spec 3, SWEEP).
cdef long long REVOLUTION_MASK = 0xFFFF_FFFF
#: Weight of a new period sample in the exponential mean (about a 20-revolution memory).
cdef double PERIOD_ALPHA = 0.05
#: A strobe this many periods before the newest one means the processor restarted.
cdef double RESTART_PERIODS = 8.0
#: Weight of a new squared period change in the jitter's exponential mean (about a
#: 200-revolution memory: 4 s at 50 rev/s), and the samples before it is reported in
#: health (a plain mean until then; from 30 changes its RMS is known to ~13 %).
cdef double JITTER_ALPHA = 0.005
cdef long long _JITTER_MIN_SAMPLES = 30
#: Degrees of freedom per period change in the mean square: for white period jitter two
#: consecutive changes share a period (correlation -1/2, their squares 1/4), so n changes
#: weigh like 2n/3 independent ones (a chi-square with 2n/3 dof, Satterthwaite).
cdef double JITTER_DOF_PER_SAMPLE = 2.0 / 3.0
#: The planes weigh with the jitter's posterior mean only from this many dof on (the
#: mean exists above 2, its variance above 4); before it, with the most that counts as
#: jitter (`JITTER_MAX_CHANGE`): 7 changes, 8 revolutions of the transmitter.
cdef double JITTER_MIN_DOF = 4.0
#: Period changes beyond this many of the current sigma count as that many (a strobe seen
#: late, a glitch; squared): the estimate follows the spin's jitter, not single faults.
cdef double JITTER_CLIP_SIGMA_SQ = 5.0 * 5.0
#: A relative change beyond this is no spin jitter but a missed or spurious strobe (a
#: doubled or split period): left out. Also what `change_rms` is while too few changes
#: were seen (the most the spin may jitter by this very rule: nothing smaller is known).
cdef double JITTER_MAX_CHANGE = 1e-3
#: A period sample (SWEEP's field, or a strobe interval) further than this from the
#: measured period is no spin at all (a missed strobe's doubled period, a wild field):
#: it does not move the mean, and `plausible` refuses the sweep carrying it. So many
#: such samples in a row are the transmitter's new speed: the mean starts over there.
cdef double PERIOD_TOLERANCE = 1e-2
cdef int PERIOD_RESEED_AFTER = 3
#: `RevolutionTracker.observe` results.
OLD, NEW, RESTARTED, DOUBTED = REV_OLD, REV_NEW, REV_RESTARTED, REV_DOUBTED
#: For Python callers (tests: when a jitter is reported, and what the planes take before).
JITTER_MIN_SAMPLES = _JITTER_MIN_SAMPLES
UNMEASURED_CHANGE_RMS = JITTER_MAX_CHANGE
#: 2**64 as a double: a bound at or above it exceeds every tick difference.
cdef double TWO_64 = 18446744073709551616.0


cdef inline bint _within(unsigned long long ticks, double bound) noexcept:
    """ticks <= bound, exactly (bound > 0)."""
    if bound >= TWO_64:
        return True
    return ticks <= <unsigned long long> floor(bound)


cdef class RevolutionTracker:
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

    `change_rms`, what the planes weigh with (``period_jitter_ppm = "auto"``), is
    never an understatement of a young estimate: the mean square ``s^2`` of n changes
    is ``sigma^2 chi2_nu / nu`` with ``nu`` its degrees of freedom, and the variance
    a crossing's error has, not knowing ``sigma``, is the posterior mean
    ``s^2 nu / (nu - 2)`` (Jeffreys prior): 1.75 x at 7 changes, 1.11 x at 30, 1.008 x
    in the steady state of the exponential mean (``nu`` from its weights, ~270), so
    the poses of the first revolutions are as consistent as the later ones (a little
    conservative over the first dozen changes: a revolution's own error shares a
    period with the newest change in the mean). Before
    `JITTER_MIN_DOF` (the first 8 revolutions) that mean has no stable value and the
    change is taken as `JITTER_MAX_CHANGE`, the most that counts as jitter at all:
    those revolutions' crossings still constrain a pose, but not its scale.
    A processor restart (`forget`) or a speed change keeps the estimate: the jitter
    is the transmitter's, relative to its period.
    """

    def __init__(self) -> None:
        self.last_revolution = -1
        self._last_ticks = 0
        self._has_ticks = False
        self.period_ticks = 0.0
        self.revolutions = 0
        self.sweeps = 0  # every sweep of this pair from a configured receiver
        self._last_sample = 0.0  # the previous revolution's period, 0 when not known
        # The newest strobe's predecessor (what `observe` returns to when the newest was a
        # lone strobe far ahead), and a strobe far back held until the next one confirms
        # it (a restart) or not (a lone bad strobe).
        self._prev_revolution = -1
        self._prev_ticks = 0
        self._has_prev = False
        self._prev_period = 0.0
        self._prev_sample = 0.0
        self._doubted_revolution = -1
        self._doubted_ticks = 0
        self._has_doubted = False
        self._implausible_run = 0
        self._change_var = 0.0  # mean square of the relative period change
        self._weight_sq = 1.0  # sum of its samples' squared weights (1 / effective n)
        self.jitter_samples = 0
        #: RMS relative period change from one revolution to the next that a crossing's
        #: error is weighed with: the posterior mean of the young estimate, the ceiling
        #: before a few changes (class doc; read for every sweep: kept ready).
        self.change_rms = JITTER_MAX_CHANGE

    @property
    def last_ticks(self) -> int:
        """The newest strobe (ticks), -1 before the first."""
        return self._last_ticks if self._has_ticks else -1

    @property
    def jitter_ppm(self) -> float | None:
        """Measured revolution-to-revolution period jitter (1-sigma, ppm), None before
        `JITTER_MIN_SAMPLES` consecutive revolutions."""
        if self.jitter_samples < _JITTER_MIN_SAMPLES:
            return None
        return 1e6 * sqrt(self._change_var / 2.0)  # the estimate, not change_rms's bound

    cpdef void forget(self):
        """Drop the timing learnt so far (the processor restarted); counts and the jitter
        estimate (a property of the transmitter) stay."""
        self.last_revolution = -1
        self._last_ticks = 0
        self._has_ticks = False
        self.period_ticks = 0.0
        self._last_sample = 0.0
        self._has_prev = False
        self._has_doubted = False
        self._implausible_run = 0

    cpdef int observe(self, long long revolution, unsigned long long t_sync, double period) except -1:
        """Account one sweep: OLD, NEW (first of a newer revolution), RESTARTED or DOUBTED.

        Ticks that jump far back (`RESTART_PERIODS`) are a restart only once the next
        strobe goes on from them; until then the strobe is DOUBTED (its sweeps are not
        used). One CRC-valid sweep with a wild t_sync would otherwise restart the
        processor's timing, clock fits and cycle grids, and lose good cycles after it:
        a lone strobe far back is doubted and forgotten, and one far ahead, taken as the
        newest, is given up when the next strobe goes on from the one before it.
        """
        cdef int status = REV_NEW
        cdef double sample
        cdef bint consecutive
        if revolution == self.last_revolution or (self._has_ticks and t_sync <= self._last_ticks):
            if not self._far_back(t_sync):
                return REV_OLD
            if self._has_prev and self._continues(self._prev_ticks, t_sync, self._prev_period):
                # the newest strobe was a lone one far ahead: back to the one before it
                self.last_revolution = self._prev_revolution
                self._last_ticks = self._prev_ticks
                self.period_ticks = self._prev_period
                self._last_sample = self._prev_sample
                self._has_prev = False
            elif (
                self._has_doubted
                and revolution != self._doubted_revolution
                and self._continues(self._doubted_ticks, t_sync, self.period_ticks)
            ):
                # ticks jumped back and go on from there: the processor restarted
                status = REV_RESTARTED
                self.forget()
            else:
                self._doubted_revolution = revolution
                self._doubted_ticks = t_sync
                self._has_doubted = True
                return REV_DOUBTED
        self._has_doubted = False
        if self._has_ticks:
            self._prev_revolution = self.last_revolution
            self._prev_ticks = self._last_ticks
            self._prev_period = self.period_ticks
            self._prev_sample = self._last_sample
            self._has_prev = True
        sample = period
        consecutive = (
            self._has_ticks and ((revolution - self.last_revolution) & REVOLUTION_MASK) == 1
        )
        if sample <= 0.0 and consecutive:
            sample = <double> (t_sync - self._last_ticks)  # t_sync is later here
        if sample > 0.0:
            if self.period_ticks <= 0.0:
                self.period_ticks = sample
            elif self.plausible(sample):
                self._implausible_run = 0
                self.period_ticks += PERIOD_ALPHA * (sample - self.period_ticks)
            else:
                self._implausible_run += 1
                if self._implausible_run >= PERIOD_RESEED_AFTER:
                    self._implausible_run = 0
                    self.period_ticks = sample
            if consecutive and self._last_sample > 0.0:
                self._add_change(sample / self._last_sample - 1.0)
        self._last_sample = sample
        self.last_revolution = revolution
        self._last_ticks = t_sync
        self._has_ticks = True
        self.revolutions += 1
        return status

    cpdef bint plausible(self, double period) noexcept:
        """``period`` (ticks) is within `PERIOD_TOLERANCE` of the measured period (or none
        is measured yet)."""
        return self.period_ticks <= 0.0 or abs(period / self.period_ticks - 1.0) <= PERIOD_TOLERANCE

    cdef bint _far_back(self, unsigned long long t_sync) noexcept:
        """``t_sync`` is more than `RESTART_PERIODS` periods before the newest strobe (a
        later strobe of the newest revolution, or an earlier one within that, is not)."""
        return (
            self.period_ticks > 0.0
            and self._has_ticks
            and t_sync <= self._last_ticks
            and not _within(self._last_ticks - t_sync, RESTART_PERIODS * self.period_ticks)
        )

    cdef bint _continues(
        self, unsigned long long ticks, unsigned long long t_sync, double period
    ) noexcept:
        """``t_sync`` follows the strobe at ``ticks`` within `RESTART_PERIODS` periods."""
        return period > 0.0 and t_sync > ticks and _within(t_sync - ticks, RESTART_PERIODS * period)

    cdef void _add_change(self, double change):
        """One relative period change into the jitter's running mean square (clipped), and
        `change_rms` from it: O(1), the hot path reads it for every sweep."""
        cdef double sq, bound, dof
        cdef long long n
        if abs(change) > JITTER_MAX_CHANGE:
            return
        sq = change * change
        n = self.jitter_samples = self.jitter_samples + 1
        if n <= _JITTER_MIN_SAMPLES:  # plain mean until the exponential one takes over
            self._change_var += (sq - self._change_var) / n
            self._weight_sq = 1.0 / n
        else:
            bound = JITTER_CLIP_SIGMA_SQ * self._change_var
            if bound < sq:
                sq = bound
            self._change_var += JITTER_ALPHA * (sq - self._change_var)
            self._weight_sq = (
                (1.0 - JITTER_ALPHA) * (1.0 - JITTER_ALPHA) * self._weight_sq
                + JITTER_ALPHA * JITTER_ALPHA
            )
        dof = JITTER_DOF_PER_SAMPLE / self._weight_sq
        if dof > JITTER_MIN_DOF:
            self.change_rms = sqrt(self._change_var * dof / (dof - 2.0))
