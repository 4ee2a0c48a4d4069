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
- a different ``run_id`` is a new service start: a new sequence begins
  (reported as `NewRun`), never a gap;
- ``seq`` = last + 1 is the normal case; ``seq`` > last + 1 is a `Gap` (the
  skipped numbers are remembered, a bounded number of ranges);
- ``seq`` <= last is a duplicate, unless it is one of the remembered missing
  numbers: then it is a late arrival (delivered, and no longer missing).
  MQTT keeps the order of one publisher's messages on one topic, so late
  arrivals only appear with brokers or paths that reorder (clusters, bridges).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import Literal

#: Topic kinds that carry (run_id, seq).
StreamKind = Literal["pose", "point"]

#: Missing-number ranges remembered per stream for late arrivals; older ones are
#: forgotten (a late arrival from them then counts as a duplicate).
MAX_MISSING_RANGES = 64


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
class _Stream:
    run_id: str
    last_seq: int
    #: Half-open [lo, hi) ranges of missing seqs, oldest first.
    missing: list[tuple[int, int]] = field(default_factory=list)

    def take_missing(self, seq: int) -> bool:
        """Remove `seq` from the missing ranges; True if it was missing."""
        for i, (lo, hi) in enumerate(self.missing):
            if lo <= seq < hi:
                pieces = [(a, b) for a, b in ((lo, seq), (seq + 1, hi)) if a < b]
                self.missing[i : i + 1] = pieces
                return True
        return False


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
    """Per-stream state of (run_id, last seq, missing ranges), keyed by (kind, name).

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
        """Classify one received message and update the stream's state."""
        key = (kind, name)
        stream = self._streams.get(key)
        if stream is None or stream.run_id != run_id:
            previous = None if stream is None else stream.run_id
            self._streams[key] = _Stream(run_id, seq)
            return Observation(Verdict.FIRST, NewRun(kind, name, run_id, seq, previous))
        if seq == stream.last_seq + 1:
            stream.last_seq = seq
            return Observation(Verdict.NEXT)
        if seq > stream.last_seq:
            expected = stream.last_seq + 1
            stream.last_seq = seq
            stream.missing.append((expected, seq))
            del stream.missing[:-MAX_MISSING_RANGES]
            if not self.track_gaps:
                return Observation(Verdict.NEXT)
            return Observation(Verdict.GAP, Gap(kind, name, run_id, expected, seq))
        if stream.take_missing(seq):
            return Observation(Verdict.LATE)
        return Observation(Verdict.DUPLICATE)

    def last_seq(self, kind: StreamKind, name: str) -> tuple[str, int] | None:
        """(run_id, highest seq) seen on a stream, or None if nothing was seen."""
        stream = self._streams.get((kind, name))
        return None if stream is None else (stream.run_id, stream.last_seq)

    def missing(self, kind: StreamKind, name: str) -> int:
        """How many remembered seqs of a stream's current run are still missing."""
        stream = self._streams.get((kind, name))
        return 0 if stream is None else sum(hi - lo for lo, hi in stream.missing)
