"""The configuration models (service contract section 2), pydantic v2.

Every model forbids unknown keys (a typo must never pass silently) and is
frozen (the running service never mutates its configuration). Units are those
of the key names: millimetres, degrees, seconds, revolutions per minute.

Checks that span several entries (duplicate ids and names, a receiver used
twice, missing extrinsics) run on the raw input in `SetupConfig`'s wrap
validator, beside the per-field checks, so that one pass reports every problem
of a file instead of the first one.
"""

from __future__ import annotations

import functools
import hashlib
import ipaddress
import socket
from collections.abc import Mapping, Sequence
from typing import Annotated, Any, Literal, Self

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ModelWrapValidatorHandler,
    PrivateAttr,
    SecretStr,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)
from pydantic_core import InitErrorDetails, PydanticCustomError

from wmps_acq.config.cross_checks import cross_problems
from wmps_acq.config.extrinsic_uncertainty import (
    INTRINSIC_SIGMAS,
    JOINT_TABLE,
    LARGEST_FLOAT,
    IntrinsicResponse,
    JointCovariance,
    StatedAlike,
    raw_table_problems,
    sigmas_covariance,
    stated_covariance,
)
from wmps_acq.config.fields import (
    AllowedSource,
    BindAddress,
    ClientId,
    Covariance6,
    DeltaD,
    Flag,
    Host,
    Id8,
    Id16,
    Integer,
    Name,
    NonNegativeOrAuto,
    Normal,
    Position,
    Positive,
    Real,
    Rotation,
    SpinRate,
    Std3,
    TopicPrefix,
    check_unique,
    config_error,
    fan_problems,
    field_values,
    split_host_port,
    validated_beside,
)
from wmps_acq.config.problems import Loc, located_messages
from wmps_acq.errors import ConfigError, GeometryError
from wmps_acq.geometry import FloatArray, Transmitter, TransmitterArray

#: Tick rate of a processor neither configured nor announced by a HELLO (contract).
DEFAULT_TICK_HZ = 100_000_000.0
#: Receivers closer than this (mm) to one straight line cannot fix a rotation about it.
COLLINEAR_TOLERANCE_MM = 0.01
#: An object whose receivers all lie within this (mm) of one another, or two transmitters
#: whose origins are this close (mm), reads as lengths typed in metres, not a cell: a
#: target's receivers stand tens to hundreds of millimetres apart and transmitter heads
#: metres apart, while in metres a 0.5 m target spans 0.5 "mm" and a 6 m cell 6 "mm".
MIN_OBJECT_SPAN_MM = 10.0
MIN_TRANSMITTER_SPACING_MM = 100.0
#: Validation context key: False lets transmitters lack extrinsics (calibrate command).
REQUIRE_EXTRINSICS = "require_extrinsics"
#: Validation context key: the indices of transmitters whose extrinsics would have come from
#: a calibration file that failed to load (not reported missing: the file's problems are).
EXTRINSICS_PENDING = "extrinsics_pending"
#: Validation context key: how problems name ``[extrinsic_covariance]`` (the calibration
#: file's, where it came from there).
JOINT_TABLE_NAME = "joint_table_name"


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def _backoff_problems(values: Mapping[str, Any]) -> list[tuple[Loc, str]]:
    """The reconnection delays of a table's valid ``values`` (`field_values`)."""
    if "reconnect_min_s" not in values or "reconnect_max_s" not in values:
        return []  # one is malformed: its own error says so
    min_s, max_s = values["reconnect_min_s"], values["reconnect_max_s"]
    if min_s > max_s:
        return [(("reconnect_min_s",), f"{min_s:g} s exceeds reconnect_max_s = {max_s:g} s")]
    return []


def _mqtt_problems(values: Mapping[str, Any]) -> list[tuple[Loc, str]]:
    """The [mqtt] keys that need others, of the table's valid ``values`` (`field_values`):
    a rule whose keys are not all there (malformed) is left to their own errors."""
    problems: list[tuple[Loc, str]] = []

    def known(*names: str) -> bool:
        return all(name in values for name in names)

    password = values.get("password")
    if known("password", "username") and password is not None and values["username"] is None:
        problems.append((("password",), "given without username"))
    for key in ("ca_file", "certfile", "keyfile", "tls_insecure"):
        if known(key, "tls") and values[key] and not values["tls"]:
            problems.append(((key,), "needs tls = true"))
    if known("keyfile", "certfile") and values["keyfile"] and not values["certfile"]:
        problems.append((("keyfile",), "given without certfile"))
    return problems + _backoff_problems(values)


#: The keys each table's checks across keys read.
_MQTT_RELATED = (
    "password", "username", "tls", "ca_file", "certfile", "keyfile", "tls_insecure",
    "reconnect_min_s", "reconnect_max_s",
)
_BACKOFF = ("reconnect_min_s", "reconnect_max_s")


class MqttConfig(_Section):
    """``[mqtt]``: the broker connection and what is published how."""

    host: Host = "127.0.0.1"
    port: Integer = Field(1883, ge=1, le=65535)
    topic_prefix: TopicPrefix = "wmps"
    qos: Integer = Field(0, ge=0, le=1, description="QoS of pose/point messages")
    client_id: ClientId | None = Field(None, min_length=1)
    username: str | None = None
    password: SecretStr | None = None
    tls: Flag = False
    ca_file: str | None = None
    certfile: str | None = None
    keyfile: str | None = None
    tls_insecure: Flag = False
    keepalive_s: Integer = Field(30, ge=1, le=65535)
    reconnect_min_s: Positive = 0.5
    reconnect_max_s: Positive = 30.0
    outbox_size: Integer = Field(10000, ge=1)
    health_interval_s: Positive = Field(5.0, le=5.0)

    @model_validator(mode="wrap")
    @classmethod
    def _consistent(cls, data: Any, handler: ModelWrapValidatorHandler[Self]) -> Self:
        # on the raw input, beside the keys' own errors (not after: skipped on any of them)
        problems = _mqtt_problems(field_values(cls, data, _MQTT_RELATED))
        return validated_beside(cls.__name__, lambda: handler(data), problems)

    @property
    def effective_client_id(self) -> str:
        """`client_id`, else one derived from the topic prefix.

        Stable across restarts, so that a persistent session (clean_session
        false) survives a service restart; two services need distinct prefixes
        anyway, and distinct prefixes give distinct ids: where the prefix holds a
        ``-`` (so that ``/`` -> ``-`` could map two prefixes to one id, as
        ``journey/a-b`` and ``journey-a/b``, which then took each other's broker
        connection in turn), a hash of the prefix follows.
        """
        if self.client_id:
            return self.client_id
        readable = "wmps-acq-" + self.topic_prefix.replace("/", "-")
        if "-" not in self.topic_prefix:
            return readable
        return f"{readable}-{hashlib.sha256(self.topic_prefix.encode()).hexdigest()[:8]}"


class UdpInputConfig(_Section):
    """``[[inputs]] kind = "udp"``: WSP/1 datagrams arriving on a socket."""

    kind: Literal["udp"]
    bind: BindAddress
    allow_sources: tuple[AllowedSource, ...] = ()
    #: At most a C int: the socket option takes one (a larger one failed at start).
    rcvbuf_bytes: Integer = Field(8 * 1024 * 1024, ge=1, le=2**31 - 1)

    @property
    def host_port(self) -> tuple[str, int]:
        """`bind` split into (host, port); IPv6 brackets removed."""
        return split_host_port(self.bind)


class SerialInputConfig(_Section):
    """``[[inputs]] kind = "serial"``: a WSP/1 byte stream on a serial port."""

    kind: Literal["serial"]
    port: str = Field(min_length=1, description="pyserial port name or URL")
    baudrate: Integer = Field(921600, ge=1)
    reconnect_min_s: Positive = 0.5
    reconnect_max_s: Positive = 10.0

    @model_validator(mode="wrap")
    @classmethod
    def _backoff(
        cls, data: Any, handler: ModelWrapValidatorHandler[Self]
    ) -> Self:
        problems = _backoff_problems(field_values(cls, data, _BACKOFF))
        return validated_beside(cls.__name__, lambda: handler(data), problems)


InputConfig = Annotated[UdpInputConfig | SerialInputConfig, Field(discriminator="kind")]


@functools.cache
def _dual_stack() -> bool:
    """Whether an IPv6 socket here takes IPv4 too: the UDP driver leaves IPV6_V6ONLY as
    the system has it (Linux: off, unless net.ipv6.bindv6only = 1), so that ``[::]:P``
    listens on port P of every IPv4 address as well."""
    try:
        with socket.socket(socket.AF_INET6, socket.SOCK_DGRAM) as probe:
            return not probe.getsockopt(socket.IPPROTO_IPV6, socket.IPV6_V6ONLY)
    except OSError:  # no IPv6 here: a [::] bind fails at start anyway
        return False


#: What a UDP bind listens on: (family, address), the address None for every one of the
#: family, a host name (the driver binds it as IPv4) as its text.
_Listening = frozenset[tuple[int, object]]


def _listening(host: str) -> _Listening:
    """The addresses a bind to ``host`` takes a port of, as the UDP driver binds it."""
    try:
        address = ipaddress.ip_address(host)
    except ValueError:
        return frozenset({(4, host.lower().rstrip("."))})
    if isinstance(address, ipaddress.IPv6Address) and _dual_stack():
        if address.is_unspecified:
            return frozenset({(6, None), (4, None)})
        if address.ipv4_mapped is not None:
            address = address.ipv4_mapped
    return frozenset({(address.version, None if address.is_unspecified else address)})


def _wildcard_note(a: _Listening, b: _Listening) -> str:
    """Why two binds that differ clash: a wildcard address among them."""
    if (6, None) in a | b and (4, None) in a | b:
        return "[::] listens on every IPv6 and (dual-stack, as here) every IPv4 address"
    return "a wildcard address (0.0.0.0, [::]) listens on every address of its family"


def _clash(a: _Listening, b: _Listening) -> bool:
    return any(fa == fb and (xa is None or xb is None or xa == xb)
               for fa, xa in a for fb, xb in b)  # fmt: skip


class ProcessorConfig(_Section):
    """``[[processors]]``: a signal processor's tick rate, if it must be fixed here."""

    id: Id16
    tick_hz: Positive | None = None


class SolverConfig(_Section):
    """``[solver]``: which pose method, and the noise model it weighs with."""

    method: Literal["auto", "conventional", "three_point", "six_point", "all_planes"] = "auto"
    sigma_theta_arcsec: Positive = 2.0
    period_jitter_ppm: NonNegativeOrAuto = "auto"
    robust: Flag = True
    workers: Integer = Field(1, ge=0, le=64)
    batch_timeout_s: Positive = 10.0

    @property
    def period_jitter(self) -> float | None:
        """The relative period jitter the solvers assume, None: as measured ("auto")."""
        return None if self.period_jitter_ppm == "auto" else self.period_jitter_ppm * 1e-6


class AssemblerConfig(_Section):
    """``[assembler]``: when an incomplete measurement cycle is closed anyway."""

    deadline_ms: Positive = 50.0


class TrackingConfig(_Section):
    """``[tracking]``: the bound within which a track-only pose is published."""

    enabled: Flag = True
    max_position_std_mm: Positive = 0.5
    max_rotation_std_deg: Positive = 0.05


class TransmitterConfig(_Section, StatedAlike):
    """``[[transmitters]]``: intrinsics, extrinsics (x_g = R x_t + T), nominal speed.

    `rotation` and `translation_mm` are None only when the configuration was
    validated without requiring extrinsics (the calibrate command).
    """

    id: Id8
    n1: Normal
    n2: Normal
    delta_d_mm: DeltaD
    rotation: Rotation | None = None
    translation_mm: Position | None = None
    #: The extrinsics' uncertainty, when the calibration states it (the calibration file's,
    #: or given here; `extrinsic_uncertainty`): the poses then carry what it does to them.
    rotation_std_deg: Std3 | None = None
    translation_std_mm: Std3 | None = None
    extrinsic_covariance: Covariance6 | None = None
    #: The intrinsics' uncertainty, when their calibration (the maker's certificate) states
    #: it: n1's tilt, n2's tilt and n2's azimuth (deg), and delta_d (mm)
    #: (`geometry.INTRINSIC_NAMES`); what a calibration's extrinsics absorbed of it is
    #: ``[intrinsic_response]``'s.
    normal_std_deg: Std3 | None = None
    delta_d_std_mm: Annotated[Real, Field(ge=0)] | None = None
    speed_rpm: SpinRate | None = None

    @model_validator(mode="wrap")
    @classmethod
    def _fans_apart(cls, data: Any, handler: ModelWrapValidatorHandler[Self]) -> Self:
        """The two fans must make a transmitter (`fan_problems`: neither perpendicular to
        the spin axis, not parallel, an elevation gain): on the raw input, beside the
        table's other problems (a refined n1 or n2 from the calibration file too)."""
        values = field_values(cls, data, ("n1", "n2"))
        problems = [] if len(values) < 2 else fan_problems(values["n1"], values["n2"])
        return validated_beside(
            cls.__name__, lambda: handler(data), [((key,), why) for key, why in problems]
        )

    @property
    def intrinsic_covariance(self) -> FloatArray | None:
        """The stated intrinsics' 4x4 covariance (rad, rad, rad, mm; a part not stated
        counts as exact), or None."""
        return sigmas_covariance(self, INTRINSIC_SIGMAS)

    def to_geometry(self) -> Transmitter:
        """The geometry model; ConfigError when the extrinsics are missing."""
        if self.rotation is None or self.translation_mm is None:
            raise ConfigError(f"transmitter {self.id} has no extrinsics (rotation, translation)")
        return Transmitter(
            id=self.id,
            n1=np.array(self.n1),
            n2=np.array(self.n2),
            delta_d_mm=self.delta_d_mm,
            R_tx2glob=np.array(self.rotation),
            T_tx2glob_mm=np.array(self.translation_mm),
            speed_rpm=self.speed_rpm,
            extrinsic_covariance=stated_covariance(self),
            intrinsic_covariance=self.intrinsic_covariance,
        )


class ReceiverConfig(_Section):
    """One receiver of an object: where it sits in the object frame."""

    processor: Id16
    channel: Id8
    position_mm: Position


class ObjectConfig(_Section):
    """``[[objects]]``: a rigid body, its receivers in the object frame."""

    name: Name
    receivers: tuple[ReceiverConfig, ...]

    @field_validator("receivers")
    @classmethod
    def _some(cls, receivers: tuple[ReceiverConfig, ...]) -> tuple[ReceiverConfig, ...]:
        if not receivers:
            raise PydanticCustomError("receivers", "an object needs receivers", {})
        return receivers

    @property
    def pose_problem(self) -> str | None:
        """Why no pose can ever be determined for this object, or None.

        Not an error: the contract's own example object has two receivers, and a
        layout may be configured before its last receivers are fitted. The
        service then counts every cycle of it as insufficient; `check-config`
        and `run` warn once.
        """
        if len(self.receivers) < 3:
            return (
                f"{len(self.receivers)} receiver(s): a rigid body needs at least 3 "
                "non-collinear receivers for a pose, so none will be published"
            )
        p = np.array([r.position_mm for r in self.receivers])
        centred = p - p.mean(axis=0)
        axis = np.linalg.svd(centred)[2][0]
        off_line = centred - np.outer(centred @ axis, axis)
        width = float(np.max(np.linalg.norm(off_line, axis=1)))
        if width < COLLINEAR_TOLERANCE_MM:
            return (
                f"the receivers lie on one straight line (all within {COLLINEAR_TOLERANCE_MM} "
                "mm of it): a rigid body needs 3 non-collinear receivers, so no pose "
                "will be published"
            )
        return None


class PointConfig(_Section):
    """``[[points]]``: a single receiver located as a point (probe)."""

    name: Name
    processor: Id16
    channel: Id8


class SetupConfig(_Section):
    """What is measured: transmitters, objects, points (no transport, no broker).

    `load_setup` reads a file with only these blocks (the seed paper's setup);
    `ServiceConfig` adds the rest.
    """

    transmitters: tuple[TransmitterConfig, ...] = Field(min_length=1)
    #: The joint covariance of the transmitters' extrinsics (a calibration file's, or
    #: given here); see `extrinsic_uncertainty`.
    extrinsic_covariance: JointCovariance | None = None
    intrinsic_response: IntrinsicResponse | None = None
    objects: tuple[ObjectConfig, ...] = ()
    points: tuple[PointConfig, ...] = ()

    @model_validator(mode="wrap")
    @classmethod
    def _cross_checks(
        cls, data: Any, handler: ModelWrapValidatorHandler[Self], info: ValidationInfo
    ) -> Self:
        context = info.context if isinstance(info.context, Mapping) else {}
        problems = cross_problems(
            data,
            require_extrinsics=context.get(REQUIRE_EXTRINSICS, True),
            pending=context.get(EXTRINSICS_PENDING, ()),
        )
        # the joint tables against the transmitters, on the raw input too (an after
        # validator was skipped on any other error of the setup)
        table = context.get(JOINT_TABLE_NAME, JOINT_TABLE)
        problems += raw_table_problems(TransmitterConfig, data, table)
        details = [
            InitErrorDetails(type=config_error("config", message), loc=loc, input=None)
            for loc, message in problems
        ]
        try:
            validated = handler(data)
        except ValidationError as exc:
            details = [
                InitErrorDetails(type=config_error("config", message), loc=loc, input=None)
                for loc, message in located_messages(exc, frozenset(cls.model_fields), cls)
            ] + details
            raise ValidationError.from_exception_data(cls.__name__, details) from None
        details += [
            InitErrorDetails(type=config_error("config", message), loc=loc, input=None)
            for loc, message in validated._uncertainty_problems()
        ]
        if details:
            raise ValidationError.from_exception_data(cls.__name__, details)
        return validated

    def _uncertainty_problems(self) -> list[tuple[Loc, str]]:
        """Where the calibration covariance the poses carry, as `run` builds it
        (`transmitter_array`), is no covariance: sums and products of stated values that
        are each finite (``[intrinsic_response]``'s ``M S M^T``) can overflow, and the
        service would then fail at start. Each key's own values are checked where they
        are (`check_stated`, `covariance_matrix`).

        Not with a transmitter id used twice: no array can be built then, and that is
        already reported at the second id (`cross_problems`); the array's refusal was
        reported beside it as an overflow of an uncertainty no transmitter stated."""
        if any(t.rotation is None or t.translation_mm is None for t in self.transmitters):
            return []  # the calibrate command: no array is built from these
        if len({t.id for t in self.transmitters}) < len(self.transmitters):
            return []
        problem = ""
        try:
            with np.errstate(all="ignore"):
                factor = self.transmitter_array().calibration_factor
            if factor is None or np.all(np.isfinite(factor)):
                return []
        except GeometryError as exc:
            problem = f" ({exc})"
        except np.linalg.LinAlgError:  # the square root of a matrix of inf and NaN
            pass
        where: Loc = ("transmitters",)
        if self.intrinsic_response is not None:
            where = ("intrinsic_response", "matrix")
        elif self.extrinsic_covariance is not None:
            where = ("extrinsic_covariance", "matrix")
        return [(where, (
            "with the transmitters' stated uncertainty, the calibration covariance the poses "
            f"carry has elements beyond the largest float {LARGEST_FLOAT:.4g}{problem}"
        ))]  # fmt: skip

    def warnings(self) -> list[str]:
        """Things that are valid but almost certainly not what was meant, one line each."""
        return [
            f"objects[{k}] ({o.name!r}): {o.pose_problem}"
            for k, o in enumerate(self.objects)
            if o.pose_problem is not None
        ] + self._metres_for_millimetres()

    def _metres_for_millimetres(self) -> list[str]:
        """Lengths that read as metres typed where millimetres belong. Each value is
        within its bounds, so nothing refuses it, and the service then ran with a target
        of 0.4 "mm" (every cycle insufficient, "a moving body untracked, a wrong
        calibration?", after 10 s) or transmitters 6 "mm" apart."""
        out: list[str] = []
        for k, o in enumerate(self.objects):
            if len(o.receivers) < 2 or o.pose_problem is not None:
                continue  # its own warning says more
            p = np.array([r.position_mm for r in o.receivers])
            span = float(np.max(np.linalg.norm(p[:, None] - p[None], axis=-1)))
            if span < MIN_OBJECT_SPAN_MM:
                out.append(
                    f"objects[{k}] ({o.name!r}): its receivers span only {span:.3g} mm "
                    f"(under {MIN_OBJECT_SPAN_MM:g} mm): position_mm in metres?"
                )
        placed = [
            (i, np.array(t.translation_mm))
            for i, t in enumerate(self.transmitters)
            if t.translation_mm is not None
        ]
        pairs = [
            (float(np.linalg.norm(a - b)), i, j)
            for n, (i, a) in enumerate(placed)
            for j, b in placed[n + 1 :]
        ]
        close = [pair for pair in pairs if pair[0] < MIN_TRANSMITTER_SPACING_MM]
        if close:
            distance, i, j = min(close)
            ids = self.transmitters[i].id, self.transmitters[j].id
            out.append(
                f"transmitters[{i}] and transmitters[{j}] (ids {ids[0]}, {ids[1]}): "
                f"translation_mm {distance:.3g} mm apart (under {MIN_TRANSMITTER_SPACING_MM:g} "
                f"mm; {len(close)} such pair(s)): in metres, or one copied?"
            )
        return out

    def transmitter_models(self) -> list[Transmitter]:
        """The validated transmitters as `wmps_acq.geometry.Transmitter` objects."""
        return [t.to_geometry() for t in self.transmitters]

    def transmitter_array(self) -> TransmitterArray:
        """The transmitters stacked, with their extrinsics' (and intrinsics') joint
        covariance where ``[extrinsic_covariance]`` states one (the others' own beside
        it)."""
        joint, response = self.extrinsic_covariance, self.intrinsic_response
        return TransmitterArray(
            self.transmitter_models(),
            None if joint is None else (joint.transmitters, joint.matrix),
            6 if joint is None else joint.per_transmitter,
            None if response is None else (response.transmitters, response.matrix),
        )


class ServiceConfig(SetupConfig):
    """The whole service configuration (service contract section 2).

    ``refined_from_calibration``: what the calibration file's refined intrinsics replaced
    of the configuration's own, one line per transmitter (set by the loader; check-config
    prints it: the maker's values, kept in the file, no longer count).
    """

    _refined_notes: tuple[str, ...] = PrivateAttr(default=())

    calibration: str | None = Field(
        None, description="calibration file giving rotation/translation, relative to this file"
    )
    mqtt: MqttConfig = MqttConfig()
    inputs: tuple[InputConfig, ...] = Field(min_length=1)
    processors: tuple[ProcessorConfig, ...] = ()
    solver: SolverConfig = SolverConfig()
    assembler: AssemblerConfig = AssemblerConfig()
    tracking: TrackingConfig = TrackingConfig()

    @field_validator("inputs")
    @classmethod
    def _distinct_inputs(cls, inputs: tuple[InputConfig, ...]) -> tuple[InputConfig, ...]:
        """No two inputs on one port of an address (the second fails at start, "Address
        already in use"): a wildcard address takes its port of every address of its
        family (``[::]`` of IPv4 too, where dual-stack); port 0 lets the OS choose a free
        one for each. No serial port opened twice."""
        serial: dict[str, int] = {}
        udp: list[tuple[int, int, _Listening]] = []
        for k, i in enumerate(inputs):
            if isinstance(i, SerialInputConfig):
                if i.port in serial:
                    raise config_error(
                        "duplicate", f"inputs[{k}] opens {i.port} like inputs[{serial[i.port]}]"
                    )
                serial[i.port] = k
                continue
            host, port = i.host_port
            if port == 0:
                continue
            listening = _listening(host)
            for j, other_port, other in udp:
                if other_port != port or not _clash(listening, other):
                    continue
                first = inputs[j]
                assert isinstance(first, UdpInputConfig)
                if listening == other:
                    raise config_error("duplicate", f"inputs[{k}] binds {i.bind} like inputs[{j}]")
                raise config_error(
                    "duplicate",
                    f"inputs[{k}] binds {i.bind}, a port inputs[{j}] ({first.bind}) takes "
                    f"already: {_wildcard_note(listening, other)}",
                )
            udp.append((k, port, listening))
        return inputs

    @field_validator("processors")
    @classmethod
    def _unique_processors(
        cls, processors: tuple[ProcessorConfig, ...]
    ) -> tuple[ProcessorConfig, ...]:
        check_unique([p.id for p in processors], "processor")
        return processors

    @property
    def solver_processes(self) -> int:
        """Solver worker processes the service runs: ``[solver] workers``, at most one per
        object or point (0: it solves on a thread)."""
        return min(self.solver.workers, max(len(self.objects) + len(self.points), 1))

    @property
    def refined_from_calibration(self) -> tuple[str, ...]:
        return self._refined_notes

    def note_refined(self, notes: Sequence[str]) -> None:
        """Record what the calibration file's refined intrinsics replaced (the loader)."""
        self._refined_notes = tuple(notes)

    def warnings(self) -> list[str]:
        """The setup's warnings, a solver pool larger than there is work to share, and a
        calibration file whose 1-sigmas come without their covariance."""
        out = (
            super().warnings() + self._unlisted_processors() + self._uncorrelated_calibration()
            + self._unabsorbed_intrinsics()
        )
        if self.solver.workers > self.solver_processes:
            out.append(
                f"solver.workers = {self.solver.workers}, but "
                f"{len(self.objects) + len(self.points)} object(s) and point(s) to share: "
                f"{self.solver_processes} worker process(es) will run"
            )
        return out

    def _uncorrelated_calibration(self) -> list[str]:
        """A calibration file (an earlier `calibrate`'s) that states its transmitters'
        1-sigmas but no covariance: taken as uncorrelated, a bundle's 1-sigmas overstate
        the poses' calibration_covariance several-fold (docs/solvers.md)."""
        if self.calibration is None:
            return []
        joint = self.extrinsic_covariance
        covered = set() if joint is None else set(joint.transmitters)
        bare = [
            t.id for t in self.transmitters
            if (t.rotation_std_deg is not None or t.translation_std_mm is not None)
            and t.extrinsic_covariance is None and t.id not in covered
        ]  # fmt: skip
        if not bare:
            return []
        return [
            f"transmitter(s) {bare}: 1-sigmas without their covariance, which the poses take "
            "as uncorrelated; a bundle's are not (an earlier calibrate's file, without "
            f"[extrinsic_covariance] in {self.calibration}?), and so taken they overstate "
            "calibration_covariance several-fold: calibrate again to write the covariance"
        ]

    def _unabsorbed_intrinsics(self) -> list[str]:
        """Intrinsics' 1-sigmas stated beside a calibration file without the response of
        its extrinsics to them (an earlier calibrate's): a bundle that held those
        intrinsics absorbed part of their error, which the poses then cannot carry."""
        joint = self.extrinsic_covariance
        if self.calibration is None or self.intrinsic_response is not None or (
            joint is not None and joint.per_transmitter > 6
        ):
            return []
        stated = [t.id for t in self.transmitters if t.intrinsic_covariance is not None]
        if not stated:
            return []
        return [
            f"transmitter(s) {stated}: intrinsics' 1-sigmas with extrinsics from "
            f"{self.calibration} without [intrinsic_response] (an earlier calibrate's): "
            "taken as independent of the extrinsics that absorbed part of their error, "
            "they understate calibration_covariance several-fold: calibrate again"
        ]

    def _unlisted_processors(self) -> list[str]:
        """Receivers on a processor that ``[[processors]]`` (when given) does not list: valid
        (the table is optional), but where it lists the cell's processors a mistyped id
        leaves a receiver that is never seen."""
        if not self.processors:
            return []
        listed = {p.id for p in self.processors}
        used = [(f"objects[{k}].receivers[{j}]", r.processor)
                for k, o in enumerate(self.objects) for j, r in enumerate(o.receivers)]
        used += [(f"points[{k}]", p.processor) for k, p in enumerate(self.points)]
        return [
            f"{where}: processor {pid} is not in [[processors]] (listed: {sorted(listed)})"
            for where, pid in used
            if pid not in listed
        ]

    def tick_hz(self, processor_id: int, announced_hz: float | None = None) -> float:
        """Tick rate of a processor: configured, else announced (HELLO), else 1e8."""
        for p in self.processors:
            if p.id == processor_id and p.tick_hz is not None:
                return p.tick_hz
        return DEFAULT_TICK_HZ if announced_hz is None else announced_hz
