"""The scenario file format ``wmps-sim/1`` (TOML), validated with pydantic.

A scenario states everything the emulator needs and every assumption a paper
leaves open: spin rates, clock offsets, receiver normals and acceptance cones,
fan openings, noise, where the objects stand and how they move. The format is
documented in ``docs/scenarios.md``; the top-level key ``format`` names its
version so that a file written for another version is refused, never
misread. Unknown keys are errors (a typo must not pass silently).

Units: millimetres, degrees, seconds at this interface (converted to radians
by `simulator.scene`). Frames: ``x_glob = R x_tx + T`` for transmitters and
``P_glob = R P_obj + T`` for objects, with orientations given as
``omega_phi_kappa_deg`` = ``R = Rz(kappa) Ry(phi) Rx(omega)`` (scipy
``from_euler("xyz", ...)``), as the service contract's pose payload.
"""

from __future__ import annotations

import tomllib
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Literal

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    model_validator,
)
from pydantic_core import ErrorDetails

from wmps_acq.errors import ConfigError

#: The one format version this module reads.
FORMAT = "wmps-sim/1"

#: Largest magnitude of a coordinate, angle or direction component (mm, deg): 1000 km,
#: beyond any cell, and small enough that the emulator's products of them stay finite
#: (1e308 overflowed its norms: numpy warnings, then NaN crossings, where an error belongs).
MAX_COORDINATE = 1e9
Coordinate = Annotated[float, Field(ge=-MAX_COORDINATE, le=MAX_COORDINATE)]
Vec3 = Annotated[list[Coordinate], Field(min_length=3, max_length=3)]
Mat3 = Annotated[list[Vec3], Field(min_length=3, max_length=3)]


def _nonzero(vector: list[float]) -> list[float]:
    if not any(vector):
        raise ValueError("a direction must not be the zero vector")
    return vector


#: A direction (normalised where used): three coordinates, not all zero.
Direction = Annotated[Vec3, AfterValidator(_nonzero)]
Probability = Annotated[float, Field(ge=0.0, le=1.0)]
Positive = Annotated[float, Field(gt=0.0)]
NonNegative = Annotated[float, Field(ge=0.0)]
Id8 = Annotated[int, Field(ge=0, le=255)]
Id16 = Annotated[int, Field(ge=0, le=0xFFFF)]


def _ordered_pair(pair: list[float]) -> list[float]:
    if not pair[0] < pair[1]:
        raise ValueError(f"needs start < end, got {pair}")
    return pair


#: Largest relative revolution jitter: a revolution is then negative in 1 case in 1e23.
MAX_RATE_JITTER = 0.1
#: WSP/1 carries ``period`` and the delays in 4 bytes of ticks.
U32_TICKS = 2**32
#: The processor clock is computed in signed 64-bit ticks: the offset leaves half of them
#: (~1460 years at 100 MHz) to the run.
MAX_OFFSET_TICKS = 2**62


#: A time window [start, end) in seconds.
Window = Annotated[list[float], Field(min_length=2, max_length=2), AfterValidator(_ordered_pair)]


class _Strict(BaseModel):
    # TOML spells nan and inf: a NaN offset or position would silently make nothing seen
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class TransmitterSpec(_Strict):
    """One transmitter: calibration (as the service will know it) plus emulation choices."""

    id: Id8
    n1: Direction
    n2: Direction
    delta_d_mm: Coordinate
    rotation: Mat3
    translation_mm: Vec3
    rev_per_s: Positive = Field(description="nominal spin rate; distinct per transmitter")
    rate_jitter: Annotated[float, Field(ge=0.0, le=MAX_RATE_JITTER)] = Field(
        0.0, description="relative sigma of each revolution's duration (revolution to revolution)"
    )
    phase_s: NonNegative = Field(0.0, description="time of the first strobe")
    fan_opening_deg: Annotated[float, Field(gt=0.0, lt=180.0)] = Field(
        80.0, description="full in-plane angle of each fan, centred on its horizontal direction"
    )
    range_mm: Annotated[
        list[NonNegative], Field(min_length=2, max_length=2), AfterValidator(_ordered_pair)
    ] = [300.0, 15000.0]


class ProcessorSpec(_Strict):
    """One signal processor: its clock and its message schedule."""

    id: Id16
    tick_hz: Annotated[int, Field(gt=0, lt=2**32)] = 100_000_000
    clock_offset_s: NonNegative = 0.0
    clock_drift_ppm: Annotated[float, Field(gt=-1e6)] = Field(
        0.0, description="crystal error; above -1e6 ppm, so that the clock runs forward"
    )
    firmware: Id16 = 0x0100
    channels: Annotated[int, Field(ge=1, le=255)] | None = Field(
        None, description="receiver channels in HELLO (default: the number wired)"
    )
    boot_s: NonNegative = Field(0.0, description="start-up time: first HELLO, revolution 0")
    revolution_start: Annotated[int, Field(ge=0, lt=2**32)] = 0
    hello_interval_s: Positive = 10.0
    heartbeat_interval_s: Positive = 1.0
    drop_probability: Probability = Field(
        0.0, description="sweeps the processor fails to send (counted in HEARTBEAT.dropped)"
    )
    restarts_s: list[NonNegative] = Field(
        [], description="reboots: clock, sequence, counters start again; HELLO at once"
    )
    clock_unlocked_s: list[Window] = Field(
        [],
        description=(
            "windows [t0, t1): revolutions whose strobe is in one get timestamps off by"
            " unlocked_sigma_ns; HEARTBEAT bit 0 is set from t0 until they have all been"
            " sent, i.e. before t1 + the longest revolution period (+ a jitter margin);"
            " a restart at or after t1 loses them, and the bit clears with it"
        ),
    )
    unlocked_sigma_ns: NonNegative = 2000.0

    @model_validator(mode="after")
    def _check_restarts(self) -> ProcessorSpec:
        if any(r <= self.boot_s for r in self.restarts_s) or self.restarts_s != sorted(
            set(self.restarts_s)
        ):
            raise ValueError("restarts_s must be increasing and after boot_s")
        if self.tick_hz * self.clock_offset_s >= MAX_OFFSET_TICKS:
            raise ValueError(f"clock_offset_s is {MAX_OFFSET_TICKS} ticks or more")
        return self

    def ticks_per_s(self) -> float:
        """Ticks this processor counts per true second (its drift included)."""
        return self.tick_hz * (1.0 + self.clock_drift_ppm * 1e-6)


class ReceiverSpec(_Strict):
    """One receiver (photodiode) on an object, wired to a processor channel."""

    processor: Id16
    channel: Id8
    position_mm: Vec3
    normal: Direction | None = None
    cone_half_angle_deg: Annotated[float, Field(gt=0.0, le=180.0)] | None = None


class StaticMotion(_Strict):
    type: Literal["static"]
    position_mm: Vec3
    omega_phi_kappa_deg: Vec3 = [0.0, 0.0, 0.0]


class Waypoint(_Strict):
    """A pose to move to and hold; ``move_s`` is the move's duration (default: shortest allowed)."""

    position_mm: Vec3
    omega_phi_kappa_deg: Vec3 = [0.0, 0.0, 0.0]
    dwell_s: NonNegative = 0.0
    move_s: Positive | None = None


class MoveLimits(_Strict):
    """Speed and acceleration limits of point-to-point moves (defaults: a careful robot)."""

    start_s: NonNegative = 0.0
    max_speed_mm_s: Positive = 250.0
    max_accel_mm_s2: Positive = 500.0
    max_rate_deg_s: Positive = 30.0
    max_angular_accel_deg_s2: Positive = 60.0


class WaypointMotion(MoveLimits):
    """Robot-like point-to-point moves: hold ``dwell_s`` at each waypoint, then move on."""

    type: Literal["waypoints"]
    waypoints: Annotated[list[Waypoint], Field(min_length=1)]


class ScaleBarMotion(MoveLimits):
    """A bar carried to ``count`` random poses inside a box (seeded), dwelling at each."""

    type: Literal["scale_bar"]
    volume_min_mm: Vec3
    volume_max_mm: Vec3
    count: Annotated[int, Field(ge=1)]
    dwell_s: NonNegative = 1.0
    seed: int = 0

    @model_validator(mode="after")
    def _check_volume(self) -> ScaleBarMotion:
        if not all(a < b for a, b in zip(self.volume_min_mm, self.volume_max_mm, strict=True)):
            raise ValueError("volume_min_mm must be below volume_max_mm on every axis")
        return self


Motion = Annotated[StaticMotion | WaypointMotion | ScaleBarMotion, Field(discriminator="type")]


class ObjectSpec(_Strict):
    """A rigid body (or a probe: one receiver) and its motion."""

    name: Annotated[str, Field(pattern=r"^[A-Za-z0-9_-]+$")]
    normal: Direction = Field([0.0, 0.0, 1.0], description="default receiver normal, object frame")
    cone_half_angle_deg: Annotated[float, Field(gt=0.0, le=180.0)] = 60.0
    receivers: Annotated[list[ReceiverSpec], Field(min_length=1)]
    motion: Motion


class BoxSpec(_Strict):
    type: Literal["box"]
    center_mm: Vec3
    size_mm: Annotated[list[Positive], Field(min_length=3, max_length=3)]
    omega_phi_kappa_deg: Vec3 = [0.0, 0.0, 0.0]
    present_s: list[Window] | None = None


class CylinderSpec(_Strict):
    type: Literal["cylinder"]
    base_mm: Vec3
    axis: Direction = [0.0, 0.0, 1.0]
    radius_mm: Positive
    length_mm: Positive
    present_s: list[Window] | None = None


ObstacleSpec = Annotated[BoxSpec | CylinderSpec, Field(discriminator="type")]


class NoiseSpec(_Strict):
    """Measurement imperfections of the receivers and processors."""

    timing_sigma_ns: NonNegative = 0.0
    angle_sigma_arcsec: NonNegative = 0.0
    weak_incidence_deg: NonNegative | None = Field(
        None, description="incidence angle beyond which a crossing is flagged weak"
    )
    weak_probability: Probability = 0.0
    weak_sigma_factor: Annotated[float, Field(ge=1.0)] = 3.0
    outlier_probability: Probability = 0.0
    outlier_min_deg: NonNegative = 0.2
    outlier_max_deg: NonNegative = 3.0


class NetworkSpec(_Strict):
    """What happens to frames between the processors and the service."""

    latency_s: NonNegative = 0.001
    drop_probability: Probability = 0.0
    duplicate_probability: Probability = 0.0
    reorder_probability: Probability = 0.0
    reorder_delay_s: Positive = 0.005
    max_frames_per_datagram: Annotated[int, Field(ge=1, le=35)] = 16
    empty_sweeps: bool = Field(
        True, description="send SWEEPs with neither valid bit for receivers that saw no fan"
    )


class Scenario(_Strict):
    """A whole emulation: scene, motion, imperfections; load with `Scenario.load`."""

    format: Literal["wmps-sim/1"]
    name: str
    description: str = ""
    duration_s: Positive = 10.0
    seed: int = 0
    noise: NoiseSpec = NoiseSpec()
    network: NetworkSpec = NetworkSpec()
    transmitters: Annotated[list[TransmitterSpec], Field(min_length=1)]
    processors: Annotated[list[ProcessorSpec], Field(min_length=1)]
    objects: Annotated[list[ObjectSpec], Field(min_length=1)]
    obstacles: list[ObstacleSpec] = []

    @model_validator(mode="after")
    def _check_ids(self) -> Scenario:
        _unique("transmitter id", [t.id for t in self.transmitters])
        _unique("transmitter rev_per_s", [t.rev_per_s for t in self.transmitters])
        _unique("processor id", [p.id for p in self.processors])
        _unique("object name", [o.name for o in self.objects])
        known = {p.id for p in self.processors}
        wired = [(r.processor, r.channel) for o in self.objects for r in o.receivers]
        _unique("(processor, channel)", wired)
        missing = sorted({p for p, _ in wired} - known)
        if missing:
            raise ValueError(f"receivers wired to undeclared processors {missing}")
        self._check_periods_fit()
        return self

    def _check_periods_fit(self) -> None:
        """Every processor measures every transmitter's period in 4 bytes of ticks
        (WSP/1 SWEEP ``period``, ``dt1``, ``dt2``): the longest revolution, stretched by
        8 sigma of its jitter, must fit, or the processor could not encode its sweep."""
        for i, t in enumerate(self.transmitters):
            longest_s = (1.0 + 8.0 * t.rate_jitter) / t.rev_per_s
            for p in self.processors:
                if longest_s * p.ticks_per_s() >= U32_TICKS:
                    raise ValueError(
                        f"transmitters[{i}].rev_per_s = {t.rev_per_s}: a revolution does not"
                        f" fit in 2^32 ticks of processor {p.id} ({p.tick_hz} Hz)"
                    )

    @classmethod
    def load(cls, path: str | Path) -> Scenario:
        """Read and validate a scenario file; `ConfigError` names the file and key path."""
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text(encoding="utf-8"))
        except OSError as exc:
            raise ConfigError(f"{path}: cannot read scenario: {exc}") from exc
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{path}: TOML syntax error: {exc}") from exc
        return cls.from_dict(data, source=str(path))

    @classmethod
    def from_dict(cls, data: dict[str, object], source: str = "<scenario>") -> Scenario:
        """Validate an already parsed scenario (tests build variants this way)."""
        if "format" not in data:
            raise ConfigError(f"{source}: format: required key missing (format = {FORMAT!r})")
        if data.get("format") != FORMAT:
            raise ConfigError(f"{source}: format must be {FORMAT!r}, got {data.get('format')!r}")
        try:
            return cls.model_validate(data)
        except ValidationError as exc:
            # one problem a line, each naming the file, as the service configuration's are
            # (they were joined by "; " into one line, in pydantic's words)
            problems = [f"{source}: {_key_path(e['loc'])}: {_message(e)}" for e in exc.errors()]
            raise ConfigError("\n".join(problems)) from exc


def _unique(what: str, values: Sequence[object]) -> None:
    seen: set[object] = set()
    for v in values:
        if v in seen:
            raise ValueError(f"duplicate {what} {v!r}")
        seen.add(v)


#: pydantic's wording of a key missing or unknown, in the service configuration's words.
_MESSAGES = {"missing": "required key missing", "extra_forbidden": "unknown key (a typo?)"}


def _message(error: ErrorDetails) -> str:
    return _MESSAGES.get(error["type"], error["msg"])


def _key_path(loc: tuple[int | str, ...]) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "<top level>"
