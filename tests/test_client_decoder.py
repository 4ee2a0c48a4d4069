"""MessageDecoder without a broker: models by topic, strict validation, counters, points,
late arrivals."""

from __future__ import annotations

import json
import logging
import math
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from tests.test_payloads import make_pose, sample_payloads
from wmps_acq.client import ClientStats, Gap, MessageDecoder, NewRun, TopicParser
from wmps_acq.client.decoder import MAX_WARNED_TOPICS
from wmps_acq.payloads import PointPayload


def point(seq: int, name: str = "probe") -> bytes:
    return PointPayload(
        name=name,
        run_id="run-a",
        seq=seq,
        t=0.5 * seq,
        position_mm=(1.0, 2.0, float(seq)),
        std_mm=(0.01, 0.01, 0.01),
        n_planes=4,
    ).to_json()


def test_points_are_sequence_checked_like_poses() -> None:
    stats = ClientStats()
    gaps: list[Gap] = []
    decoder = MessageDecoder(TopicParser("wmps"), stats, on_gap=gaps.append)
    topic = "wmps/points/probe"
    out = [decoder.decode(topic, point(s)) for s in (0, 1, 1, 4, 2)]
    assert isinstance(out[0][0], NewRun)
    assert [e.seq for e in out[0][1:] + out[1]] == [0, 1]  # type: ignore[union-attr]
    assert out[2] == []  # duplicate
    assert out[3][0] == Gap("point", "probe", "run-a", 2, 4) == gaps[0]
    assert isinstance(out[4][0], PointPayload)  # 2 arrives late: delivered
    assert stats == ClientStats(delivered=4, duplicates=1, gaps=1, missing=2, late=1, new_runs=1)


def test_wrong_model_for_the_topic_is_invalid_not_delivered() -> None:
    stats = ClientStats()
    decoder = MessageDecoder(TopicParser("wmps"), stats)
    assert decoder.decode("wmps/health", point(0)) == []  # a point is no health report
    assert decoder.decode("wmps/points/other", point(0)) == []  # names another point
    assert decoder.decode("wmps/points/probe", b"\xff\xfe") == []  # not UTF-8 JSON
    assert decoder.decode("elsewhere/points/probe", point(0)) == []
    assert stats == ClientStats(invalid=3, ignored=1)


def pose_decoder() -> tuple[MessageDecoder, ClientStats]:
    stats = ClientStats()
    return MessageDecoder(TopicParser("wmps"), stats), stats


TOPICS = {
    "pose": "wmps/objects/target/pose",
    "point": "wmps/points/probe1",
    "status": "wmps/status",
    "health": "wmps/health",
}


@pytest.mark.parametrize("name", ["pose", "point", "status", "health"])
def test_strict_validation_still_takes_every_payload_the_service_emits(name: str) -> None:
    """Health's int-keyed sweeps_per_transmitter (JSON object keys are strings),
    status's datetime, tuples from JSON arrays: all pass strict JSON validation."""
    payload = sample_payloads()[name]
    decoder, stats = pose_decoder()
    assert decoder.decode(TOPICS[name], payload.to_json())[-1] == payload
    assert stats.invalid == 0


def test_strict_validation_takes_a_pose_with_every_optional_field() -> None:
    R = Rotation.from_euler("xyz", [10.0, -40.0, 170.0], degrees=True).as_matrix()
    pose = make_pose(
        R,
        covariance=np.eye(6) * 1e-4,
        velocity_mm_s=[1.0, 0.0, -2.5],
        angular_rate_deg_s=[0.0, 0.1, 0.0],
        planes_per_receiver={"1:1": {"3": 2, "4": 1}},
        calibration_covariance=np.eye(6) * 1e-6,
    )
    decoder, stats = pose_decoder()
    assert decoder.decode(TOPICS["pose"], pose.to_json())[-1] == pose
    assert stats.invalid == 0


def _mixed_unit_covariance(seed: int) -> npt.NDArray[np.float64]:
    """A positive definite 6x6 in the payload's units: rad^2 (~1e-10) beside mm^2 (~1e-4),
    strongly correlated, as a fit's covariance is."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(6, 6)) + 2.0 * np.eye(6)
    scale = np.array([1e-5, 1e-5, 1e-5, 1e-2, 1e-2, 1e-2])
    C: npt.NDArray[np.float64] = (scale[:, None] * (A @ A.T)) * scale[None, :]
    return C


def _corrupted(C: npt.NDArray[np.float64], how: str) -> npt.NDArray[np.float64]:
    out = C.copy()
    if how == "negative variance":
        out[1, 1] = -out[1, 1]  # a rotation variance, 1e-10: far below any rounding allowance
    elif how == "asymmetric":
        out[0, 4] += 1e-3 * math.sqrt(out[0, 0] * out[4, 4])
    elif how == "correlation beyond 1":  # kept symmetric
        out[2, 5] = out[5, 2] = 1.01 * math.sqrt(out[2, 2] * out[5, 5])
    else:  # "not positive semi-definite": pairwise correlations all < 1, jointly impossible
        unit = np.full((6, 6), -0.5) + 1.5 * np.eye(6)  # eigenvalues 1.5 and -1.0
        s = np.sqrt(np.diag(C))
        out = unit * np.outer(s, s)
    return out


@pytest.mark.parametrize("field", ["covariance", "calibration_covariance"])
@pytest.mark.parametrize(
    "how",
    ["negative variance", "asymmetric", "correlation beyond 1", "not positive semi-definite"],
)
def test_a_matrix_that_is_no_covariance_is_invalid(field: str, how: str) -> None:
    """A negative variance or an impossible correlation makes the 1-sigmas and every
    Mahalanobis test a subscriber runs on them meaningless; the same matrix with rounding
    in its last digits (asymmetric by 1e-13) is delivered."""
    C = _mixed_unit_covariance(3)
    wobble = 1.0 + 1e-13 * np.random.default_rng(4).uniform(-1.0, 1.0, (6, 6))
    decoder, stats = pose_decoder()
    rounded = make_pose(np.eye(3), **{field: C * wobble})
    assert decoder.decode(TOPICS["pose"], rounded.to_json())[-1] == rounded
    bad = make_pose(np.eye(3), seq=8, **{field: _corrupted(C, how)})
    assert decoder.decode(TOPICS["pose"], bad.to_json()) == []
    assert stats.invalid == 1
    assert stats.delivered == 1


@pytest.mark.parametrize(
    "change",
    [
        {"seq": "7"},
        {"seq": True},
        {"seq": 7.0},
        {"t": "12.5"},
        {"t": True},
        {"n_planes": "12"},
        {"position_mm": ["1", "2", "3"]},
        {"method": 5},
    ],
    ids=repr,
)
def test_values_the_schemas_forbid_are_invalid_not_converted(change: dict[str, Any]) -> None:
    """The shipped schemas say integer / number / string; lax validation turned
    "7" into 7 and true into 1, accepting what the schemas reject."""
    data = json.loads(make_pose(np.eye(3)).to_json()) | change
    decoder, stats = pose_decoder()
    assert decoder.decode(TOPICS["pose"], json.dumps(data).encode()) == []
    assert stats == ClientStats(invalid=1)


@pytest.mark.parametrize(
    "change",
    [
        {"quaternion_wxyz": [math.sqrt(0.5), math.sqrt(0.5), 0.0, 0.0]},  # R is the identity
        {"quaternion_wxyz": [0.0, 0.0, 0.0, 1.0]},
        {"omega_phi_kappa_deg": [10.0, 20.0, 30.0]},
        {"omega_phi_kappa_deg": [0.0, 0.0, 0.001]},
    ],
    ids=repr,
)
def test_a_pose_whose_quaternion_or_angles_are_not_its_rotation_is_invalid(
    change: dict[str, Any],
) -> None:
    data = json.loads(make_pose(np.eye(3)).to_json()) | change
    decoder, stats = pose_decoder()
    assert decoder.decode(TOPICS["pose"], json.dumps(data).encode()) == []
    assert stats == ClientStats(invalid=1)


@given(
    st.tuples(*[st.floats(-1.0, 1.0)] * 4).filter(lambda q: math.hypot(*q) > 0.1),
    st.sampled_from([None, 90.0, -90.0, 89.9999999, -89.99999]),
)
def test_any_rotation_the_service_publishes_agrees_with_its_quaternion_and_angles(
    q_xyzw: tuple[float, float, float, float], phi: float | None
) -> None:
    """Half turns (w = 0) and gimbal lock (kappa reported 0) included."""
    R = Rotation.from_quat(q_xyzw).as_matrix()
    if phi is not None:  # omega and kappa from q, phi at or next to the lock
        omega, kappa = np.degrees(2.0 * np.arctan2(q_xyzw[:2], [q_xyzw[3] or 1.0] * 2))
        R = Rotation.from_euler("xyz", [omega, phi, kappa], degrees=True).as_matrix()
    decoder, stats = pose_decoder()
    assert len(decoder.decode(TOPICS["pose"], make_pose(R).to_json())) == 2  # NewRun, pose
    assert stats.invalid == 0


@pytest.mark.parametrize("q", [[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.6, 0.0, 0.8]])
def test_half_turns_agree_whatever_the_quaternion_sign(q: list[float]) -> None:
    R = Rotation.from_quat([*q[1:], q[0]]).as_matrix()
    pose = json.loads(make_pose(R).to_json())
    pose["quaternion_wxyz"] = [-v for v in pose["quaternion_wxyz"]]  # -q: w stays 0
    pose["quaternion_wxyz"][0] = 0.0
    decoder, stats = pose_decoder()
    assert decoder.decode(TOPICS["pose"], json.dumps(pose).encode()) != []
    assert stats.invalid == 0


def test_invalid_messages_warn_once_per_topic_and_the_topics_remembered_are_bounded(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """A topic's first invalid message is a warning, its next ones debug lines; the
    memory of topics warned about never holds more than its bound, not only at the end
    (beyond it the memory starts over: an early topic then warns again)."""
    decoder, stats = pose_decoder()
    with caplog.at_level(logging.DEBUG, logger="wmps_acq.client.decoder"):
        for _ in range(2):
            decoder.decode("wmps/points/p0", point(0))  # names another point
        for i in range(1, MAX_WARNED_TOPICS + 10):
            decoder.decode(f"wmps/points/p{i}", point(0))
            assert len(decoder._warned_topics) <= MAX_WARNED_TOPICS
        decoder.decode("wmps/points/p0", point(0))  # forgotten when the memory started over
    assert stats.invalid == MAX_WARNED_TOPICS + 12
    levels = [r.levelno for r in caplog.records]
    assert levels == [logging.WARNING, logging.DEBUG] + [logging.WARNING] * (MAX_WARNED_TOPICS + 10)
