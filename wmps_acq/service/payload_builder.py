"""Solver results to contract payloads, numbering them per object (`seq`)."""

from __future__ import annotations

import time
from collections.abc import Mapping

from wmps_acq.engine.pose_engine import CycleResult
from wmps_acq.payloads import PointPayload, PosePayload, std_of
from wmps_acq.solvers import PointSolution, PoseSolution


class _Names(dict[int, str]):
    """``str(id)`` of transmitter ids, memoised: every pose names each transmitter it saw
    once per receiver (~64 conversions for 8 receivers x 8 transmitters)."""

    def __missing__(self, key: int) -> str:
        name = self[key] = str(key)
        return name


class PayloadBuilder:
    """Builds pose and point payloads of one service run.

    ``seq`` counts, per object or point, the payloads published since start, so
    that with ``run_id`` a subscriber can drop duplicates and see gaps; a cycle
    without a determined result takes no number. ``first_seq`` continues a run's
    numbering where another builder of it stopped (a solver worker that replaces one
    that died: numbers already published must not come again).
    """

    def __init__(
        self,
        run_id: str,
        receiver_ids: Mapping[str, tuple[str, ...]],
        first_seq: Mapping[str, int] | None = None,
    ) -> None:
        self.run_id = run_id
        self._receiver_ids = receiver_ids
        self._seq: dict[str, int] = dict(first_seq or {})
        self._tx_names = _Names()

    def _next_seq(self, name: str) -> int:
        seq = self._seq.get(name, 0)
        self._seq[name] = seq + 1
        return seq

    def pose(
        self, result: CycleResult, host_clock: tuple[float, float] | None = None
    ) -> PosePayload | None:
        """The pose payload of a solved cycle; None when the pose was not determined.

        ``host_clock``: the cycle's `CycleFrame.host_clock` where its host times are this
        machine's monotonic clock (else None: no t_unix)."""
        s = result.solution
        if not isinstance(s, PoseSolution):
            return None
        ids = self._receiver_ids[result.name]
        names = self._tx_names
        visibility = result.planes_per_receiver
        return PosePayload.from_rotation(
            s.R_obj2glob,
            s.T_obj2glob_mm,
            object=result.name,
            run_id=self.run_id,
            seq=self._next_seq(result.name),
            t=s.t_s,
            method=s.method,
            receivers=[ids[r] for r in s.receivers_used],
            n_planes=s.n_planes,
            rms_residual_mm=s.rms_residual_mm,
            std_position_mm=s.std_position_mm,
            std_rotation_deg=s.std_rotation_deg,
            source=result.source,
            covariance=s.covariance,
            velocity_mm_s=result.velocity_mm_s,
            angular_rate_deg_s=result.angular_rate_deg_s,
            planes_per_receiver=(
                None
                if visibility is None
                else {
                    ids[r]: {names[tx]: per_tx[tx] for tx in sorted(per_tx)}
                    for r, per_tx in sorted(visibility.items())
                }
            ),
            calibration_covariance=result.calibration_covariance,
            t_unix=t_unix(s.t_s, host_clock),
        )

    def point(
        self, result: CycleResult, host_clock: tuple[float, float] | None = None
    ) -> PointPayload | None:
        """The point payload of a located receiver; None when it was not located
        (``host_clock`` as for `pose`)."""
        s = result.solution
        if not isinstance(s, PointSolution):
            return None
        return PointPayload(
            name=result.name,
            run_id=self.run_id,
            seq=self._next_seq(result.name),
            t=s.t_s,
            position_mm=(float(s.position_mm[0]), float(s.position_mm[1]), float(s.position_mm[2])),
            std_mm=(float(s.std_mm[0]), float(s.std_mm[1]), float(s.std_mm[2])),
            n_planes=s.n_planes,
            calibration_std_mm=(
                None if (C := result.calibration_covariance) is None else _three(std_of(C))
            ),
            t_unix=t_unix(s.t_s, host_clock),
        )


def t_unix(t: float, host_clock: tuple[float, float] | None) -> float | None:
    """UNIX time (s) of processor time ``t`` by its mapping onto this host's monotonic clock,
    ``host_monotonic = a + b t``, or None without one.

    The monotonic clock moves to UNIX time by their difference now (this process runs on
    the machine whose monotonic clock stamped the heartbeats: CLOCK_MONOTONIC is one per
    machine): so an NTP step or slew of the wall clock since the heartbeats shows at once.
    """
    if host_clock is None:
        return None
    a, b = host_clock
    return a + b * t + (time.time() - time.monotonic())


def _three(values: list[float]) -> tuple[float, float, float]:
    """Three 1-sigmas as the payload types them."""
    x, y, z = values
    return x, y, z
