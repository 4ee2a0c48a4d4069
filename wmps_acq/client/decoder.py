"""From one received MQTT message to typed events: parse, validate, sequence-check.

Pure logic (no I/O), so every rule is testable without a broker: the topic
says which model applies (`wmps_acq.payloads.PAYLOAD_MODELS`); a payload that
fails validation, or names another object than its topic, is counted and
logged once per topic, never raised (bad input must not end a subscriber);
poses and points then pass the ``(run_id, seq)`` checks of
`wmps_acq.client.sequence`.

Validation is strict, as the shipped JSON schemas are: a number in a string
(``"seq": "5"``), a boolean for a number, a float for an integer are invalid,
not converted. A pose's ``quaternion_wxyz`` and ``omega_phi_kappa_deg`` must
also be its ``rotation`` (the contract defines both as R), and its covariances
must be covariances (symmetric positive semi-definite): here rather than in
`PosePayload`, whose validation the service runs for every pose it builds (the
covariance check alone would add ~25 us to each).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import ValidationError

from wmps_acq.client.sequence import Gap, NewRun, SequenceTracker, Verdict
from wmps_acq.client.topics import TopicParser
from wmps_acq.payloads import (
    PAYLOAD_MODELS,
    HealthPayload,
    PointPayload,
    PosePayload,
    StatusPayload,
)

log = logging.getLogger(__name__)

#: Largest element of |R(quaternion_wxyz) - rotation| and of
#: |R(omega_phi_kappa_deg) - rotation| accepted in a received pose: the angles
#: the service publishes rebuild R to ~1e-15; a pose whose fields disagree does not.
ROTATION_FIELDS_TOL = 1e-6

#: Rounding allowed in a received covariance, relative: its asymmetry and its most
#: negative eigenvalue once scaled to unit variances (a correlation matrix, so that
#: rad^2 and mm^2 weigh alike), and a variance down to -this times the largest. The
#: service's are symmetric positive semi-definite to ~1e-15; a negative variance or a
#: correlation beyond 1 makes the 1-sigmas and any Mahalanobis test on them made up.
COVARIANCE_TOL = 1e-9

#: Topics remembered as already warned about (then logged at DEBUG); beyond this
#: many distinct bad topics the set starts over, so memory stays bounded.
MAX_WARNED_TOPICS = 1024

#: A validated payload, or an event the sequence checks derived from one.
Event = PosePayload | PointPayload | StatusPayload | HealthPayload | Gap | NewRun


@dataclass(slots=True)
class ClientStats:
    """Counters since the client was created; ``missing`` sums every gap's size.

    ``received`` counts messages taken from the broker, ``delivered`` the
    payloads handed on; the difference is ``duplicates + invalid + ignored``
    plus whatever still waits in the queue or was lost to ``overflow``.
    """

    received: int = 0
    delivered: int = 0
    duplicates: int = 0
    gaps: int = 0
    missing: int = 0
    late: int = 0
    new_runs: int = 0
    invalid: int = 0
    ignored: int = 0
    overflow: int = 0
    connections: int = 0
    connection_errors: int = 0


class MessageDecoder:
    """Turns (topic, payload) into events, counting into `stats`.

    ``on_gap`` is called for each gap, before the payload that revealed it is
    returned.
    """

    def __init__(
        self,
        parser: TopicParser,
        stats: ClientStats,
        *,
        track_gaps: bool = True,
        on_gap: Callable[[Gap], None] | None = None,
    ) -> None:
        self.parser = parser
        self.stats = stats
        self.tracker = SequenceTracker(track_gaps=track_gaps)
        self.on_gap = on_gap
        self._warned_topics: set[str] = set()

    def decode(self, topic: str, payload: bytes) -> list[Event]:
        """The events of one message: nothing, the payload, or an event then the payload."""
        parsed = self.parser.parse(topic)
        if parsed is None:
            self.stats.ignored += 1
            return []
        kind, name = parsed
        try:
            value = PAYLOAD_MODELS[kind].model_validate_json(payload, strict=True)
        except ValidationError as exc:
            self._invalid(topic, f"{exc.error_count()} error(s): {exc.errors()[0]['msg']}")
            return []
        if isinstance(value, PosePayload):
            disagreement = _rotation_fields_disagree(value) or _not_a_covariance(value)
            if disagreement is not None:
                self._invalid(topic, disagreement)
                return []
        if isinstance(value, PosePayload | PointPayload):
            return self._sequenced(topic, name, value)
        assert isinstance(value, StatusPayload | HealthPayload)  # PAYLOAD_MODELS by kind
        self.stats.delivered += 1
        return [value]

    def _sequenced(self, topic: str, name: str, value: PosePayload | PointPayload) -> list[Event]:
        kind: Literal["pose", "point"]
        if isinstance(value, PosePayload):
            kind, payload_name = "pose", value.object
        else:
            kind, payload_name = "point", value.name
        if payload_name != name:
            self._invalid(topic, f"payload names {payload_name!r}, topic {name!r}")
            return []
        seen = self.tracker.observe(kind, name, value.run_id, value.seq)
        if not seen.deliver:
            self.stats.duplicates += 1
            return []
        self.stats.delivered += 1
        self.stats.late += seen.verdict is Verdict.LATE
        events: list[Event] = []
        if isinstance(seen.event, Gap):
            self.stats.gaps += 1
            self.stats.missing += seen.event.missing
            if self.on_gap is not None:
                self.on_gap(seen.event)
            events.append(seen.event)
        elif isinstance(seen.event, NewRun):
            self.stats.new_runs += 1
            events.append(seen.event)
        events.append(value)
        return events

    def _invalid(self, topic: str, why: str) -> None:
        self.stats.invalid += 1
        level = logging.DEBUG if topic in self._warned_topics else logging.WARNING
        if len(self._warned_topics) >= MAX_WARNED_TOPICS and topic not in self._warned_topics:
            self._warned_topics.clear()
        self._warned_topics.add(topic)
        log.log(level, "discarding invalid message on %s: %s", topic, why)


def _max_difference(a: tuple[tuple[float, ...], ...], b: tuple[tuple[float, ...], ...]) -> float:
    return max(
        abs(x - y)
        for row_a, row_b in zip(a, b, strict=True)
        for x, y in zip(row_a, row_b, strict=True)
    )


def _rotation_fields_disagree(pose: PosePayload) -> str | None:
    """Why a pose's quaternion or angles are not its rotation, or None if they are.

    Compared as matrices (both rebuilt from their own field), not as numbers: so
    q and -q (equal rotations, w = 0 at half turns) and the undetermined angles at
    gimbal lock cost no special cases.
    """
    R = pose.rotation
    w, x, y, z = pose.quaternion_wxyz
    n = math.sqrt(w * w + x * x + y * y + z * z)  # validated as within 1e-6 of 1
    w, x, y, z = w / n, x / n, y / n, z / n
    from_q = (
        (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )
    err = _max_difference(from_q, R)
    if err > ROTATION_FIELDS_TOL:
        return f"quaternion_wxyz is not rotation: max |R(q) - R| = {err:.3g}"
    omega, phi, kappa = (math.radians(a) for a in pose.omega_phi_kappa_deg)
    so, co, sp, cp = math.sin(omega), math.cos(omega), math.sin(phi), math.cos(phi)
    sk, ck = math.sin(kappa), math.cos(kappa)
    from_opk = (  # Rz(kappa) Ry(phi) Rx(omega)
        (ck * cp, ck * sp * so - sk * co, ck * sp * co + sk * so),
        (sk * cp, sk * sp * so + ck * co, sk * sp * co - ck * so),
        (-sp, cp * so, cp * co),
    )
    err = _max_difference(from_opk, R)
    if err > ROTATION_FIELDS_TOL:
        return f"omega_phi_kappa_deg is not rotation: max |R(angles) - R| = {err:.3g}"
    return None


def _not_a_covariance(pose: PosePayload) -> str | None:
    """Why a pose's covariance or calibration_covariance is none, or None if both are."""
    for name in ("covariance", "calibration_covariance"):
        matrix = getattr(pose, name)
        if matrix is None:
            continue
        C = np.array(matrix)
        variances = np.diag(C)
        if variances.min() < -COVARIANCE_TOL * max(variances.max(), 0.0):
            return f"{name} is no covariance: a variance is {variances.min():.3g}"
        scale = np.sqrt(np.maximum(variances, 0.0))
        scale[scale == 0.0] = 1.0  # such a row must be 0: the eigenvalues below show it
        unit = C / np.outer(scale, scale)
        asymmetry = float(np.abs(unit - unit.T).max())
        if asymmetry > COVARIANCE_TOL:
            return f"{name} is no covariance: asymmetric by {asymmetry:.3g} (relative)"
        lowest = float(np.linalg.eigvalsh(unit).min())
        if lowest < -COVARIANCE_TOL:
            return f"{name} is no covariance: its correlation matrix has eigenvalue {lowest:.3g}"
    return None
