"""Aligning processor clocks through the strobes they share.

Every processor timestamps the same physical strobe of a transmitter. For a
processor p and an object's reference processor q, pairs (t_p, t_q) of the
same revolution give the map t_q = t_p + offset + drift * (t_p - t0), fitted by
exponentially weighted least squares on the offset samples d = t_q - t_p
(weighted means and co-variances about the running mean, so 10^4 s of ticks
lose no precision).

Matching is by time, never by revolution counter (each processor counts its
own). Acquisition: a strobe of transmitter k on p and any strobe of k on q give
a residue d_k = t_q - t_p, equal to the offset modulo k's period P_k (measured on
q). With two or more transmitters the offset is the one value, within
ACQUIRE_WINDOW_S of the host-clock estimate, that is congruent to every recent
residue within microseconds. Distinct spin rates make it unique only where the
shared strobe pattern does not repeat within 2 * ACQUIRE_WINDOW_S (30 and 35 rev/s
repeat every 0.2 s, 40 and 50 every 0.1 s): otherwise the host clock decides within
just under half the joint repeat period, right only for a latency difference under
that (`latency_limit_s`). The host-clock estimate is, per
processor and transmitter, the minimum (host arrival - t_sync) over recent
strobes; its difference between p and q for the same transmitter is the offset
to within the difference of their network latencies (a revolution's sweeps go
out when it ends, so the lag holds that transmitter's period: mixed across
transmitters, the processors' fastest ones would differ by up to a period). With
a single shared transmitter the host clock alone picks the revolution. Each
period is the one the processor's revolution tracker measures (SWEEP's own
field), not a strobe interval (several periods where sweeps were lost). The
acquired offset (good to a few us) then only selects same-revolution pairs;
those alone enter the fit, behind a gate that tightens as it converges. A
transmitter whose pairs keep failing the gate means a wrong lock (or a clock
step): acquisition starts over.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable

from wmps_acq.assembler.model import ClockSyncState

#: Strobes kept per (processor, transmitter) for pairing (about 8 revolutions).
STROBE_HISTORY = 8
#: Floor of the exponential weight of a new pair (memory of ~200 pairs, a few seconds).
FIT_ALPHA = 0.005
#: Pairs before the fit is used to place sweeps.
PAIRS_TO_LOCK = 4
#: Gate (s) on the innovation while acquiring (pairs 2..PAIRS_TO_LOCK).
ACQUIRE_GATE_S = 5e-4
#: Gate (s) floor once locked; the gate is max(this, GATE_SIGMAS * residual).
LOCKED_GATE_S = 2e-5
GATE_SIGMAS = 10.0
#: Consecutive rejected pairs of one transmitter that restart acquisition.
REJECTS_TO_RESET = 16
#: Acquisition: the offset is searched within this distance (s) of the host-clock estimate.
ACQUIRE_WINDOW_S = 0.1
#: Acquisition: residues of different transmitters combined only when this close (s).
ACQUIRE_SPAN_S = 0.05
#: Acquisition: residue agreement (s) for the true offset, plus MAX_DRIFT per second apart.
ACQUIRE_TOL_S = 2e-6
MAX_DRIFT = 2e-4
#: Acquisition: most offset candidates weighed for one residue. A revolution of tens of ms
#: puts about ten in the window; a period field far shorter than any revolution (a
#: corrupt but CRC-valid sweep) would put millions there, and hold the event loop.
MAX_ACQUIRE_CANDIDATES = 1000
#: Acquisition with a single shared transmitter, or still ambiguous: offers before the
#: host clock decides.
SINGLE_TX_OFFERS = 32
#: Weight of a new innovation in the residual RMS.
RESIDUAL_ALPHA = 0.05
#: Host-latency minima older than this (host s) are replaced (tracks drift of the coarse map).
#: A lag no strobe has fed for as long is unknown (the processor is silent or unlocked:
#: host and processor clocks drift apart by up to 200 ppm, 0.1 s in 500 s), and so is a
#: strobe older than this as a partner (the same revolution's arrives within the latency
#: difference), and a seed or unlocked fit no pair has confirmed for as long.
COARSE_WINDOW_S = 2.0
#: Time spread (s^2 variance) below which the drift is not estimated.
MIN_SPREAD_VAR = 1e-6


class LinearClockFit:
    """Exponentially weighted least-squares line d(t) = mean_d + drift * (t - mean_t)."""

    __slots__ = ("cxd", "cxx", "md", "mx", "n")

    def __init__(self) -> None:
        self.n = 0
        self.mx = 0.0
        self.md = 0.0
        self.cxx = 0.0
        self.cxd = 0.0

    @property
    def drift(self) -> float:
        return self.cxd / self.cxx if self.cxx > MIN_SPREAD_VAR else 0.0

    def predict(self, t: float) -> float:
        """t on the other clock (s)."""
        return t + self.md + self.drift * (t - self.mx)

    def update(self, t: float, d: float) -> None:
        self.n += 1
        alpha = max(1.0 / self.n, FIT_ALPHA)
        dx = t - self.mx
        dd = d - self.md
        self.mx += alpha * dx
        self.md += alpha * dd
        self.cxx = (1.0 - alpha) * (self.cxx + alpha * dx * dx)
        self.cxd = (1.0 - alpha) * (self.cxd + alpha * dx * dd)


class ClockAligner:
    """Map of one processor's seconds onto a reference processor's seconds."""

    def __init__(self, processor: int, reference: int) -> None:
        self.processor = processor
        self.reference = reference
        self.fit = LinearClockFit()
        self.coarse_offset: float | None = None
        self.residual2 = 0.0
        self.rejected = 0
        self.resets = 0
        self._reject_runs: dict[int, int] = {}  # consecutive rejections per transmitter
        #: The fit is in doubt (a rejection streak, a clock that was unlocked): not used
        #: to place sweeps until a pair passes its gate.
        self._doubted = False
        #: While acquiring: per transmitter (t_proc, t_ref - t_proc, period on the reference).
        self._residues: dict[int, tuple[float, float, float]] = {}
        self._acquire_offers = 0
        self._seed: float | None = None  # offset found by acquisition, until pairs come
        #: Processor s of the seed or of the newest pair while not locked (for its expiry).
        self._pending_t = 0.0
        #: Acquisitions the host clock decided among candidates one joint repeat period of
        #: the shared transmitters apart (shorter than 0.2 s), and the latency difference
        #: the latest acquisition is right under: 0.1 s, or half that repeat period. With
        #: the lock, t_ref - t_proc - coarse_offset is the latency difference it implies.
        self.host_decided = 0
        self.latency_limit_s = ACQUIRE_WINDOW_S
        #: The fit as plain attributes for the hot path: t_ref = rate * t + intercept once usable.
        self.usable = False
        self.rate = 1.0  # d t_ref / d t_proc: scales durations (dt, period) to the reference
        self.intercept = 0.0

    def _refresh(self) -> None:
        fit = self.fit
        drift = fit.drift
        self.usable = fit.n >= PAIRS_TO_LOCK and not self._doubted
        self.rate = 1.0 + drift
        self.intercept = fit.md - drift * fit.mx

    def to_ref(self, t: float) -> float | None:
        """Processor seconds -> reference seconds (None while nothing is known)."""
        if self.fit.n:
            return self.fit.predict(t)
        if self._seed is not None:
            return t + self._seed
        if self.coarse_offset is None:
            return None
        return t + self.coarse_offset

    def offer(self, tx: int, t_proc: float, t_ref: float, period_ref: float) -> bool:
        """A strobe of `tx` on each clock, the nearest pair the current estimate finds.

        period_ref: tx's period on the reference clock (s). False when not accepted.
        """
        n = self.fit.n
        pending = n < PAIRS_TO_LOCK and (n > 0 or self._seed is not None)
        if pending and abs(t_proc - self._pending_t) > COARSE_WINDOW_S:
            # A seed (or first pairs) nothing has confirmed for that long: the other
            # processor went silent meanwhile, and drift has moved the offset since.
            self._start_over()
            n = 0
        if n == 0 and self._seed is None:
            return self._acquire(tx, t_proc, t_ref, period_ref)
        predicted = self.fit.predict(t_proc) if n else t_proc + (self._seed or 0.0)
        innovation = t_ref - predicted
        if abs(innovation) > 0.5 * period_ref:
            # Not this strobe's partner: it has not arrived yet, or is long gone; or the
            # clock stepped by more than the strobes kept (no partner is near any more),
            # which only the host clock shows.
            if self._contradicts_host_clock(predicted - t_proc):
                return self._reject(tx)
            return False
        if n < PAIRS_TO_LOCK:
            gate = ACQUIRE_GATE_S
        else:
            gate = max(LOCKED_GATE_S, GATE_SIGMAS * math.sqrt(self.residual2))
        if abs(innovation) > gate:
            return self._reject(tx)
        self._reject_runs[tx] = 0
        self._doubted = False
        self._pending_t = t_proc
        self.residual2 += RESIDUAL_ALPHA * (innovation * innovation - self.residual2)
        self.fit.update(t_proc, t_ref - t_proc)
        self._refresh()
        return True

    def _reject(self, tx: int) -> bool:
        """A pair the estimate refuses (False); a run of them from one transmitter means a
        wrong lock or a clock step: acquire again."""
        self.rejected += 1
        if not self._doubted:
            self.doubt()
        run = self._reject_runs[tx] = self._reject_runs.get(tx, 0) + 1
        if run >= REJECTS_TO_RESET:
            self.reset()
        return False

    def doubt(self) -> None:
        """Stop placing sweeps with the fit until a pair passes its gate: after a rejected
        pair, or when either clock was unlocked (it may have stepped meanwhile by less
        than the gate can tell from a partner's absence). A good fit is confirmed by the
        next pair, within a revolution; a wrong one keeps failing and is reset.

        One rejection, not a streak: the gate is 10 sigma (at least 20 us), so a pair
        beyond it is a real strobe the map disagrees with, a wild strobe at best (a
        revolution's sweeps lost), or a clock that moved: a step smaller than half a
        period still finds every partner, each failing the gate, and the sweeps placed
        with the old map until REJECTS_TO_RESET went into the wrong revolution for
        ~0.5 s; a second rejection would come a revolution later, when the sweeps of the
        first after the step (paired as they arrive) are already in the wrong cycle."""
        self._doubted = True
        self._refresh()

    def _contradicts_host_clock(self, offset: float) -> bool:
        """`offset` is further from the host-clock estimate than any latency difference
        acquisition allows."""
        coarse = self.coarse_offset
        return coarse is not None and abs(offset - coarse) > ACQUIRE_WINDOW_S

    def _acquire(self, tx: int, t_proc: float, t_ref: float, period: float) -> bool:
        """Find the offset from residues modulo each transmitter's period (module docstring)."""
        coarse = self.coarse_offset
        if coarse is None or period <= 0.0:
            return False
        residue = t_ref - t_proc  # = offset + k * period for an unknown integer k
        lo = math.ceil((coarse - ACQUIRE_WINDOW_S - residue) / period)
        hi = math.floor((coarse + ACQUIRE_WINDOW_S - residue) / period)
        if hi - lo >= MAX_ACQUIRE_CANDIDATES:
            return False  # no transmitter's period: neither weighed nor kept for others
        self._residues[tx] = (t_proc, residue, period)
        self._acquire_offers += 1
        others = [
            (t, d, p)
            for other, (t, d, p) in self._residues.items()
            if other != tx and abs(t - t_proc) <= ACQUIRE_SPAN_S
        ]
        tols = [ACQUIRE_TOL_S + MAX_DRIFT * abs(t - t_proc) for t, _, _ in others]
        # The shortest shift after which every residue repeats (within tolerance): the
        # joint repeat period of the transmitters shared (one period with one, 0.1 s for
        # 40 and 50 rev/s, 0.2 s for 30 and 35). Candidates that far apart fit every residue
        # alike: only the host clock tells them apart, and it is off by the latency
        # difference, so the window is just under half of it (at most one candidate).
        repeat = next(
            (
                m * period
                for m in range(1, math.floor(2.0 * ACQUIRE_WINDOW_S / period) + 1)
                if all(
                    _lattice_distance(m * period, 0.0, p) <= 2.0 * tol
                    for (_, _, p), tol in zip(others, tols, strict=True)
                )
            ),
            math.inf,
        )
        window = ACQUIRE_WINDOW_S
        if repeat < 2.0 * ACQUIRE_WINDOW_S:
            if self._acquire_offers < SINGLE_TX_OFFERS:
                return False  # wait: another shared transmitter may yet tell them apart
            window = 0.5 * repeat - ACQUIRE_TOL_S
        found = [
            offset
            for offset in (residue + m * period for m in range(lo, hi + 1))
            if abs(offset - coarse) <= window
            and all(
                _lattice_distance(offset, d, p) <= tol
                for (_, d, p), tol in zip(others, tols, strict=True)
            )
        ]
        if len(found) != 1:
            return False  # none yet (a strobe from before a restart) or a tie: wait
        if repeat < 2.0 * ACQUIRE_WINDOW_S:
            self.host_decided += 1
        self.latency_limit_s = min(ACQUIRE_WINDOW_S, 0.5 * repeat)
        # The seed is good to a few us (periods measured on different clocks): it only
        # selects same-revolution pairs, which alone enter the fit.
        self._seed = found[0]
        self._pending_t = t_proc
        self._residues.clear()
        self._acquire_offers = 0
        return False

    def reset(self) -> None:
        """Forget the fit and acquire again (rejection run, processor restart)."""
        self._start_over()
        self.resets += 1

    def _start_over(self) -> None:
        self.fit = LinearClockFit()
        self.residual2 = 0.0
        self._reject_runs.clear()
        self._doubted = False
        self._residues.clear()
        self._acquire_offers = 0
        self._seed = None
        self._refresh()

    def state(self) -> ClockSyncState:
        """The alignment as health reports it, with the latency difference the lock can
        resolve and how many locks the host clock decided: a lock a repeat period off
        fits every residue, so only these tell an operator it may be wrong."""
        fit = self.fit
        return ClockSyncState(
            processor=self.processor,
            reference_processor=self.reference,
            usable=self.usable,
            offset_s=fit.md,
            at_s=fit.mx,
            drift_ppm=fit.drift * 1e6,
            residual_s=math.sqrt(self.residual2),
            matched_pairs=fit.n,
            rejected_pairs=self.rejected,
            resets=self.resets,
            latency_limit_s=self.latency_limit_s,
            host_decided=self.host_decided,
        )


class _CoarseClock:
    """Minimum of (host arrival - processor time) over a recent host-time window."""

    __slots__ = ("fed", "host", "value")

    def __init__(self) -> None:
        self.value = math.inf
        self.host = -math.inf
        self.fed = -math.inf  # host time of the newest strobe that fed it

    def update(self, lag: float, host: float) -> None:
        self.fed = host
        if lag <= self.value or host - self.host > COARSE_WINDOW_S:
            self.value = lag
            self.host = host

    def at(self, host: float) -> float | None:
        """The lag at host time `host`, or None when no strobe has fed it within
        COARSE_WINDOW_S: a processor silent (or unlocked, its sweeps dropped) for long
        leaves a minimum that host and processor drift move away from, 0.1 s in ~2000 s
        at 50 ppm, and that stale value used to reject every pair of a correct fit."""
        return self.value if host - self.fed <= COARSE_WINDOW_S else None


class _TxStrobes:
    """What one processor saw of one transmitter: its recent strobes (processor s), its
    period as the processor's revolution tracker measures it (s, 0 while unknown: not
    the strobe intervals, which are several periods where revolutions were not
    reported) and the host-clock lag of its strobes."""

    __slots__ = ("hosts", "lag", "period", "times")

    def __init__(self) -> None:
        self.times: deque[float] = deque(maxlen=STROBE_HISTORY)
        self.hosts: deque[float] = deque(maxlen=STROBE_HISTORY)  # their host arrival (s)
        self.period = 0.0
        self.lag = _CoarseClock()

    def recent(self, host: float) -> list[float]:
        """The strobes that arrived within COARSE_WINDOW_S of host time `host`: an older one
        is never the same revolution as a strobe arriving now (that arrives within the
        latency difference), and after an outage its residue is no offset at all (the
        periods of the revolutions in between were never measured)."""
        window = COARSE_WINDOW_S
        return [t for t, h in zip(self.times, self.hosts, strict=True) if host - h <= window]

    def continues(self, t: float, period: float) -> bool:
        """`t` follows the newest strobe by at most the strobes kept (or nothing tells):
        only such strobes move the host-clock lag, which a lone wild t_sync far ahead
        would otherwise hold at a wrong minimum for `COARSE_WINDOW_S`."""
        if not self.times or period <= 0.0:
            return True
        return 0.0 < t - self.times[-1] <= STROBE_HISTORY * period


class ClockSync:
    """Every processor pair that an object spans, fed with each processor's new strobes."""

    def __init__(self, pairs: Iterable[tuple[int, int]]) -> None:
        self.aligners: dict[tuple[int, int], ClockAligner] = {}
        self._as_processor: dict[int, list[ClockAligner]] = {}
        self._as_reference: dict[int, list[ClockAligner]] = {}
        for p, q in pairs:
            if p == q or (p, q) in self.aligners:
                continue
            al = ClockAligner(p, q)
            self.aligners[(p, q)] = al
            self._as_processor.setdefault(p, []).append(al)
            self._as_reference.setdefault(q, []).append(al)
        self._processors = {p for pq in self.aligners for p in pq}
        self._seen: dict[tuple[int, int], _TxStrobes] = {}  # key: (processor, transmitter)

    def involves(self, processor: int) -> bool:
        return processor in self._processors

    def on_strobe(self, processor: int, tx: int, t: float, period_s: float, host: float) -> None:
        """The first sweep of a new revolution of `tx` on `processor` (t: processor s;
        period_s: the transmitter's measured period on that processor, 0 if unknown)."""
        seen = self._seen.get((processor, tx))
        if seen is None:
            seen = self._seen[(processor, tx)] = _TxStrobes()
        if seen.continues(t, period_s):
            seen.lag.update(host - t, host)
        seen.period = period_s
        if period_s > 0.0:
            self._pair(processor, tx, t, period_s, host)
        seen.times.append(t)
        seen.hosts.append(host)

    def restarted(self, processor: int) -> None:
        """`processor`'s ticks started over: its strobes, host-clock lags and fits are void."""
        for key in [k for k in self._seen if k[0] == processor]:
            del self._seen[key]
        for al in self._aligners_of(processor):
            al.reset()

    def relocked(self, processor: int) -> None:
        """`processor`'s clock is locked again after a HEARTBEAT said unlocked: the fits it
        takes part in are doubted until a pair confirms them (`ClockAligner.doubt`)."""
        for al in self._aligners_of(processor):
            al.doubt()

    def _aligners_of(self, processor: int) -> tuple[ClockAligner, ...]:
        """The alignments `processor` takes part in, as the aligned one or the reference."""
        return (*self._as_processor.get(processor, ()), *self._as_reference.get(processor, ()))

    def _pair(self, processor: int, tx: int, t: float, period: float, host: float) -> None:
        """Offer `t` with its nearest recent counterpart on each processor it is aligned with."""
        for al in self._as_processor.get(processor, ()):
            ref = self._seen.get((al.reference, tx))
            self._refresh_coarse(al, tx, host)
            predicted = al.to_ref(t)
            if ref is not None and predicted is not None and (times := ref.recent(host)):
                best = min(times, key=lambda c: abs(c - predicted))
                al.offer(tx, t, best, ref.period or period)
        for al in self._as_reference.get(processor, ()):
            other = self._seen.get((al.processor, tx))
            self._refresh_coarse(al, tx, host)
            if other is not None:
                mapped = [
                    (abs(m - t), c) for c in other.recent(host) if (m := al.to_ref(c)) is not None
                ]
                if mapped:
                    al.offer(tx, min(mapped)[1], t, period)

    def _refresh_coarse(self, al: ClockAligner, tx: int, host: float) -> None:
        """The host-clock estimate of `al`'s offset from `tx`'s lags on both processors (the
        same transmitter: the period its sweeps wait for cancels); None (no contradiction
        test, no acquisition) while either lag is stale."""
        p = self._seen.get((al.processor, tx))
        q = self._seen.get((al.reference, tx))
        lag_p = p.lag.at(host) if p is not None else None
        lag_q = q.lag.at(host) if q is not None else None
        al.coarse_offset = lag_p - lag_q if lag_p is not None and lag_q is not None else None


def _lattice_distance(x: float, residue: float, period: float) -> float:
    """Distance (s) from x to the nearest residue + k * period."""
    r = (x - residue) % period
    return min(r, period - r)
