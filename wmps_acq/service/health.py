"""The health report: every stage's counters in one `HealthPayload`."""

from __future__ import annotations

import dataclasses
import statistics
from collections.abc import Iterable, Mapping, Sequence
from datetime import UTC, datetime
from typing import Any, Generic, TypeVar

from drivers.base import Transport
from wmps_acq.assembler import AssemblerStats
from wmps_acq.engine.pose_engine import EngineStats
from wmps_acq.engine.variance_factor import transmitter_factors
from wmps_acq.payloads import HealthPayload, PublisherStats

#: What a warning is about: a transmitter id or an object name.
Key = TypeVar("Key", int, str)

#: A health report is scheduled this share of `[mqtt] health_interval_s` early. The
#: interval is the longest gap between two reports (the contract: health "at least every
#: 5 s", and 5 s is the longest interval allowed); a sleep of the whole interval after a
#: report would make every gap a little longer (by the loop's wake-up lateness and the
#: next report's composition: 5.001 s was measured).
HEALTH_LEAD = 0.02


def health_sleep_s(interval_s: float) -> float:
    """How long to sleep after a health report so that the next comes within
    ``interval_s`` (unless the event loop is held up for more than `HEALTH_LEAD` of it)."""
    return interval_s * (1.0 - HEALTH_LEAD)


def _jsonable(value: Any) -> Any:
    """Plain JSON values (dict keys as strings) from nested stats."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        value = dataclasses.asdict(value)
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    return value


def compose_health(
    *,
    run_id: str,
    uptime_s: float,
    transports: Sequence[Transport],
    assembler: AssemblerStats,
    engine: EngineStats,
    publisher: PublisherStats | None,
    queue_drops: Mapping[str, int],
    stage_errors: Mapping[str, int],
    solver: Mapping[str, int] | None = None,
) -> HealthPayload:
    """One health report from snapshots of every stage's counters.

    ``stage_errors``: failures by stage (`StageFaults.by_stage`), reported with the
    engine counters as their total and by stage.

    ``solver``: the live service's solver pool (workers, restarts, backlog), reported
    with the engine counters.

    ``queue_drops`` holds every bounded queue's drops, so that one place shows what the
    service let go: the caller's (the solver queue), the MQTT outbox's (``mqtt``, as
    ``mqtt.dropped``) and each input's (``input NAME``, as in ``inputs``).
    """
    drops = dict(queue_drops)
    if publisher is not None:
        drops["mqtt"] = publisher.dropped
    inputs: dict[str, dict[str, Any]] = {}
    processors: dict[str, dict[str, Any]] = {}
    crc_errors = lost = frames = 0
    for transport in transports:
        # Its processors go under `processors` (by processor, then input), not here again:
        # 256 of them (`MAX_PROCESSORS`, a flood of unknown ids) made the report ~130 kB
        # and its composition 13-25 ms of the event loop.
        stats = transport.stats()
        # `FrameAccounting.as_dict` is JSON already (str keys, ints): no `_jsonable` walk
        for pid, counters in stats.pop("processors").items():
            processors.setdefault(pid, {})[transport.name] = counters
        inputs[transport.name] = _jsonable(stats)
        if isinstance(stats.get("queue_drops"), int):
            drops[f"input {transport.name}"] = stats["queue_drops"]
        frames += transport.frames
        crc_errors += sum(s.crc_errors for s in transport.inputs.values())
        lost += sum(proc.sequence.lost for proc in transport.accounting.processors.values())
    assembler_dict = _jsonable(assembler)
    for pid in assembler.tick_hz:
        processors.setdefault(str(pid), {})["assembler"] = {
            "tick_hz": assembler.tick_hz[pid][0],
            "tick_hz_source": assembler.tick_hz[pid][1],
            "clock_unlocked": assembler.clock_unlocked.get(pid, False),
            "hello_tick_hz_mismatch": assembler.tick_hz_mismatch.get(pid),
        }
    return HealthPayload(
        run_id=run_id,
        time=datetime.now(UTC),
        uptime_s=max(uptime_s, 0.0),
        frames=frames,
        crc_errors=crc_errors,
        lost_frames=max(lost, 0),
        sweeps_per_transmitter=dict(assembler.tx_sweeps),
        poses_per_object=dict(engine.solved),
        insufficient_cycles_per_object=dict(engine.insufficient),
        queue_drops=drops,
        mqtt=publisher,
        inputs=inputs,
        processors=processors,
        assembler=assembler_dict,
        engine=_engine_section(engine)
        | {
            "stage_errors": sum(stage_errors.values()),
            "stage_errors_by_stage": dict(stage_errors),
            **(solver or {}),
        },
    )


def _engine_section(engine: EngineStats) -> dict[str, Any]:
    """The engine's counters, with each transmitter's misfit factor (``transmitter_misfit``)
    in place of the sums it is made of."""
    out: dict[str, Any] = _jsonable(engine)
    del out["transmitter_squares"], out["transmitter_rows"]
    factors = transmitter_factors(engine.transmitter_squares, engine.transmitter_rows)
    out["transmitter_misfit"] = {str(tx): f for tx, f in factors.items()}
    return out


#: The configured period jitter understates the measured one when the measured is more
#: than this factor above it and by more than the floor (ppm): below that the covariances'
#: error is a few percent, within a cycle-to-cycle scatter nobody can act on.
JITTER_UNDERSTATED = 1.5
JITTER_FLOOR_PPM = 0.5


class SaidOnce(Generic[Key]):
    """The keys a check has not warned of before, remembered as it warns of them: each
    warning is given once per run."""

    def __init__(self) -> None:
        self._said: set[Key] = set()

    def new(self, keys: Iterable[Key]) -> list[Key]:
        """``keys`` not warned of before, ascending; from now on they have been."""
        fresh = sorted(set(keys) - self._said)
        self._said.update(fresh)
        return fresh


class PeriodJitterCheck:
    """Warns once per transmitter whose measured revolution-to-revolution period jitter
    (`AssemblerStats.tx_period_jitter_ppm`) the configured ``[solver] period_jitter_ppm``
    understates: the poses' covariances would then understate their errors, and the
    stillness test would take still bodies for moving ones (docs/solvers.md)."""

    def __init__(self, configured_ppm: float) -> None:
        self.configured_ppm = configured_ppm
        self._once = SaidOnce[int]()

    def check(self, measured_ppm: Mapping[int, float]) -> list[str]:
        """The warnings not given before for these measurements."""
        limit = JITTER_UNDERSTATED * self.configured_ppm + JITTER_FLOOR_PPM
        return [
            f"transmitter {tx}: its period jitters by {measured_ppm[tx]:.1f} ppm from one "
            f"revolution to the next (measured), but [solver] period_jitter_ppm is "
            f"{self.configured_ppm:g}: the poses' covariances understate their "
            f"errors; set period_jitter_ppm to about {measured_ppm[tx]:.1f}"
            for tx in self._once.new(tx for tx, ppm in measured_ppm.items() if ppm > limit)
        ]


#: A variance factor above this warns: the covariances understate the errors by more than
#: 22 % in sigma. Static fits have exactly ``n_planes - 6`` degrees of freedom, and honest
#: setups measured 0.97-1.05 (1-sigma at most 0.1 once reported, from 200 weighted degrees
#: of freedom); the seed setup with its angles 5 ppm off gives 1.9, the 4-transmitter cell
#: with one transmitter 1 mm off 1.4-1.9 (its poses' NEES 20-40).
VARIANCE_FACTOR_WARN = 1.5


class VarianceFactorCheck:
    """Warns once per object whose static fits' variance factor
    (`EngineStats.variance_factor`) exceeds `VARIANCE_FACTOR_WARN`: the data do not fit
    the noise model or the calibration (or a static fit of a moving body, tracking off),
    and the poses' covariances understate their errors, which no single fit's
    consistency test shows (docs/solvers.md)."""

    def __init__(self) -> None:
        self._once = SaidOnce[str]()

    def check(self, factors: Mapping[str, float]) -> list[str]:
        """The warnings not given before for these factors."""
        due = self._once.new(n for n, factor in factors.items() if factor > VARIANCE_FACTOR_WARN)
        return [
            f"object {name}: its static fits' variance factor is {factors[name]:.2g} (1 "
            f"expected): the poses' covariances understate their errors; the noise model "
            f"([solver] sigma_theta_arcsec, period_jitter_ppm) or the transmitters' "
            f"calibration does not fit the data, or the object moves with [tracking] off"
            for name in due
        ]


#: A transmitter whose misfit factor is more than this many times the median of all
#: transmitters' (and above `VARIANCE_FACTOR_WARN`) is warned of as the odd one out.
TRANSMITTER_ODD_FACTOR = 2.0


class TransmitterMisfitCheck:
    """Warns once per transmitter whose crossings fit the static poses much worse than the
    other transmitters' (`transmitter_factors`): its calibration has probably moved (a
    bumped stand). Needs three transmitters with a factor: with two, a moved one shares
    its error with the other."""

    def __init__(self) -> None:
        self._once = SaidOnce[int]()

    def check(self, factors: Mapping[int, float]) -> list[str]:
        """The warnings not given before for these factors."""
        median = statistics.median(factors.values()) if len(factors) >= 3 else 0.0
        if not median > 0.0:  # fewer than three, or residuals that are all exactly zero
            return []
        limit = max(VARIANCE_FACTOR_WARN, TRANSMITTER_ODD_FACTOR * median)
        due = self._once.new(tx for tx, f in factors.items() if f > limit)
        return [
            f"transmitter {tx}: its crossings fit the poses {factors[tx] / median:.2g}x worse "
            f"than the transmitters' median (mean squared normalised residual "
            f"{factors[tx]:.2g}, median {median:.2g}): its calibration has probably moved; "
            f"recalibrate it"
            for tx in due
        ]


class FitWarnings:
    """What the static fits say the configuration gets wrong, each said once: an object's
    variance factor (`VarianceFactorCheck`), a transmitter's misfit
    (`TransmitterMisfitCheck`)."""

    def __init__(self) -> None:
        self._objects = VarianceFactorCheck()
        self._transmitters = TransmitterMisfitCheck()

    def check(self, engine: EngineStats) -> list[str]:
        """The warnings not given before for these counters."""
        return self._objects.check(engine.variance_factor) + self._transmitters.check(
            transmitter_factors(engine.transmitter_squares, engine.transmitter_rows)
        )
