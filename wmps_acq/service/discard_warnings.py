"""Warnings of input the service throws away wholesale, read off the health counters.

A mistyped id in the configuration (a processor id 2 for a processor that sends 1,
transmitter ids 11 and 12 for 1 and 2) or a wrong ``allow_sources`` makes the service
discard every sweep it receives: it runs, publishes health, and publishes no pose. The
counters said so (``assembler.unknown_receivers``, ``unknown_transmitters``, an input's
``foreign_datagrams``, a processor's ``hello_tick_hz_mismatch``), but nested in the
health report, while the journal held only the start and stop lines. These checks log
one warning per kind and id when its counter first rises, naming the id and the key of
the configuration that probably holds the slip, and one per object or point whose poses
stay away while its processors' sweeps arrive.

Bounded: a flood of distinct ids (a foreign sender, a corrupted stream) names the first
`NAMED_PER_KIND` of each kind and then says, once, that the rest are only counted, so
that the log never grows with what arrives.
"""

from __future__ import annotations

import logging
from collections.abc import Hashable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

from drivers.base import Transport
from wmps_acq.assembler import AssemblerStats
from wmps_acq.config import ServiceConfig, UdpInputConfig
from wmps_acq.engine.pose_engine import EngineStats
from wmps_acq.protocol.codes import MessageType

#: Ids of one kind named in the log over a run; beyond, one line says the rest are
#: counted in health only.
NAMED_PER_KIND = 8
#: An object or point without a pose for this long while sweeps of its processors
#: arrive is warned of: longer than any start-up (a track's first cycles, a clock fit)
#: and any short occlusion, short enough that an operator still looks at the start.
NO_POSE_WARN_S = 10.0

K = TypeVar("K", bound=Hashable)


class NamedOnce(Generic[K]):
    """The keys not named before, at most ``limit`` over the run; `new` also says how
    many fresh keys were left unnamed (the log is bounded, the counters are not)."""

    def __init__(self, limit: int = NAMED_PER_KIND) -> None:
        self._said: set[K] = set()
        self._limit = limit
        self.capped = False

    def new(self, keys: Iterable[K]) -> tuple[list[K], int]:
        """(the fresh keys to name, in order, from now on named; how many more were
        fresh than the limit left room for)."""
        fresh = [k for k in dict.fromkeys(keys) if k not in self._said]
        named = fresh[: max(self._limit - len(self._said), 0)]
        self._said.update(named)
        return named, len(fresh) - len(named)

    def rest(self, unnamed: int, message: str) -> list[str]:
        """``[message]`` (that the keys beyond the limit are only counted) the first time
        ``unnamed`` keys were left out, else nothing: it is said once."""
        if unnamed <= 0 or self.capped:
            return []
        self.capped = True
        return [message]


@dataclass
class _Silence:
    """One object's or point's poses and its processors' sweeps at the last check, and
    since when sweeps arrive without a pose (None: poses come, or no sweeps do).

    ``warned_since``: the ``since`` of the last stretch warned of (None: none since the
    last pose). A pause of its processors' sweeps ends a stretch, not the silence: when
    they come back still without poses, that is a new stretch and warned of again, and
    the first pose after either is reported as the end of the silence warned of, which
    began at the first stretch's start (``silent_from``)."""

    poses: int = 0
    sweeps: int = 0
    insufficient: int = 0
    since: float | None = None
    warned_since: float | None = None
    silent_from: float | None = None


def processor_sweeps(transports: Sequence[Transport]) -> dict[int, int]:
    """SWEEP frames received per processor id, all inputs together."""
    out: dict[int, int] = {}
    for transport in transports:
        for pid, proc in transport.accounting.processors.items():
            out[pid] = out.get(pid, 0) + proc.frames.get(MessageType.SWEEP, 0)
    return out


def _ids(values: Iterable[int]) -> str:
    return ", ".join(str(v) for v in sorted(set(values))) or "none"


class DiscardWarnings:
    """What the counters say the service discards wholesale, each said once (per id):
    unknown processors and receivers, unknown transmitters, datagrams from sources not
    allowed, a HELLO tick rate that disagrees with ``[[processors]] tick_hz``, and poses
    that stay away while their processors' sweeps arrive. Pure bookkeeping on snapshots
    (no I/O): `check` returns (logging level, message) pairs."""

    def __init__(
        self, config: ServiceConfig, started: float, no_pose_warn_s: float | None = None
    ) -> None:
        """``no_pose_warn_s``: None for `NO_POSE_WARN_S` (read when constructed)."""
        self._config = config
        self._no_pose_warn_s = NO_POSE_WARN_S if no_pose_warn_s is None else no_pose_warn_s
        self._last_check = started
        #: Processor id -> the channels objects and points name on it.
        self._channels: dict[int, set[int]] = {}
        #: Object or point -> ("object" / "point", the processors of its receivers).
        self._wired: dict[str, tuple[str, tuple[int, ...]]] = {}
        for obj in config.objects:
            for r in obj.receivers:
                self._channels.setdefault(r.processor, set()).add(r.channel)
            pids = tuple(sorted({r.processor for r in obj.receivers}))
            self._wired[obj.name] = ("object", pids)
        for point in config.points:
            self._channels.setdefault(point.processor, set()).add(point.channel)
            self._wired[point.name] = ("point", (point.processor,))
        self._transmitters = [t.id for t in config.transmitters]
        self._allowed = {
            f"udp:{i.bind}": list(i.allow_sources)
            for i in config.inputs
            if isinstance(i, UdpInputConfig)
        }
        self._receivers = NamedOnce[int]()
        self._unknown_tx = NamedOnce[int]()
        self._foreign = NamedOnce[tuple[str, str]]()
        self._ticks = NamedOnce[tuple[int, float]]()
        self._silences = {name: _Silence() for name in self._wired}

    def check(
        self,
        assembler: AssemblerStats,
        engine: EngineStats,
        inputs: Mapping[str, Mapping[str, Any]],
        sweeps: Mapping[int, int],
        now: float,
    ) -> list[tuple[int, str]]:
        """The messages not given before for these snapshots: ``inputs``, each input's
        `Transport.stats` by its name; ``sweeps``, SWEEP frames per processor
        (`processor_sweeps`); ``now``, the clock the service's uptime runs on."""
        out = [(logging.WARNING, m) for m in self._unknown_receivers(assembler)]
        out += [(logging.WARNING, m) for m in self._unknown_transmitters(assembler)]
        out += [(logging.WARNING, m) for m in self._foreign_sources(inputs)]
        out += [(logging.WARNING, m) for m in self._tick_mismatches(assembler)]
        out += self._no_poses(engine, sweeps, now)
        self._last_check = now
        return out

    def _unknown_receivers(self, assembler: AssemblerStats) -> list[str]:
        counts = assembler.unknown_receivers
        named, unnamed = self._receivers.new(p for p, n in counts.items() if n > 0)
        out = []
        for pid in named:
            channels = self._channels.get(pid)
            if channels is None:
                out.append(
                    f"processor {pid}: its sweeps are discarded ({counts[pid]} so far): no "
                    f"[[objects]] receiver or [[points]] entry is on processor {pid} (they "
                    f"name processor(s) {_ids(self._channels)}): a mistyped `processor` id?"
                )
            else:
                missing = assembler.unknown_channels.get(pid, [])
                out.append(
                    f"processor {pid}: sweeps of channel(s) {_ids(missing)}, which no "
                    f"[[objects]] receiver or [[points]] entry names, are discarded "
                    f"({counts[pid]} so far; its configured channels: {_ids(channels)}): a "
                    "receiver missing from the configuration, or a mistyped `channel`?"
                )
        unnamed += 1 if assembler.unknown_receivers_pooled else 0
        out += self._receivers.rest(
            unnamed,
            "sweeps of further processors not configured are discarded as well: counted "
            "in health only (assembler.unknown_receivers, unknown_receivers_pooled)",
        )
        return out

    def _unknown_transmitters(self, assembler: AssemblerStats) -> list[str]:
        counts = assembler.unknown_transmitters
        named, unnamed = self._unknown_tx.new(t for t, n in counts.items() if n > 0)
        out = [
            f"transmitter {tx}: its sweeps are discarded ({counts[tx]} so far): no "
            f"[[transmitters]] entry has id {tx} (configured: {_ids(self._transmitters)}): "
            "a mistyped `id`?"
            for tx in named
        ]
        out += self._unknown_tx.rest(
            unnamed,
            "sweeps of further transmitters not configured are discarded as well: "
            "counted in health only (assembler.unknown_transmitters)",
        )
        return out

    def _foreign_sources(self, inputs: Mapping[str, Mapping[str, Any]]) -> list[str]:
        seen: dict[tuple[str, str], tuple[str, int]] = {}
        unlisted = 0
        for name, stats in inputs.items():
            sources = stats.get("foreign_sources")
            total = stats.get("foreign_datagrams")
            if not isinstance(sources, Mapping) or not isinstance(total, int) or not total:
                continue
            for peer, count in sources.items():
                host = str(peer).rpartition(":")[0] or str(peer)
                seen.setdefault((name, host), (str(peer), int(count)))
            unlisted += total - sum(int(c) for c in sources.values())
        named, unnamed = self._foreign.new(seen)
        out = []
        for name, host in named:
            peer, count = seen[(name, host)]
            allowed = self._allowed.get(name)
            listed = f"allow_sources {allowed}" if allowed is not None else "its allow_sources"
            out.append(
                f"input {name}: datagrams from {peer} are discarded ({count} so far): "
                f"{host} is not in {listed}: a processor's address mistyped there?"
            )
        out += self._foreign.rest(
            unnamed + (1 if unlisted > 0 else 0),
            "datagrams from further sources not in allow_sources are discarded as well: "
            "counted in health only (inputs.*.foreign_datagrams, foreign_sources)",
        )
        return out

    def _tick_mismatches(self, assembler: AssemblerStats) -> list[str]:
        announced = assembler.tick_hz_mismatch
        named, unnamed = self._ticks.new((p, hz) for p, hz in sorted(announced.items()))
        out = []
        for pid, hz in named:
            used = self._config.tick_hz(pid)
            out.append(
                f"processor {pid}: its HELLO announces tick_hz {hz:g}, but [[processors]] "
                f"tick_hz is {used:g}, which is used: its times (the poses' t, the cycles' "
                f"timing) are off by a factor {hz / used:.6g} if the processor is right; "
                "correct tick_hz, or leave it out to take the HELLO's"
            )
        out += self._ticks.rest(
            unnamed,
            "further HELLO tick rates disagree with [[processors]] tick_hz: counted in "
            "health only (processors.*.assembler.hello_tick_hz_mismatch)",
        )
        return out

    def _no_poses(
        self, engine: EngineStats, sweeps: Mapping[int, int], now: float
    ) -> list[tuple[int, str]]:
        out: list[tuple[int, str]] = []
        for name, (kind, pids) in self._wired.items():
            state = self._silences[name]
            poses = engine.solved.get(name, 0)
            arrived = sum(sweeps.get(p, 0) for p in pids)
            insufficient = engine.insufficient.get(name, 0)
            if poses > state.poses:
                if state.warned_since is not None and state.silent_from is not None:
                    out.append((logging.INFO, f"{kind} {name}: poses again after "
                                f"{now - state.silent_from:.0f} s without"))  # fmt: skip
                state.since = state.warned_since = state.silent_from = None
                state.insufficient = insufficient
            elif arrived > state.sweeps:
                if state.since is None:  # began after the last check, at most an interval ago
                    state.since, state.insufficient = self._last_check, insufficient
                    if state.silent_from is None:
                        state.silent_from = state.since
                due = state.warned_since != state.since
                if due and now - state.since >= self._no_pose_warn_s:
                    state.warned_since = state.since
                    out.append((logging.WARNING, self._silent(
                        kind, name, pids, now - state.since, engine,
                        insufficient - state.insufficient,
                    )))  # fmt: skip
            else:  # its processors send no sweeps (off, or occluded): not this warning's
                state.since = None
            state.poses, state.sweeps = poses, arrived
        return out

    @staticmethod
    def _silent(
        kind: str, name: str, pids: tuple[int, ...], silent_s: float, engine: EngineStats,
        refused: int,
    ) -> str:  # fmt: skip
        if refused > 0:
            why = (
                f"{refused} of its cycles were insufficient, the last: "
                f"{engine.last_insufficient.get(name, 'no reason recorded')}"
            )
        else:
            why = (
                "no cycle of it reached the solver: its sweeps are discarded (see the "
                "warnings above) or its receivers are occluded"
            )
        return (
            f"{kind} {name}: no pose for {silent_s:.0f} s while sweeps of its processor(s) "
            f"{_ids(pids)} arrive ({why})"
        )
