"""Payload models against the contract (service-contract.md section 3) and scipy."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import given
from hypothesis import strategies as st
from pydantic import ValidationError
from scipy.spatial.transform import Rotation

import wmps_acq
from wmps_acq.engine.cycle_planes import PlaneDiscards
from wmps_acq.engine.pose_engine import CycleResult
from wmps_acq.payloads import (
    HealthPayload,
    PointPayload,
    PosePayload,
    PublisherStats,
    StatusPayload,
    new_run_id,
    payload_schemas,
    rotation_fields,
    schema_json,
)
from wmps_acq.service.payload_builder import PayloadBuilder
from wmps_acq.solvers.result import make_pose as make_solution

#: The pose fields the contract calls required, copied from its table.
CONTRACT_POSE_FIELDS = {
    "object",
    "run_id",
    "seq",
    "t",
    "position_mm",
    "rotation",
    "quaternion_wxyz",
    "omega_phi_kappa_deg",
    "method",
    "receivers",
    "n_planes",
    "rms_residual_mm",
    "std_position_mm",
    "std_rotation_deg",
    "source",
}
CONTRACT_POINT_FIELDS = {"name", "run_id", "seq", "t", "position_mm", "std_mm", "n_planes"}

SCHEMA_DIR = Path(wmps_acq.__file__).parent / "schemas"


def make_pose(R: npt.ArrayLike, **overrides: Any) -> PosePayload:
    """A plausible pose built from R (fields as a solver would fill them)."""
    fields: dict[str, Any] = {
        "object": "target",
        "run_id": "0123456789abcdef",
        "seq": 7,
        "t": 12.345678,
        "method": "six_point",
        "receivers": ["1:1", "1:2", "2:10"],
        "n_planes": 12,
        "rms_residual_mm": 0.0123,
        "std_position_mm": [0.01, 0.02, 0.03],
        "std_rotation_deg": [0.001, 0.002, 0.003],
        "source": "cycle",
    }
    fields.update(overrides)
    return PosePayload.from_rotation(R, [-702.5, 2951.4, -17.6], **fields)


def euler_matrix(omega: float, phi: float, kappa: float) -> npt.NDArray[np.float64]:
    """Rz(kappa) Ry(phi) Rx(omega) multiplied out by hand (degrees), independent of scipy."""
    o, p, k = np.radians([omega, phi, kappa])
    Rx = np.array([[1, 0, 0], [0, np.cos(o), -np.sin(o)], [0, np.sin(o), np.cos(o)]])
    Ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    Rz = np.array([[np.cos(k), -np.sin(k), 0], [np.sin(k), np.cos(k), 0], [0, 0, 1]])
    R: npt.NDArray[np.float64] = Rz @ Ry @ Rx
    return R


unit_quaternions = st.tuples(*[st.floats(-1.0, 1.0)] * 4).filter(lambda q: math.hypot(*q) > 1e-3)


@given(unit_quaternions)
def test_rotation_fields_agree_with_scipy_for_any_rotation(q_xyzw: tuple[float, ...]) -> None:
    R = Rotation.from_quat(q_xyzw).as_matrix()
    quaternion, opk = rotation_fields(R)
    omega, phi, kappa = opk
    assert quaternion[0] >= 0.0
    q_ref = Rotation.from_matrix(R).as_quat(scalar_first=True)
    sign = 1.0 if np.dot(quaternion, q_ref) >= 0.0 else -1.0  # w = 0: both signs are valid
    np.testing.assert_allclose(quaternion, sign * q_ref, atol=1e-12)
    assert -90.0 <= phi <= 90.0
    assert -180.0 < omega <= 180.0
    assert -180.0 < kappa <= 180.0
    np.testing.assert_allclose(
        Rotation.from_euler("xyz", opk, degrees=True).as_matrix(), R, atol=1e-12
    )


def test_rotation_fields_hand_computed_quarter_turn_about_z() -> None:
    R = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    quaternion, opk = rotation_fields(R)
    half = math.sqrt(0.5)
    np.testing.assert_allclose(quaternion, [half, 0.0, 0.0, half], atol=1e-15)
    np.testing.assert_allclose(opk, [0.0, 0.0, 90.0], atol=1e-12)


@pytest.mark.parametrize(
    ("omega", "phi", "kappa"),
    [
        (10.0, 20.0, 30.0),
        (-170.0, -89.5, 179.0),
        (180.0, 0.0, 0.0),  # a half turn about x: w = 0 exactly
        (0.0, 0.0, 180.0),  # kappa must read 180, not -180
        (180.0, 0.0, 180.0),
        (-45.0, 30.0, -120.0),
    ],
)
def test_omega_phi_kappa_recovers_the_angles_that_built_r(
    omega: float, phi: float, kappa: float
) -> None:
    _, opk = rotation_fields(euler_matrix(omega, phi, kappa))
    np.testing.assert_allclose(opk, [omega, phi, kappa], atol=1e-9)


@pytest.mark.parametrize("phi", [90.0, -90.0])
def test_gimbal_lock_reports_kappa_zero_and_still_reproduces_r(phi: float) -> None:
    R = euler_matrix(25.0, phi, 40.0)
    _, (omega, phi_out, kappa) = rotation_fields(R)
    assert phi_out == pytest.approx(phi, abs=1e-9)
    assert kappa == 0.0
    np.testing.assert_allclose(euler_matrix(omega, phi_out, kappa), R, atol=1e-12)


def test_rotation_fields_rejects_wrong_shape() -> None:
    with pytest.raises(ValueError, match="3x3"):
        rotation_fields(np.eye(4))


def test_pose_round_trips_through_json_with_every_contract_field() -> None:
    R = Rotation.from_euler("xyz", [3.0, -4.0, 120.0], degrees=True).as_matrix()
    pose = make_pose(
        R,
        covariance=np.diag([1e-8, 2e-8, 3e-8, 1e-4, 2e-4, 3e-4]),
        velocity_mm_s=[1.0, -2.0, 0.5],
        angular_rate_deg_s=[0.0, 0.1, -0.2],
    )
    decoded = json.loads(pose.to_json())
    assert decoded.keys() >= CONTRACT_POSE_FIELDS
    assert PosePayload.model_validate_json(pose.to_json()) == pose
    np.testing.assert_array_equal(decoded["rotation"], R)  # JSON keeps doubles exactly
    assert decoded["covariance"][3][3] == 1e-4


def test_optional_pose_fields_are_left_out_when_absent() -> None:
    decoded = json.loads(make_pose(np.eye(3)).to_json())
    assert decoded.keys() == CONTRACT_POSE_FIELDS


@pytest.mark.parametrize(
    ("field", "value", "problem"),
    [
        ("quaternion_wxyz", (-0.5, 0.5, 0.5, 0.5), "w must be >= 0"),
        ("quaternion_wxyz", (0.9, 0.0, 0.0, 0.0), "unit quaternion"),
        ("omega_phi_kappa_deg", (-180.0, 0.0, 0.0), "outside"),
        ("omega_phi_kappa_deg", (0.0, 90.5, 0.0), "outside"),
        ("rotation", ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, -1.0)), "not a rotation"),
        # a shear: det 1, so only the orthogonality test refuses it
        ("rotation", ((1.0, 0.01, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)), "not a rotation"),
        ("position_mm", (float("nan"), 0.0, 0.0), "finite"),
        ("receivers", ("1-1",), "pattern"),
        ("object", "bad name", "pattern"),
        ("std_position_mm", (-0.1, 0.0, 0.0), "greater than or equal"),
        ("source", "guess", "cycle"),
    ],
)
def test_pose_validation_rejects_what_the_contract_forbids(
    field: str, value: object, problem: str
) -> None:
    data = make_pose(np.eye(3)).model_dump()
    data[field] = value
    with pytest.raises(ValidationError, match=problem):
        PosePayload.model_validate(data)


def test_unknown_fields_are_ignored_so_old_subscribers_keep_working() -> None:
    data = json.loads(make_pose(np.eye(3)).to_json())
    data["added_in_a_later_version"] = 1
    assert PosePayload.model_validate(data) == make_pose(np.eye(3))


def sample_payloads() -> dict[str, Any]:
    """One realistic instance of every payload, by schema name."""
    started = datetime(2026, 12, 12, 6, 0, tzinfo=UTC)
    return {
        "pose": make_pose(Rotation.from_euler("z", 33.0, degrees=True).as_matrix()),
        "point": PointPayload(
            name="probe1",
            run_id="r1",
            seq=0,
            t=1.25,
            position_mm=(1.0, 2.0, 3.0),
            std_mm=(0.01, 0.01, 0.02),
            n_planes=6,
        ),
        "status": StatusPayload(
            state="online",
            reason="connected",
            run_id="r1",
            version="0.1.0",
            started=started,
            host="cell-pc",
            pid=1234,
            topic_prefix="wmps/cell1",
        ),
        "health": HealthPayload(
            run_id="r1",
            time=started,
            uptime_s=5.0,
            frames=1000,
            crc_errors=2,
            lost_frames=1,
            sweeps_per_transmitter={1: 500, 2: 480},
            poses_per_object={"target": 99},
            insufficient_cycles_per_object={"target": 1},
            queue_drops={"outbox": 0},
            mqtt=PublisherStats(
                connected=True,
                published=99,
                dropped=0,
                reconnects=0,
                publish_errors=0,
                outbox_depth=0,
            ),
            inputs={"udp:0.0.0.0:5005": {"datagrams": 1000, "rcvbuf": 425984}},
            processors={"1": {"tick_hz": 100_000_000, "clock_locked": True}},
        ),
    }


@pytest.mark.parametrize("name", ["pose", "point", "status", "health"])
def test_every_payload_round_trips(name: str) -> None:
    payload = sample_payloads()[name]
    assert type(payload).model_validate_json(payload.to_json()) == payload


def test_point_payload_has_exactly_the_contract_fields() -> None:
    assert json.loads(sample_payloads()["point"].to_json()).keys() == CONTRACT_POINT_FIELDS


def test_status_needs_a_timezone_aware_start_time() -> None:
    data = json.loads(sample_payloads()["status"].to_json())
    data["started"] = "2026-12-12T06:00:00"
    with pytest.raises(ValidationError, match="timezone"):
        StatusPayload.model_validate(data)


def test_pose_schema_requires_every_contract_field() -> None:
    schema = payload_schemas()["pose"]
    assert set(schema["required"]) == CONTRACT_POSE_FIELDS
    assert {"covariance", "velocity_mm_s", "angular_rate_deg_s"} <= schema["properties"].keys()
    assert "t_unix" in schema["properties"].keys() & payload_schemas()["point"]["properties"].keys()


@pytest.mark.parametrize("directory", [SCHEMA_DIR, Path(__file__).parents[1] / "docs" / "schemas"])
def test_shipped_schema_files_match_the_models(directory: Path) -> None:
    """In the package (for code) and in docs/schemas (for readers), both current."""
    for name, schema in payload_schemas().items():
        path = directory / f"{name}.schema.json"
        assert path.read_text(encoding="utf-8") == schema_json(schema), (
            f"{path} is stale: regenerate with wmps_acq.payloads.write_schemas"
        )


def system_python_with_jsonschema() -> str | None:
    """The system interpreter, if it has jsonschema (the venv does not, by design)."""
    for candidate in ("/usr/bin/python3", shutil.which("python3")):
        if candidate and candidate != sys.executable:
            probe = subprocess.run(
                [candidate, "-c", "import jsonschema"], capture_output=True, check=False
            )
            if probe.returncode == 0:
                return candidate
    return None


JSONSCHEMA_CHECK = """
import json, sys
import jsonschema
cases = json.load(sys.stdin)
for name, (schema, instance, valid) in cases.items():
    cls = jsonschema.validators.validator_for(schema)
    cls.check_schema(schema)
    errors = list(cls(schema).iter_errors(instance))
    if bool(errors) == valid:
        print(name, "valid" if valid else "invalid", "expected, got", errors)
        sys.exit(1)
print("ok")
"""


def test_json_schemas_accept_real_payloads_and_reject_broken_ones() -> None:
    """Checked by jsonschema itself, run in the system Python (not a venv dependency)."""
    python = system_python_with_jsonschema()
    if python is None:
        pytest.skip("no interpreter with jsonschema available")
    schemas = payload_schemas()
    cases: dict[str, tuple[dict[str, Any], Any, bool]] = {}
    for name, payload in sample_payloads().items():
        instance = json.loads(payload.to_json())
        cases[name] = (schemas[name], instance, True)
        broken = dict(instance)
        broken.pop(next(iter(schemas[name]["required"])))
        cases[f"{name}-missing-field"] = (schemas[name], broken, False)
    result = subprocess.run(
        [python, "-c", JSONSCHEMA_CHECK],
        input=json.dumps(cases),
        capture_output=True,
        text=True,
        check=False,
        timeout=30,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert result.stdout.strip() == "ok"


def test_run_ids_are_random_and_short() -> None:
    ids = {new_run_id() for _ in range(100)}
    assert len(ids) == 100
    assert all(len(i) == 16 for i in ids)


def test_builder_names_and_sorts_the_visibility() -> None:
    """planes_per_receiver by receiver name and decimal transmitter id (memoised by the
    builder), both in ascending index order, as a validated payload carries it."""
    R = Rotation.from_rotvec([0.1, -0.2, 0.3]).as_matrix()
    solution = make_solution(
        "all_planes", R, np.array([1.0, 2.0, 3.0]), np.eye(6) * 1e-6, np.full(5, 0.01),
        (0, 2), np.arange(5), 1.5,
    )
    visibility = {2: {17: 2, 3: 1}, 0: {300: 1, 3: 2}}
    result = CycleResult("target", 0, solution, PlaneDiscards(), planes_per_receiver=visibility)
    builder = PayloadBuilder("run1", {"target": ("1:1", "1:2", "1:3")})
    assert builder.pose(result) is not None
    payload = builder.pose(result)  # the second time with the memoised names
    assert payload is not None
    validated = PosePayload.model_validate(payload.model_dump())
    assert payload == validated
    assert payload.to_json() == validated.to_json()
    assert payload.planes_per_receiver == {"1:1": {"3": 2, "300": 1}, "1:3": {"3": 1, "17": 2}}
    assert json.loads(payload.to_json())["planes_per_receiver"] == payload.planes_per_receiver
    assert [list(v) for v in payload.planes_per_receiver.values()] == [["3", "300"], ["3", "17"]]


def test_builder_renders_a_changed_visibility_anew() -> None:
    """Each pose renders its own cycle's visibility: after the same one again, another
    object's, a fan lost or a receiver occluded, no payload carries an earlier cycle's
    counts (what any reuse of a rendering across cycles would have to keep true)."""
    R = Rotation.from_rotvec([0.1, -0.2, 0.3]).as_matrix()
    solution = make_solution(
        "all_planes", R, np.array([1.0, 2.0, 3.0]), np.eye(6) * 1e-6, np.full(5, 0.01),
        (0, 2), np.arange(5), 1.5,
    )
    builder = PayloadBuilder("run1", {"a": ("1:1", "1:2", "1:3"), "b": ("2:1", "2:2", "2:3")})
    seen = [
        ("a", {0: {3: 2}, 2: {17: 2}}, {"1:1": {"3": 2}, "1:3": {"17": 2}}),
        ("a", {0: {3: 2}, 2: {17: 2}}, {"1:1": {"3": 2}, "1:3": {"17": 2}}),  # the same again
        ("b", {0: {3: 2}, 2: {17: 2}}, {"2:1": {"3": 2}, "2:3": {"17": 2}}),  # another object
        ("a", {0: {3: 2}, 2: {17: 1}}, {"1:1": {"3": 2}, "1:3": {"17": 1}}),  # one fan lost
        ("a", {0: {3: 2}}, {"1:1": {"3": 2}}),  # a receiver occluded
        ("a", {0: {3: 2}, 2: {17: 2}}, {"1:1": {"3": 2}, "1:3": {"17": 2}}),  # back
    ]
    for name, visibility, expected in seen:
        result = CycleResult(name, 0, solution, PlaneDiscards(), planes_per_receiver=visibility)
        payload = builder.pose(result)
        assert payload is not None
        assert payload.planes_per_receiver == expected
