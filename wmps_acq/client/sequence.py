"""Duplicate and gap detection by ``(run_id, seq)``: pure logic, no I/O.

Why a subscriber needs it: the service publishes at least once (QoS 1 with its
own outbox, see ``wmps_acq.publish.mqtt``), so after a broker or network outage
some poses arrive twice; and a subscriber that was away without a persistent
session, or a full queue anywhere, loses some. ``seq`` counts +1 per pose of
one object (or per position of one point) since the service started, and
``run_id`` names that start, so together they say exactly which messages are
repeats and which are missing.

Rules, per stream (one object's poses or one point's positions):

- the first message seen of a run sets the baseline: a subscriber that joins a
  running service starts wherever the service is, which is not a gap;
- a ``run_id`` never seen on the stream is a new service start: a new sequence
  begins (reported as `NewRun`), never a gap. The last `MAX_RUNS_PER_STREAM`
  runs are remembered, each with its own last seq and missing numbers, so a
  message of an earlier run still in flight (a reordering path, a previous
  process publishing its last poses) is checked against its own run: a repeat
  is a duplicate, a gap in it is a gap of that run, and it never moves the
  current run's baseline;
- ``seq`` = last + 1 is the normal case; ``seq`` > last + 1 is a `Gap` (the
  skipped numbers are remembered, a bounded number of ranges);
- ``seq`` <= last is a duplicate, unless it is one of the remembered missing
  numbers: then it is a late arrival (delivered, and no longer missing).
  MQTT keeps the order of one publisher's messages on one topic, so late
  arrivals only appear with brokers or paths that reorder (clusters, bridges).
"""

from __future__ import annotations

from bisect import bisect_right
from dataclasses import dataclass, field
from enum import Enum
from typing import Literal

#: Topic kinds that carry (run_id, seq).
StreamKind = Literal["pose", "point"]

#: Missing-number ranges remembered per stream for late arrivals; older ones are
#: forgotten (a late arrival from them then counts as a duplicate).
MAX_MISSING_RANGES = 64

#: Runs remembered per stream (the current one and the latest earlier ones); a
#: message of a run forgotten since counts as a new run.
MAX_RUNS_PER_STREAM = 4


class Verdict(Enum):
    """What to do with one received message."""

    FIRST = "first"  # first message of a run seen: deliver (see NewRun)
    NEXT = "next"  # seq = last + 1 (without gap tracking: any higher seq): deliver
    GAP = "gap"  # seq > last + 1: deliver, some messages are missing (see Gap)
    LATE = "late"  # a previously missing seq: deliver
    DUPLICATE = "duplicate"  # seen before: drop


@dataclass(frozen=True, slots=True)
class Gap:
    """Messages ``expected_seq .. got_seq - 1`` of one stream never arrived (yet)."""

    kind: StreamKind
    name: str
    run_id: str
    expected_seq: int
    got_seq: int

    @property
    def missing(self) -> int:
        """How many messages are missing."""
        return self.got_seq - self.expected_seq


@dataclass(frozen=True, slots=True)
class NewRun:
    """The first message of a service run seen on one stream.

    ``previous_run_id`` is None when this is the first run seen at all. A
    ``first_seq`` above 0 after a run change means the start of the new run
    was not received (for example because the subscriber has no persistent
    session); it is not reported as a gap, since a subscriber that connects to
    a running service sees the same.
    """

    kind: StreamKind
    name: str
    run_id: str
    first_seq: int
    previous_run_id: str | None


@dataclass(slots=True)
class _Run:
    """One run of one stream: the highest seq seen and what is still missing."""

    last_seq: int
    #: Half-open [lo, hi) ranges of missing seqs, disjoint and ascending (each
    #: new gap lies above every earlier one), so also oldest first.
    missing: list[tuple[int, int]] = field(default_factory=list)

    def add_missing(self, lo: int, hi: int) -> None:
        """Remember [lo, hi) as missing, forgetting the oldest ranges beyond the bound."""
        self.missing.append((lo, hi))
        del self.missing[:-MAX_MISSING_RANGES]

    def take_missing(self, seq: int) -> bool:
        """Remove `seq` from the missing ranges; True if it was missing."""
        i = bisect_right(self.missing, seq, key=lambda r: r[0]) - 1
        if i < 0:
            return False
        lo, hi = self.missing[i]
        if seq >= hi:
            return False
        self.missing[i : i + 1] = [(a, b) for a, b in ((lo, seq), (seq + 1, hi)) if a < b]
        # A split adds a range: the bound holds here too (late arrivals out of
        # order inside one big gap would otherwise grow the list without end).
        del self.missing[:-MAX_MISSING_RANGES]
        return True


@dataclass(slots=True)
class _Stream:
    #: The latest new run seen: the one `last_seq` and `missing` report.
    current: str
    #: Remembered runs by run_id, least recently seen first (at most MAX_RUNS_PER_STREAM).
    runs: dict[str, _Run]


@dataclass(frozen=True, slots=True)
class Observation:
    """The verdict on one message and the event it raises, if any."""

    verdict: Verdict
    event: Gap | NewRun | None = None

    @property
    def deliver(self) -> bool:
        """False only for duplicates."""
        return self.verdict is not Verdict.DUPLICATE


class SequenceTracker:
    """Per-stream state, keyed by (kind, name): the latest runs, each with its last
    seq and missing ranges (memory bounded by `MAX_RUNS_PER_STREAM` and
    `MAX_MISSING_RANGES` per stream).

    ``track_gaps=False`` keeps duplicate detection but never reports gaps: the
    right setting for a member of a shared subscription on a broker that
    distributes messages one by one (mosquitto does), where each member sees
    only a share of every stream by design. The skipped numbers are still
    remembered, silently: one that reaches this member later (a message the
    broker redelivers to it after another member left without acknowledging
    it) was never seen here, so it is a late arrival, not a duplicate.
    """

    def __init__(self, *, track_gaps: bool = True) -> None:
        self.track_gaps = track_gaps
        self._streams: dict[tuple[StreamKind, str], _Stream] = {}

    def observe(self, kind: StreamKind, name: str, run_id: str, seq: int) -> Observation:
        """Classify one received message and update its run's state."""
        key = (kind, name)
        stream = self._streams.get(key)
        if stream is None:
            self._streams[key] = _Stream(run_id, {run_id: _Run(seq)})
            return Observation(Verdict.FIRST, NewRun(kind, name, run_id, seq, None))
        run = stream.runs.pop(run_id, None)
        if run is None:
            previous = stream.current
            stream.current = run_id
            stream.runs[run_id] = _Run(seq)
            while len(stream.runs) > MAX_RUNS_PER_STREAM:
                del stream.runs[next(iter(stream.runs))]  # the least recently seen
            return Observation(Verdict.FIRST, NewRun(kind, name, run_id, seq, previous))
        stream.runs[run_id] = run  # now the most recently seen
        if seq == run.last_seq + 1:
            run.last_seq = seq
            return Observation(Verdict.NEXT)
        if seq > run.last_seq:
            expected = run.last_seq + 1
            run.last_seq = seq
            run.add_missing(expected, seq)
            if not self.track_gaps:
                return Observation(Verdict.NEXT)
            return Observation(Verdict.GAP, Gap(kind, name, run_id, expected, seq))
        if run.take_missing(seq):
            return Observation(Verdict.LATE)
        return Observation(Verdict.DUPLICATE)

    def resume(self, kind: StreamKind, name: str, run_id: str, last_seq: int) -> None:
        """Start a stream where an earlier process left it: its run and last used seq.

        Why: a restarted consumer knows nothing of the seqs before, so its first
        message is a baseline and whatever its predecessor lost goes unreported, in
        particular the messages that were still in the predecessor's queue when it
        died (the MQTT library acknowledged them on arrival, so the broker does not
        send them again). Resumed from the (run_id, seq) that process used last, they
        are a `Gap`, a message it had used is a duplicate, and a service restart
        meanwhile is a `NewRun` naming `run_id` as the previous run.
        """
        key = (kind, name)
        if key in self._streams:
            msg = f"{kind} stream {name!r} is already tracked: resume it before any message"
            raise ValueError(msg)
        if last_seq < 0:
            msg = f"last_seq must be >= 0, got {last_seq}"
            raise ValueError(msg)
        self._streams[key] = _Stream(run_id, {run_id: _Run(last_seq)})

    def _current(self, kind: StreamKind, name: str) -> tuple[str, _Run] | None:
        stream = self._streams.get((kind, name))
        return None if stream is None else (stream.current, stream.runs[stream.current])

    def last_seq(self, kind: StreamKind, name: str) -> tuple[str, int] | None:
        """(current run_id, its highest seq) of a stream, or None if nothing was seen."""
        current = self._current(kind, name)
        return None if current is None else (current[0], current[1].last_seq)

    def missing(self, kind: StreamKind, name: str) -> int:
        """How many remembered seqs of a stream's current run are still missing."""
        current = self._current(kind, name)
        return 0 if current is None else sum(hi - lo for lo, hi in current[1].missing)
