"""The MQTT payloads of service-contract.md section 3, as pydantic v2 models.

One definition serves both sides: the service builds these models and sends
`to_json()`, a subscriber (``wmps_acq.client``, the monitor, third parties via
the JSON Schema from `payload_schemas()`) validates what it receives against the
same models. Units: mm, degrees and seconds at this interface.

Conventions, written down once:

- ``rotation`` is R in ``P_g = R P_o + T`` (object to global frame, active),
  ``position_mm`` is T.
- ``quaternion_wxyz`` is R as a unit quaternion, scalar first, ``w >= 0``.
- ``omega_phi_kappa_deg`` = [omega, phi, kappa] with
  ``R = Rz(kappa) @ Ry(phi) @ Rx(omega)`` (rotations about the fixed global
  axes), phi in [-90, 90], omega and kappa in (-180, 180]; identical to
  ``scipy.spatial.transform.Rotation.from_euler("xyz", [omega, phi, kappa],
  degrees=True)``. At phi = +-90 deg (gimbal lock) kappa is reported as 0.

Models are frozen, refuse NaN/inf (the service never publishes a guess, and JSON
has no NaN) and ignore unknown fields, because the contract lets the project add
fields and an older subscriber must keep working. Build a pose with
`PosePayload.from_rotation`, which derives the three rotation fields from R so
they cannot disagree.
"""

from __future__ import annotations

import json
import math
import secrets
from pathlib import Path
from typing import Annotated, Any, Literal, Self

import numpy as np
import numpy.typing as npt
from pydantic import AwareDatetime, BaseModel, ConfigDict, Field, JsonValue, field_validator

#: Object and point names (service-contract.md section 2).
NAME_PATTERN = r"^[A-Za-z0-9_-]+$"

#: A receiver as the contract names it: "processor:channel".
RECEIVER_PATTERN = r"^[0-9]+:[0-9]+$"

#: Largest |R^T R - I| element and |det R - 1| accepted in a received rotation.
#: JSON carries doubles exactly (shortest repr round-trips), so a payload built
#: from a proper rotation passes with margin; a corrupted one does not.
ROTATION_TOL = 1e-6

#: Largest deviation of |q| from 1 accepted in a received quaternion.
QUATERNION_TOL = 1e-6

#: cos(phi) below which kappa counts as undetermined (gimbal lock) and is reported
#: as 0; the R rebuilt from the angles then differs from R by less than this.
#: Above it atan2 gives a kappa that, with omega solved for it, reproduces R to
#: rounding, however close phi is to +-90 deg.
GIMBAL_COS = 1e-14

#: JSON Schema dialect written into every generated schema.
SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"

Name = Annotated[str, Field(pattern=NAME_PATTERN, max_length=128)]
RunId = Annotated[str, Field(min_length=1, max_length=64)]
Seq = Annotated[int, Field(ge=0)]
Count = Annotated[int, Field(ge=0)]
NonNeg = Annotated[float, Field(ge=0.0)]
Vec3 = tuple[float, float, float]
Std3 = tuple[NonNeg, NonNeg, NonNeg]
Matrix3 = tuple[Vec3, Vec3, Vec3]
Row6 = tuple[float, float, float, float, float, float]
Matrix6 = tuple[Row6, Row6, Row6, Row6, Row6, Row6]
Quaternion = tuple[float, float, float, float]


def _t_unix_field() -> Any:
    """`t_unix` of pose and point payloads (the same field in both)."""
    return Field(
        default=None,
        description="the instant t describes as UNIX time (s) on the clock of the host running "
        "the service, mapped from the processor clock by its HEARTBEATs' fastest arrivals: "
        "late by the delay every heartbeat has (emission, the network's minimum); absent "
        "until a few heartbeats arrived since start, restart or an unlocked clock, and in "
        "replay",
    )


def new_run_id() -> str:
    """A random run id, chosen once per service start (16 hex digits)."""
    return secrets.token_hex(8)


def _wrap_half_open(angle_deg: float) -> float:
    """Map -180 (which atan2 returns for a -0.0 sine) to 180: the range is (-180, 180]."""
    return angle_deg + 360.0 if angle_deg <= -180.0 else angle_deg


def _quaternion_wxyz(R: list[list[float]]) -> Quaternion:
    """Unit quaternion (w >= 0) of a proper rotation, by Shepperd's method.

    Pure Python because it runs once per published pose: scipy's
    ``Rotation.from_matrix`` costs about 40 us here (it orthonormalises first),
    this about 2 us; the tests hold it equal to scipy's. Shepperd's branch on the
    largest of (trace, r00, r11, r22) keeps the square root away from zero.
    """
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R
    trace = r00 + r11 + r22
    if trace >= max(r00, r11, r22):
        s = 2.0 * math.sqrt(max(1.0 + trace, 0.0))
        w, x, y, z = 0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s
    elif r00 >= r11 and r00 >= r22:
        s = 2.0 * math.sqrt(max(1.0 + r00 - r11 - r22, 0.0))
        w, x, y, z = (r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s
    elif r11 >= r22:
        s = 2.0 * math.sqrt(max(1.0 - r00 + r11 - r22, 0.0))
        w, x, y, z = (r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s
    else:
        s = 2.0 * math.sqrt(max(1.0 - r00 - r11 + r22, 0.0))
        w, x, y, z = (r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    sign = 1.0 if w >= 0.0 else -1.0
    return (sign * w / norm, sign * x / norm, sign * y / norm, sign * z / norm)


def _omega_phi_kappa_deg(R: list[list[float]]) -> Vec3:
    """[omega, phi, kappa] (deg) of R = Rz(kappa) Ry(phi) Rx(omega), contract ranges.

    Closed form rather than ``Rotation.as_euler("xyz")``, which warns at gimbal
    lock (an error under the test suite's warnings policy, noise in a service
    log) and returns -180 where the contract wants 180. phi comes from atan2,
    not asin, so it keeps full precision near +-90 deg. omega is solved from
    ``Rz(kappa)^T R = Ry(phi) Rx(omega)`` (its middle row is [0, cos, -sin]) for
    the kappa already chosen, so the three angles reproduce R to rounding even
    next to gimbal lock, where kappa itself is ill-determined; at the lock
    kappa is reported as 0.
    """
    (r00, r01, r02), (r10, r11, r12), (r20, _, _) = R
    cos_phi = math.hypot(r00, r10)
    phi = math.atan2(-r20, cos_phi)
    kappa = math.atan2(r10, r00) if cos_phi > GIMBAL_COS else 0.0
    ck, sk = math.cos(kappa), math.sin(kappa)
    omega = math.atan2(sk * r02 - ck * r12, ck * r11 - sk * r01)
    return (
        _wrap_half_open(math.degrees(omega)),
        math.degrees(phi),
        _wrap_half_open(math.degrees(kappa)),
    )


def rotation_fields(R_obj2glob: npt.ArrayLike) -> tuple[Quaternion, Vec3]:
    """(quaternion_wxyz with w >= 0, omega_phi_kappa_deg) of a rotation matrix.

    R_obj2glob must be a proper rotation (3x3, orthonormal, det +1), e.g. from
    `wmps_acq.geometry.nearest_rotation`; it is not re-orthonormalised here.
    """
    R = np.asarray(R_obj2glob, dtype=np.float64)
    if R.shape != (3, 3):
        msg = f"a rotation matrix is 3x3, got shape {R.shape}"
        raise ValueError(msg)
    rows: list[list[float]] = R.tolist()
    return _quaternion_wxyz(rows), _omega_phi_kappa_deg(rows)


class _Payload(BaseModel):
    """Common configuration and JSON encoding of every payload."""

    model_config = ConfigDict(frozen=True, allow_inf_nan=False, extra="ignore")

    def to_json(self) -> bytes:
        """UTF-8 JSON as published; absent optional fields are left out."""
        return self.model_dump_json(exclude_none=True).encode()


class PosePayload(_Payload):
    """``{prefix}/objects/{name}/pose``: one determined pose of a rigid object."""

    object: Name = Field(description="object name")
    run_id: RunId = Field(description="random id of this service start")
    seq: Seq = Field(description="per object, +1 for each pose published since start")
    t: float = Field(description="instant described, s on the object's processor clock")
    position_mm: Vec3 = Field(description="T in P_g = R P_o + T, mm")
    rotation: Matrix3 = Field(description="R in P_g = R P_o + T, 3 rows of 3")
    quaternion_wxyz: Quaternion = Field(description="R as a unit quaternion, w >= 0")
    omega_phi_kappa_deg: Vec3 = Field(
        description="R = Rz(kappa) Ry(phi) Rx(omega); phi in [-90, 90], others in (-180, 180]"
    )
    method: str = Field(min_length=1, description="algorithm that produced the pose")
    receivers: tuple[Annotated[str, Field(pattern=RECEIVER_PATTERN)], ...] = Field(
        description='receivers used, "processor:channel"'
    )
    n_planes: Count = Field(description="number of plane equations used")
    rms_residual_mm: NonNeg = Field(description="RMS point-to-plane residual, mm")
    std_position_mm: Std3 = Field(description="1-sigma of position_mm, mm")
    std_rotation_deg: Std3 = Field(description="1-sigma rotation about global x, y, z, deg")
    source: Literal["cycle", "track"] = Field(
        description='"cycle": this cycle alone; "track": fused with earlier cycles'
    )
    covariance: Matrix6 | None = Field(
        default=None,
        description="6x6: rotation about global x, y, z (rad, left perturbation), then mm; "
        "symmetric positive semi-definite",
    )
    velocity_mm_s: Vec3 | None = Field(default=None, description="mm/s, global frame")
    angular_rate_deg_s: Vec3 | None = Field(default=None, description="deg/s, global axes")
    calibration_std_position_mm: Std3 | None = Field(
        default=None,
        description="1-sigma of position_mm from the transmitters' stated calibration "
        "uncertainty, mm: a bias, the same every cycle (not in std_position_mm)",
    )
    calibration_std_rotation_deg: Std3 | None = Field(
        default=None,
        description="1-sigma rotation about global x, y, z from the transmitters' stated "
        "calibration uncertainty, deg",
    )
    calibration_covariance: Matrix6 | None = Field(
        default=None,
        description="6x6 covariance from the transmitters' stated calibration uncertainty, "
        "in covariance's order, symmetric positive semi-definite; add it to covariance for "
        "the whole first-order uncertainty",
    )
    planes_per_receiver: dict[str, dict[str, Count]] | None = Field(
        default=None,
        description='planes used per receiver ("processor:channel") and transmitter id: '
        "1 = one fan, 2 = both fans (2 per revolution; a receiver or transmitter left out "
        "gave none)",
    )
    t_unix: float | None = _t_unix_field()

    @field_validator("rotation")
    @classmethod
    def _is_rotation(cls, R: Matrix3) -> Matrix3:
        # Pure Python (once per published pose): numpy's call overhead made this ~15 us.
        (a, b, c), (d, e, f), (g, h, k) = R
        err = max(
            abs(a * a + d * d + g * g - 1.0), abs(b * b + e * e + h * h - 1.0),
            abs(c * c + f * f + k * k - 1.0), abs(a * b + d * e + g * h),
            abs(a * c + d * f + g * k), abs(b * c + e * f + h * k),
        )  # fmt: skip
        det = a * (e * k - f * h) - b * (d * k - f * g) + c * (d * h - e * g)
        if err > ROTATION_TOL or abs(det - 1.0) > ROTATION_TOL:
            msg = f"not a rotation: max |R^T R - I| = {err:.3g}, det = {det:.9f}"
            raise ValueError(msg)
        return R

    @field_validator("quaternion_wxyz")
    @classmethod
    def _is_unit_quaternion(cls, q: Quaternion) -> Quaternion:
        norm = math.hypot(*q)
        if abs(norm - 1.0) > QUATERNION_TOL:
            msg = f"not a unit quaternion: |q| = {norm:.9f}"
            raise ValueError(msg)
        if q[0] < 0.0:
            msg = f"quaternion w must be >= 0, got {q[0]}"
            raise ValueError(msg)
        return q

    @field_validator("omega_phi_kappa_deg")
    @classmethod
    def _in_contract_ranges(cls, opk: Vec3) -> Vec3:
        omega, phi, kappa = opk
        if not (-180.0 < omega <= 180.0 and -90.0 <= phi <= 90.0 and -180.0 < kappa <= 180.0):
            msg = f"[omega, phi, kappa] = {list(opk)} outside (-180, 180] x [-90, 90] x (-180, 180]"
            raise ValueError(msg)
        return opk

    @classmethod
    def from_rotation(
        cls,
        R_obj2glob: npt.ArrayLike,
        T_glob_mm: npt.ArrayLike,
        *,
        object: str,
        run_id: str,
        seq: int,
        t: float,
        method: str,
        receivers: tuple[str, ...] | list[str],
        n_planes: int,
        rms_residual_mm: float,
        std_position_mm: npt.ArrayLike,
        std_rotation_deg: npt.ArrayLike,
        source: Literal["cycle", "track"],
        covariance: npt.ArrayLike | None = None,
        velocity_mm_s: npt.ArrayLike | None = None,
        angular_rate_deg_s: npt.ArrayLike | None = None,
        planes_per_receiver: dict[str, dict[str, int]] | None = None,
        calibration_covariance: npt.ArrayLike | None = None,
        t_unix: float | None = None,
    ) -> Self:
        """A pose whose rotation, quaternion and angles all come from one R, and whose
        calibration 1-sigmas come from its ``calibration_covariance``.

        Array arguments may be numpy arrays (the solver's output) or sequences.
        """
        R = np.asarray(R_obj2glob, dtype=np.float64)
        quaternion, opk = rotation_fields(R)
        calibration: dict[str, Any] = {}
        if calibration_covariance is not None:
            std = np.array(std_of(calibration_covariance))
            calibration = {
                "calibration_std_position_mm": std[3:].tolist(),
                "calibration_std_rotation_deg": np.degrees(std[:3]).tolist(),
                "calibration_covariance": _floats(calibration_covariance),
            }
        return cls.model_validate(
            {
                "object": object,
                "run_id": run_id,
                "seq": seq,
                "t": float(t),
                "position_mm": _floats(T_glob_mm),
                "rotation": R.tolist(),
                "quaternion_wxyz": quaternion,
                "omega_phi_kappa_deg": opk,
                "method": method,
                "receivers": tuple(receivers),
                "n_planes": n_planes,
                "rms_residual_mm": float(rms_residual_mm),
                "std_position_mm": _floats(std_position_mm),
                "std_rotation_deg": _floats(std_rotation_deg),
                "source": source,
                "covariance": None if covariance is None else _floats(covariance),
                "velocity_mm_s": None if velocity_mm_s is None else _floats(velocity_mm_s),
                "angular_rate_deg_s": (
                    None if angular_rate_deg_s is None else _floats(angular_rate_deg_s)
                ),
                "planes_per_receiver": planes_per_receiver,
                "t_unix": t_unix,
                **calibration,
            }
        )


def std_of(covariance: npt.ArrayLike) -> list[float]:
    """The 1-sigmas of a covariance: the roots of its diagonal (a rounding below 0 is 0)."""
    out: list[float] = np.sqrt(np.maximum(np.diag(np.asarray(covariance)), 0.0)).tolist()
    return out


def _floats(a: npt.ArrayLike) -> Any:
    """Plain nested Python floats (what pydantic validates fastest)."""
    return np.asarray(a, dtype=np.float64).tolist()


class PointPayload(_Payload):
    """``{prefix}/points/{name}``: one located single receiver (probe)."""

    name: Name = Field(description="point name")
    run_id: RunId = Field(description="random id of this service start")
    seq: Seq = Field(description="per point, +1 for each position published since start")
    t: float = Field(description="instant described, s on the processor clock")
    position_mm: Vec3 = Field(description="position in the global frame, mm")
    std_mm: Std3 = Field(description="1-sigma of position_mm, mm")
    n_planes: Count = Field(description="number of plane equations used")
    calibration_std_mm: Std3 | None = Field(
        default=None,
        description="1-sigma of position_mm from the transmitters' stated calibration "
        "uncertainty, mm: a bias, the same every cycle (not in std_mm)",
    )
    t_unix: float | None = _t_unix_field()


class StatusPayload(_Payload):
    """``{prefix}/status`` (retained): online once connected, offline on exit or as last will.

    ``reason`` tells a clean shutdown ("shutdown") from the broker's last will
    ("connection_lost", fixed when the service connected).
    """

    state: Literal["online", "offline"]
    reason: Literal["connected", "shutdown", "connection_lost"]
    run_id: RunId
    version: str = Field(description="wmps-acq version")
    started: AwareDatetime = Field(description="when this service run started (UTC)")
    host: str = Field(description="host name of the machine running the service")
    pid: Annotated[int, Field(ge=0)] = Field(description="process id of the service")
    topic_prefix: str = Field(description="the prefix of every topic of this service")


class PublisherStats(_Payload):
    """Counters of the MQTT publisher, part of the health payload."""

    connected: bool
    published: Count = Field(description="messages accepted by the broker (QoS 1: acked)")
    dropped: Count = Field(description="messages dropped from a full outbox, oldest first")
    rejected: Count = Field(
        0,
        description="messages given up because the broker closed the connection each "
        "time they were sent alone (over its packet size limit)",
    )
    reconnects: Count = Field(description="connections established after the first one")
    publish_errors: Count = Field(description="connections lost or failed attempts")
    outbox_depth: Count = Field(description="messages waiting or in flight")
    own_status_echoed: bool = Field(
        True,
        description="false while the broker has not sent the service's own retained "
        "online status back to it (it subscribes to it): the broker's ACL refuses its "
        "publishes (then every message is dropped, though acknowledged and counted in "
        "published) or its reading them",
    )


class HealthPayload(_Payload):
    """``{prefix}/health``: the service's counters since start. They only grow, but for
    ``lost_frames`` and ``mqtt.dropped`` (what is missing now: a frame that arrives late,
    or a message the broker acknowledges after it was given up, takes its count back)
    and the gauges (``mqtt.outbox_depth``, ``engine.solver_backlog``).

    Per-key dictionaries are keyed by transmitter id / object name / queue name.
    ``inputs`` and ``processors`` hold free-form per-input and per-processor
    statistics (keyed by input name and processor id) whose keys the drivers
    and the assembler own; a processor's counters as an input saw them stand once,
    under ``processors``, then the input's name.
    """

    run_id: RunId
    time: AwareDatetime = Field(description="when this report was composed (UTC)")
    uptime_s: NonNeg
    frames: Count = Field(description="valid WSP/1 frames received")
    crc_errors: Count = Field(description="frames discarded for a bad CRC")
    lost_frames: Count = Field(description="frames missing according to sequence numbers")
    sweeps_per_transmitter: dict[int, Count] = Field(default_factory=dict)
    poses_per_object: dict[str, Count] = Field(default_factory=dict)
    insufficient_cycles_per_object: dict[str, Count] = Field(default_factory=dict)
    queue_drops: dict[str, Count] = Field(
        default_factory=dict, description="messages dropped per bounded queue"
    )
    mqtt: PublisherStats | None = None
    inputs: dict[str, dict[str, JsonValue]] = Field(default_factory=dict)
    processors: dict[str, dict[str, JsonValue]] = Field(default_factory=dict)
    assembler: dict[str, JsonValue] = Field(
        default_factory=dict,
        description=(
            "frame assembler counters (duplicates, late, ...), and per processor pair"
            ' ("p->q") its clock alignment (clock_sync), with the largest latency'
            " difference its lock can resolve (latency_limit_s) and how many locks the"
            " host clock alone decided (host_decided: each a repeat period off if the"
            " latency difference exceeded the limit), and per processor id its clock on the"
            " host's monotonic one from its heartbeats (host_clock: samples, span_s, offset_s,"
            " drift_ppm, delay_spread_s; what t_unix comes from)"
        ),
    )
    engine: dict[str, JsonValue] = Field(
        default_factory=dict,
        description=(
            "pose engine counters (methods, tracking, errors), and per object why its latest"
            " insufficient cycle gave no pose (last_insufficient) and the variance factor of"
            " its recent static fits (variance_factor), and per transmitter id how well its"
            " crossings fit them (transmitter_misfit)"
        ),
    )


#: Every payload model by its schema name (the topic kind it travels on).
PAYLOAD_MODELS: dict[str, type[_Payload]] = {
    "pose": PosePayload,
    "point": PointPayload,
    "status": StatusPayload,
    "health": HealthPayload,
}


def payload_schemas() -> dict[str, dict[str, Any]]:
    """The JSON Schema (draft 2020-12) of every payload, by name."""
    schemas: dict[str, dict[str, Any]] = {}
    for name, model in PAYLOAD_MODELS.items():
        schema = model.model_json_schema(mode="validation")
        schemas[name] = {"$schema": SCHEMA_DIALECT, **schema}
    return schemas


def schema_json(schema: dict[str, Any]) -> str:
    """A schema as written to disk: sorted keys, 2-space indent, final newline."""
    return json.dumps(schema, indent=2, sort_keys=True) + "\n"


def write_schemas(directory: Path) -> list[Path]:
    """Write ``<name>.schema.json`` for every payload into `directory`; return the paths.

    The package ships the output in ``wmps_acq/schemas/`` (a test keeps those
    files equal to what the models generate).
    """
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, schema in payload_schemas().items():
        path = directory / f"{name}.schema.json"
        path.write_text(schema_json(schema), encoding="utf-8")
        paths.append(path)
    return paths


__all__ = [
    "PAYLOAD_MODELS",
    "HealthPayload",
    "PointPayload",
    "PosePayload",
    "PublisherStats",
    "StatusPayload",
    "new_run_id",
    "payload_schemas",
    "rotation_fields",
    "write_schemas",
]
