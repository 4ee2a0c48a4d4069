"""Annotated field types shared by the configuration models.

Each type validates one kind of value and says what is wrong in words an
operator understands (``expected 3 numbers, got 2``), so that the messages
`check-config` prints need no knowledge of pydantic. Geometry checks reuse
`wmps_acq.geometry` (`unit_normal`, `nearest_rotation`): the configuration
accepts exactly what the transmitter model accepts.
"""

from __future__ import annotations

import datetime as dt
import functools
import ipaddress
import math
import numbers
import re
from collections.abc import Callable, Mapping, Sequence
from typing import Annotated, Any, Literal, TypeVar, get_args

import numpy as np
from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    Field,
    TypeAdapter,
    ValidationError,
)
from pydantic_core import InitErrorDetails, PydanticCustomError
from pydantic_core.core_schema import ErrorType

from wmps_acq import payloads
from wmps_acq.errors import GeometryError
from wmps_acq.geometry import FloatArray, covariance_matrix, nearest_rotation, unit_normal

#: A normal or rotation this close to unit length / orthonormal (max element of the
#: change normalising would make) is kept bit for bit: normalising it again would
#: only add rounding noise, and a calibration file must read back exactly.
EXACT_TOLERANCE = 1e-12

_HOSTNAME_LABEL = re.compile(r"^(?!-)[A-Za-z0-9-]{1,63}(?<!-)$")
T = TypeVar("T")


def config_error(kind: str, message: str) -> PydanticCustomError:
    """A validation error whose message is printed as it stands (braces escaped)."""
    return PydanticCustomError(kind, "{detail}", {"detail": message})


def _sequence_of(length: int, what: str) -> Any:
    def check(value: Any) -> Any:
        if isinstance(value, str | bytes) or not isinstance(value, list | tuple):
            raise config_error("vector_type", f"expected a list of {length} {what}, got {value!r}")
        if len(value) != length:
            raise config_error(
                "vector_length", f"expected {length} {what}, got {len(value)}: {list(value)!r}"
            )
        return value

    return BeforeValidator(check)


def _tuples(array: FloatArray) -> Any:
    """Nested tuples of Python floats from an array."""
    if array.ndim == 1:
        return tuple(float(x) for x in array)
    return tuple(_tuples(row) for row in array)


def _geometric(kind: str, check: Callable[[Any], FloatArray]) -> AfterValidator:
    """Validate with a `wmps_acq.geometry` function and keep what it returns.

    The input is kept bit for bit when the function changes it by no more
    than `EXACT_TOLERANCE` (it was already unit / orthonormal).
    """

    def validate(value: Any) -> Any:
        try:
            checked = check(value)
        except GeometryError as exc:
            raise config_error(kind, str(exc)) from None
        if float(np.max(np.abs(checked - np.asarray(value)))) <= EXACT_TOLERANCE:
            return value
        return _tuples(checked)

    return AfterValidator(validate)


def check_unique(ids: Sequence[int], what: str) -> None:
    """Raise a validation error naming the ids that occur more than once."""
    repeated = sorted({i for i in ids if list(ids).count(i) > 1})
    if repeated:
        raise config_error("duplicate", f"duplicate {what} id(s) {repeated}")


def raise_at(title: str, problems: Sequence[tuple[str, str]]) -> None:
    """Raise the problems of one model, each at its own key (no-op when empty).

    For checks that relate several keys of a table, so that the message still
    names the key to change (``mqtt.keyfile``), not only the table.
    """
    raise_located(title, [((k,), m) for k, m in problems])


def raise_located(title: str, problems: Sequence[tuple[tuple[str | int, ...], str]]) -> None:
    """`raise_at` for problems located anywhere in the model (``("transmitters", 1,
    "rotation_std_deg")``): checks across its tables."""
    if problems:
        raise ValidationError.from_exception_data(
            title,
            [
                InitErrorDetails(type=config_error("config", m), loc=loc, input=None)
                for loc, m in problems
            ],
        )


#: pydantic's own error types: an error of one is raised again by its type and context
#: (what `problems.located_messages` makes of it kept); any other is ours (some of ours
#: share a name with one of pydantic's: ``int_type``).
_PYDANTIC_ERRORS = frozenset(get_args(ErrorType))


def _raised_again(exc: ValidationError) -> list[InitErrorDetails]:
    """The errors of ``exc``, to be raised again beside others, each as it was."""
    details = []
    for error in exc.errors():
        loc, given = error["loc"], error["input"]
        if error["type"] in _PYDANTIC_ERRORS:
            detail = InitErrorDetails(type=error["type"], loc=loc, input=given)
            if "ctx" in error:
                detail["ctx"] = error["ctx"]
            again = ValidationError.from_exception_data("", [detail]).errors()[0]
            if again["msg"] == error["msg"]:
                details.append(detail)
                continue
        kind = config_error(error["type"], error["msg"])
        details.append(InitErrorDetails(type=kind, loc=loc, input=given))
    return details


def validated_beside(
    title: str, validate: Callable[[], T], problems: Sequence[tuple[tuple[str | int, ...], str]]
) -> T:
    """``validate()`` (a wrap validator's handler), with ``problems`` (checks across keys,
    found on the raw input: `field_values`) raised beside any error of it.

    pydantic skips a model's ``mode="after"`` validator when any of its fields failed, so a
    check across keys written as one hid its problems behind any other of the table.
    """
    try:
        validated = validate()
    except ValidationError as exc:
        if not problems:
            raise
        details = _raised_again(exc) + [
            InitErrorDetails(type=config_error("config", m), loc=loc, input=None)
            for loc, m in problems
        ]
        raise ValidationError.from_exception_data(title, details) from None
    raise_located(title, problems)
    return validated


@functools.cache
def _field_adapter(model: type[BaseModel], name: str) -> TypeAdapter[Any]:
    """A field of a model on its own: its type with its constraints and validators."""
    info = model.model_fields[name]
    annotation: Any = info.annotation
    if info.metadata:
        annotation = Annotated.__class_getitem__((annotation, *info.metadata))  # type: ignore[attr-defined]
    return TypeAdapter(annotation)


def field_values(model: type[BaseModel], data: Any, names: Sequence[str]) -> dict[str, Any]:
    """The fields ``names`` of ``model`` in raw ``data`` that validate on their own, as they
    validate (environment text parsed); one not given has its default. A malformed one is
    left out (its own error says what is wrong), as is everything of ``data`` that is no
    table; an instance of ``model`` (constructed in code) gives its own values."""
    if isinstance(data, model):
        return {name: getattr(data, name) for name in names}
    if not isinstance(data, Mapping):
        return {}
    values: dict[str, Any] = {}
    for name in names:
        info = model.model_fields[name]
        if name not in data:
            if not info.is_required():
                values[name] = info.get_default(call_default_factory=True)
            continue
        try:
            values[name] = _field_adapter(model, name).validate_python(data[name])
        except ValidationError:
            continue
    return values


class EnvText(str):
    """The text of a ``WMPS_`` environment variable, to be parsed as the key's type.

    A TOML file (and a JSON value in the environment) has typed values, so a
    quoted number there is a mistake and is refused. An environment variable
    has only text: `load_config` marks each variable's value with this type,
    and the scalar types below parse it (``"1883"``, ``"false"``) as pydantic's
    lax mode does. pydantic turns it into a plain `str` in `str` fields.
    """

    __slots__ = ()


def shown(value: Any, keep: int = 60) -> str:
    """A value as the operator wrote it, for "expected ..., got <this>": TOML's true and
    false, strings said to be strings (environment text as it is: all of it is text),
    tables and lists said to be those, dates as TOML writes them; at most about ``keep``
    characters of it."""

    def cut(text: str) -> str:
        return text if len(text) <= keep else text[:keep] + "..."

    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, EnvText):
        return cut(repr(str(value)))
    if isinstance(value, str):
        return "the string " + cut(repr(value))
    if isinstance(value, Mapping):
        return "a table " + cut(repr(dict(value)))
    if isinstance(value, list | tuple):
        return "a list " + cut(repr(list(value)))
    if isinstance(value, dt.datetime):
        return "the date-time " + value.isoformat()
    if isinstance(value, dt.date | dt.time):
        return f"the {type(value).__name__} {value.isoformat()}"
    return cut(repr(value))


def _typed(kind: str, what: str, accepts: Callable[[Any], bool]) -> BeforeValidator:
    """Refuse a value that is not of the key's type, unless it is environment text.

    pydantic's lax mode (kept for `EnvText`) would take ``"1883"`` or
    ``1883.0`` for an integer and ``"no"`` for a flag; in a file each is a
    wrong type (service contract section 1), so it is refused here first.
    """

    def check(value: Any) -> Any:
        if isinstance(value, EnvText) or accepts(value):
            return value
        raise config_error(kind, f"expected {what}, got {shown(value)}")

    return BeforeValidator(check)


def _is_integer(value: Any) -> bool:
    # bool is an int to Python, never to TOML; numbers.Integral also admits numpy ints.
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    # An integer is a number (delta_d_mm = 2); true/false and strings are not.
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


#: A finite number (an int is taken as a float; true/false and strings are not numbers).
Real = Annotated[float, _typed("number_type", "a number", _is_number), Field(allow_inf_nan=False)]
#: An integer (not a float, even 1.0; not true/false or a string).
Integer = Annotated[int, _typed("int_type", "an integer", _is_integer)]
#: true or false (not a number or a string; environment text such as "false" is parsed).
Flag = Annotated[bool, _typed("bool_type", "true or false", lambda v: isinstance(v, bool))]
#: A TOML date-time or date (``created = 2026-12-12T06:30:00Z``), not a number or a string
#: (pydantic's lax mode reads ``5`` as 1970-01-01T00:00:05 and ``"2026-12-12"`` as a date).
Timestamp = Annotated[
    dt.datetime | dt.date,
    _typed("datetime_type", "a TOML date-time", lambda v: isinstance(v, dt.date)),
]


def _number_or_auto(value: Any) -> Any:
    """``"auto"`` as it is, anything else a finite number >= 0 (ppm), with one message."""
    if value == "auto":
        return value
    number = value
    if isinstance(value, EnvText):
        try:
            number = float(value)
        except ValueError:
            number = None
    if not _is_number(number) or not 0.0 <= number < float("inf"):
        raise config_error(
            "number_or_auto", f'expected a number >= 0 or "auto", got {shown(value)}'
        )
    return float(number)


#: A finite number >= 0, or "auto" (the service measures it).
NonNegativeOrAuto = Annotated[float | Literal["auto"], BeforeValidator(_number_or_auto)]

#: Three finite numbers (a position, translation or normal before normalisation).
Vector3 = Annotated[tuple[Real, Real, Real], _sequence_of(3, "numbers")]
#: A laser-plane normal: normalised on load, never re-oriented; not within 1e-3 of z.
Normal = Annotated[Vector3, _geometric("normal", unit_normal)]
#: A rotation matrix, 3 rows of 3, projected onto the nearest rotation (printed
#: values are rounded); det <= 0 or R^T R - I beyond 1e-2 is an error.
Rotation = Annotated[
    tuple[Vector3, Vector3, Vector3],
    _sequence_of(3, "rows"),
    _geometric("rotation", nearest_rotation),
]
#: Three non-negative numbers (1-sigma uncertainties).
Std3 = Annotated[
    tuple[
        Annotated[Real, Field(ge=0)],
        Annotated[Real, Field(ge=0)],
        Annotated[Real, Field(ge=0)],
    ],
    _sequence_of(3, "numbers"),
]
_Row6 = Annotated[tuple[Real, Real, Real, Real, Real, Real], _sequence_of(6, "numbers")]
#: A 6x6 covariance (rotation about x, y, z in rad, then translation in mm), 6 rows of 6:
#: symmetric and positive semi-definite to the rounding of printed values.
Covariance6 = Annotated[
    tuple[_Row6, _Row6, _Row6, _Row6, _Row6, _Row6],
    _sequence_of(6, "rows"),
    _geometric("covariance", covariance_matrix),
]
#: An object or point name: the very type the pose and point payloads carry it as
#: ([A-Za-z0-9_-], at most 128 characters; it is also a topic level), so that a name
#: the configuration accepts can always be published.
Name = payloads.Name
#: An 8-bit id as WSP/1 carries it (transmitter id, channel).
Id8 = Annotated[Integer, Field(ge=0, le=255)]
#: A 16-bit processor id as WSP/1 carries it.
Id16 = Annotated[Integer, Field(ge=0, le=65535)]
#: A strictly positive, finite number.
Positive = Annotated[Real, Field(gt=0)]


# Plausibility bounds: values that pass every type check but that no wMPS cell has. A
# cell spans tens of metres, a transmitter head a few decimetres, and rotary-laser
# transmitters spin at 20-50 revolutions per second; far beyond these a value is a slip
# (a unit, a digit, a calibration that diverged), and the solvers would take it as stated
# (1e10 mm gave a pose 1e10 mm from the truth; 1e300 a singular matrix in every cycle).
# The bounds are generous (a factor 20 or more beyond any cell) so that no real setup
# meets them.

#: The largest distance (mm) from the global origin of a transmitter or a receiver: 1 km,
#: the working volume of any wMPS/iGPS cell (tens of metres) many times over.
WORKING_RANGE_MM = 1_000_000.0
#: The largest |delta_d| (mm): the second fan's offset lies within the transmitter head
#: (millimetres in practice; a head is a few decimetres across).
DELTA_D_RANGE_MM = 1000.0
#: The spin rates (rpm) a rotary-laser transmitter can have: 1 to 1000 revolutions per
#: second, about the 20-50 of wMPS/iGPS transmitters (a rate in revolutions per second
#: typed as rpm, 30 for 1800, is below it).
SPEED_RANGE_RPM = (60.0, 60_000.0)
#: The smallest angle (deg) between a transmitter's two fan planes: parallel fans measure
#: no elevation, and nearly parallel ones multiply its noise by 1 / sin(angle) (11.5 at
#: 5 deg; built transmitters' fans are some 60-90 deg apart): ``n2 = n1`` copied by mistake.
MIN_FAN_ANGLE_DEG = 5.0
#: The smallest elevation gain of a transmitter's fans, ``|tan(tilt1) - tan(tilt2)|``
#: (tilt: a fan normal's angle out of the plane perpendicular to the spin axis, signed by
#: the fan's side): a receiver's elevation changes the time between the two crossings by
#: this many radians of scan angle per radian, at the horizon. Fans both parallel to the
#: spin axis (vertical fans) or tilted alike measure no elevation however far apart they
#: are; the seed paper's have 2.25, vertical fans tilted +-30 deg 1.15. At 0.1 a
#: receiver's elevation is ~14x noisier than its azimuth.
MIN_ELEVATION_GAIN = 0.1


def _within_range(value: tuple[float, float, float]) -> tuple[float, float, float]:
    distance = math.hypot(*value)  # without overflow: 1e300 is 1e300, not inf
    if not distance <= WORKING_RANGE_MM:
        raise config_error(
            "implausible",
            f"{distance:.4g} mm from the origin: beyond {WORKING_RANGE_MM / 1e6:g} km, no "
            "wMPS cell is so large (a unit or a digit wrong, or a calibration that diverged?)",
        )
    return value


def _delta_d(value: float) -> float:
    if not abs(value) <= DELTA_D_RANGE_MM:
        raise config_error(
            "implausible",
            f"{value:.4g} mm: the fans' offset lies within the transmitter head, "
            f"|delta_d_mm| <= {DELTA_D_RANGE_MM:g} mm (a unit or a digit wrong?)",
        )
    return value


def _speed(value: float) -> float:
    low, high = SPEED_RANGE_RPM
    if not low <= value <= high:
        hint = f" (rev/s given for rpm? {value:g} rev/s is {value * 60:g} rpm)" if (
            value < low and value * 60.0 >= low
        ) else ""
        raise config_error(
            "implausible",
            f"{value:g} rpm: a rotary-laser transmitter spins at {low:g}..{high:g} rpm "
            f"(1..1000 revolutions per second){hint}",
        )
    return value


#: A point of the cell (mm): three finite numbers within `WORKING_RANGE_MM` of the origin.
Position = Annotated[Vector3, AfterValidator(_within_range)]
#: A transmitter's fan offset (mm), within `DELTA_D_RANGE_MM`.
DeltaD = Annotated[Real, AfterValidator(_delta_d)]
#: A transmitter's nominal spin rate (rpm), within `SPEED_RANGE_RPM`.
SpinRate = Annotated[Positive, AfterValidator(_speed)]


def fan_problems(n1: Sequence[float], n2: Sequence[float]) -> list[tuple[str, str]]:
    """Why the two fan normals make no transmitter, as (key, problem) pairs: a fan within
    `MIN_FAN_ANGLE_DEG` of perpendicular to the spin axis (it sweeps nothing, or only a
    thin band about the horizon), their planes within it of parallel (either
    orientation), or an elevation gain below `MIN_ELEVATION_GAIN`."""
    a, b = (unit_normal(n) for n in (n1, n2))
    out: list[tuple[str, str]] = []
    for key, n in (("n1", a), ("n2", b)):
        off_axis = float(np.degrees(np.arcsin(min(float(np.hypot(n[0], n[1])), 1.0))))
        if off_axis < MIN_FAN_ANGLE_DEG:
            out.append((key, (
                f"the normal is {off_axis:.3g} deg from the spin axis (z), at least "
                f"{MIN_FAN_ANGLE_DEG:g} needed: a fan perpendicular to the spin axis sweeps "
                "no receiver (a normal given in another frame?)"
            )))  # fmt: skip
    if out:
        return out
    angle = float(np.degrees(np.arcsin(min(float(np.linalg.norm(np.cross(a, b))), 1.0))))
    if angle < MIN_FAN_ANGLE_DEG:
        return [("n2", (
            f"the fan planes of n1 and n2 are {angle:.3g} deg from parallel, at least "
            f"{MIN_FAN_ANGLE_DEG:g} needed: parallel fans measure no elevation (n2 copied "
            "from n1?)"
        ))]  # fmt: skip
    gain = abs(a[2] / np.hypot(a[0], a[1]) - b[2] / np.hypot(b[0], b[1]))
    if gain < MIN_ELEVATION_GAIN:
        return [("n2", (
            f"the fans' elevation gain |tan(tilt1) - tan(tilt2)| is {gain:.3g}, at least "
            f"{MIN_ELEVATION_GAIN:g} needed: fans parallel to the spin axis, or tilted "
            "alike, measure no elevation (tilts of n1, n2: "
            f"{np.degrees(np.arcsin(a[2])):.3g}, {np.degrees(np.arcsin(b[2])):.3g} deg)"
        ))]  # fmt: skip
    return []


def check_host(host: str) -> str:
    """An IPv4/IPv6 literal or an RFC 1123 host name; returns it unchanged."""
    try:
        ipaddress.ip_address(host)
    except ValueError:
        labels = host.rstrip(".").split(".")
        if not host or not all(_HOSTNAME_LABEL.match(label) for label in labels):
            raise config_error(
                "host", f"{host!r} is neither an IP address nor a host name"
            ) from None
    return host


def check_allowed_source(value: str) -> str:
    """An IP address, or ``ip:port`` / ``[ipv6]:port``; returns it unchanged.

    Host names are refused: the UDP driver compares each datagram's source address,
    and a name resolved once at start would go stale with a processor's DHCP lease.
    """
    try:
        ipaddress.ip_address(value)
        return value
    except ValueError:
        pass
    problem = config_error(
        "allowed_source",
        f"expected an IP address, ip:port or [ipv6]:port, got {value!r} "
        "(host names are not resolved)",
    )
    try:
        host, _ = split_host_port(value)
        ipaddress.ip_address(host)
    except (PydanticCustomError, ValueError):
        raise problem from None
    return value


def split_host_port(value: str) -> tuple[str, int]:
    """``host:port`` or ``[ipv6]:port`` -> (host, port); port 0 lets the OS choose."""
    host, sep, port_text = value.rpartition(":")
    if not sep or not host:
        raise config_error("bind", f"expected host:port (e.g. 0.0.0.0:5005), got {value!r}")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    elif ":" in host:
        raise config_error("bind", f"an IPv6 address needs brackets, e.g. [::]:5005, got {value!r}")
    if not port_text.isdigit() or not 0 <= int(port_text) <= 65535:
        raise config_error(
            "bind", f"port must be an integer 0..65535, got {port_text!r} in {value!r}"
        )
    return check_host(host), int(port_text)


def _check_bind(value: str) -> str:
    split_host_port(value)
    return value


#: MQTT's longest string (a topic, a client id): 65535 bytes of UTF-8.
MQTT_STRING_BYTES = 65535
#: The longest a topic of the service is beyond its prefix: ``{prefix}/objects/{name}/pose``
#: (`wmps_acq.publish.topics.Topics.pose`) with a name of 128 characters (`Name`: ASCII).
TOPIC_BEYOND_PREFIX_BYTES = len("/objects/") + 128 + len("/pose")
#: The longest client id derived from the prefix beyond it (`MqttConfig.effective_client_id`:
#: ``wmps-acq-``, then ``-`` and 8 hex digits), and what `replay` appends to a client id.
CLIENT_ID_BEYOND_PREFIX_BYTES = len("wmps-acq-") + len("-01234567")
REPLAY_CLIENT_SUFFIX = "-replay"
#: The longest topic prefix and client id: what MQTT takes less what is added to them.
TOPIC_PREFIX_BYTES = MQTT_STRING_BYTES - max(
    TOPIC_BEYOND_PREFIX_BYTES, CLIENT_ID_BEYOND_PREFIX_BYTES + len(REPLAY_CLIENT_SUFFIX)
)
CLIENT_ID_BYTES = MQTT_STRING_BYTES - len(REPLAY_CLIENT_SUFFIX)


def _mqtt_string_problem(value: str, limit: int, why: str) -> str | None:
    """What keeps ``value`` from being an MQTT string of at most ``limit`` bytes (``why``:
    what the rest of MQTT's 65535 is kept for), or None."""
    if "\x00" in value:
        return "must not contain a NUL character"
    try:
        size = len(value.encode("utf-8"))
    except UnicodeEncodeError:  # a lone surrogate (an environment variable not UTF-8)
        return "must be UTF-8 text"
    if size > limit:
        return f"is {size} bytes of UTF-8: at most {limit} ({why})"
    return None


def _check_client_id(value: str) -> str:
    why = f"MQTT's {MQTT_STRING_BYTES}, less replay's {REPLAY_CLIENT_SUFFIX!r}"
    problem = _mqtt_string_problem(value, CLIENT_ID_BYTES, why)
    if problem:
        raise config_error("client_id", f"{_shortened(value)} {problem}")
    return value


def _shortened(value: str, keep: int = 40) -> str:
    """``repr(value)``, of its first ``keep`` characters where it is longer."""
    return repr(value) if len(value) <= keep else repr(value[:keep]) + "..."


def _check_topic_prefix(value: str) -> str:
    problem = None
    if not value:
        problem = "must not be empty"
    elif "+" in value or "#" in value:
        problem = "must not contain the MQTT wildcards + or #"
    elif value.startswith("/") or value.endswith("/"):
        problem = "must not start or end with /"
    elif "" in value.split("/"):
        problem = "must not contain an empty level (//)"
    else:
        problem = _mqtt_string_problem(
            value, TOPIC_PREFIX_BYTES, f"MQTT's {MQTT_STRING_BYTES} for a topic, less "
            f"{TOPIC_BEYOND_PREFIX_BYTES} for /objects/<name>/pose, a name of 128 characters"
        )  # fmt: skip
    if problem:
        raise config_error("topic_prefix", f"{_shortened(value)} {problem}")
    return value


#: ``host:port`` to listen on.
BindAddress = Annotated[str, AfterValidator(_check_bind)]
#: A host name or IP address.
Host = Annotated[str, AfterValidator(check_host)]
#: A source `[[inputs]]` of kind udp accepts datagrams from: an address, or address:port.
AllowedSource = Annotated[str, AfterValidator(check_allowed_source)]
#: One or more MQTT topic levels without wildcards or a leading/trailing slash, short enough
#: for every topic under it (and the client id derived from it).
TopicPrefix = Annotated[str, AfterValidator(_check_topic_prefix)]
#: An MQTT client id, short enough for MQTT (and replay's, derived from it).
ClientId = Annotated[str, AfterValidator(_check_client_id)]
