"""Per-object pose solving with tracking state (pure: no I/O, no clock).

The engine owns what must survive from one cycle to the next: each object's
last good pose (the three-point method's initial value, and the warm start of
every iterative method). A prior older than `prior_max_age_s` (object time) is
forgotten, so a stale pose from before a long occlusion never seeds a solve.

With ``tracking`` (the ``[tracking]`` section, enabled) and the ``auto`` or
``all_planes`` strategy, each object also has a `wmps_acq.tracking.Tracker`:
motion-compensated poses, gating, stillness, track-only poses
(docs/tracking.md). A forced paper method (conventional, three_point,
six_point) is per-cycle by definition and is not tracked.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

from wmps_acq.config.models import TrackingConfig
from wmps_acq.engine._planes_kernel import planes_per_receiver
from wmps_acq.engine.calibration_memo import CalibrationMemo
from wmps_acq.engine.cycle_planes import CycleObservations, PlaneDiscards, planes_from_cycle
from wmps_acq.engine.variance_factor import TransmitterMisfit, VarianceFactor
from wmps_acq.geometry import FloatArray, PlaneSet, TransmitterArray
from wmps_acq.solvers import (
    Insufficient,
    PointSolution,
    PoseSolution,
    locate_point,
    solve_pose,
)
from wmps_acq.solvers.calibration_error import (
    point_calibration_covariance,
    pose_calibration_covariance,
)
from wmps_acq.tracking import Tracker, TrackerSettings
from wmps_acq.tracking.point_track import PointTracker

#: Strategies whose poses the tracker may replace (its model is the all-planes one).
TRACKED_METHODS = ("auto", "all_planes")


@dataclass(frozen=True)
class ObjectModel:
    """A rigid body: its receivers' positions in the object frame (mm), in receiver order."""

    name: str
    receivers_obj_mm: FloatArray
    receiver_ids: tuple[str, ...]


@dataclass(frozen=True)
class CycleResult:
    """What one cycle gave for one object or point."""

    name: str
    cycle_index: int
    solution: PoseSolution | PointSolution | Insufficient
    discards: PlaneDiscards
    #: "cycle": this cycle's crossings alone; "track": fused with earlier cycles.
    source: Literal["cycle", "track"] = "cycle"
    velocity_mm_s: FloatArray | None = None  # of the object origin, global frame
    angular_rate_deg_s: FloatArray | None = None  # about the global axes
    #: Planes used per receiver index and transmitter id (a pose's visibility), both levels
    #: in ascending order.
    planes_per_receiver: dict[int, dict[int, int]] | None = None
    #: The covariance the transmitters' stated calibration uncertainty gives the pose (6x6,
    #: the covariance's order) or point (3x3, mm^2), beside the noise one
    #: (`solvers.calibration_error`); None where none is stated or it does not apply.
    calibration_covariance: FloatArray | None = None


#: Marks an `EngineStats` field holding the latest value per name, not a count: merging
#: the stats of a solver's ended workers with its current one's keeps the newer value.
LATEST = {"merge": "latest"}


@dataclass
class EngineStats:
    """Counters of the pose engine, per object or point name."""

    solved: dict[str, int] = field(default_factory=dict)
    insufficient: dict[str, int] = field(default_factory=dict)
    #: Why the latest insufficient cycle gave nothing, per object or point (kept when
    #: poses resume): a count says that cycles were refused, this says why.
    last_insufficient: dict[str, str] = field(default_factory=dict, metadata=LATEST)
    #: A-posteriori variance factor of each object's recent static fits (chi2 over degrees
    #: of freedom, see `VarianceFactor`): 1 when the noise model and the calibration fit
    #: the data; well above 1 the poses' covariances understate their errors.
    variance_factor: dict[str, float] = field(default_factory=dict, metadata=LATEST)
    #: Per transmitter id, the static fits' squared normalised residuals and rows
    #: (`TransmitterMisfit`; health reports their ratio, `transmitter_factors`).
    transmitter_squares: dict[int, float] = field(default_factory=dict)
    transmitter_rows: dict[int, float] = field(default_factory=dict)
    methods: dict[str, int] = field(default_factory=dict)
    unknown_transmitter_planes: int = 0
    invalid_angle_planes: int = 0
    #: Tracking, per object: crossings rejected against the prediction, poses fused with
    #: earlier cycles, poses of cycles that could not stand alone, still cycles, restarts
    #: (per point too: gated crossings, still cycles, restarts).
    gated_planes: dict[str, int] = field(default_factory=dict)
    track_poses: dict[str, int] = field(default_factory=dict)
    track_only_poses: dict[str, int] = field(default_factory=dict)
    still_cycles: dict[str, int] = field(default_factory=dict)
    track_restarts: dict[str, int] = field(default_factory=dict)


class PoseEngine:
    """Solves each assembled cycle with the configured strategy.

    ``method`` is the solver strategy (``"auto"`` or one forced method),
    ``sigma_theta_rad`` the angular noise of one crossing, ``robust`` switches on
    the robust loss against reflections, ``tracking`` the ``[tracking]`` section
    (or the tracker's full settings; None or disabled: no tracking).
    """

    def __init__(
        self,
        transmitters: TransmitterArray,
        objects: Sequence[ObjectModel],
        *,
        method: str = "auto",
        sigma_theta_rad: float,
        robust: bool = True,
        period_jitter: float | None = 0.0,
        prior_max_age_s: float = 1.0,
        tracking: TrackingConfig | TrackerSettings | None = None,
    ) -> None:
        self.transmitters = transmitters
        self.objects = {o.name: o for o in objects}
        self.method = method
        self.sigma_theta_rad = sigma_theta_rad
        self.robust = robust
        self.period_jitter = period_jitter
        self.prior_max_age_s = prior_max_age_s
        self.stats = EngineStats()
        self._priors: dict[str, PoseSolution] = {}
        self._variance: dict[str, VarianceFactor] = {}
        self._calibration: dict[str, CalibrationMemo] = {}
        #: Writes into the stats' two transmitter dicts (the stats hold its sums).
        self._misfit = TransmitterMisfit(
            self.stats.transmitter_squares, self.stats.transmitter_rows
        )
        settings = (
            TrackerSettings.from_config(tracking)
            if isinstance(tracking, TrackingConfig) else tracking
        )
        self._trackers = (
            {o.name: Tracker(o.receivers_obj_mm, settings) for o in objects}
            if settings is not None and method in TRACKED_METHODS else {}
        )
        #: Tracking settings of the points (a point's one method, `locate`, is tracked
        #: whatever the objects' strategy); None: points located as still.
        self._point_settings = settings
        self._point_trackers: dict[str, PointTracker] = {}

    def solve_object(self, name: str, index: int, cycle: CycleObservations) -> CycleResult:
        """The pose of object ``name`` from one cycle (or why there is none)."""
        planes, discards = planes_from_cycle(
            cycle, self.transmitters, self.sigma_theta_rad, self.period_jitter
        )
        self._count_discards(discards)
        prior = self._priors.get(name)
        if (
            prior is not None
            and len(planes)
            # the mean time, as np.mean computes it (sum / n), in fewer calls
            and abs(float(planes.time_s.sum()) / len(planes) - prior.t_s) > self.prior_max_age_s
        ):
            prior = None
        if name in self._trackers:
            return self._solve_tracked(name, index, planes, discards, prior)
        solution: PoseSolution | Insufficient
        if len(planes) == 0:
            solution = Insufficient(method=self.method, reason="no valid plane crossing")
        elif self.method == "three_point":
            solution = self._three_point_procedure(name, planes, prior)
        else:
            solution = solve_pose(
                planes,
                self.objects[name].receivers_obj_mm,
                method=self.method,
                prior=prior,
                robust=self.robust,
            )
        if isinstance(solution, PoseSolution):
            self._priors[name] = solution
            self.stats.methods[solution.method] = self.stats.methods.get(solution.method, 0) + 1
            self._note_static_fit(name, planes, solution)
        self._count(name, solution)
        return CycleResult(
            name, index, solution, discards, planes_per_receiver=_visibility(planes, solution),
            calibration_covariance=self._calibration_of(name, planes, solution),
        )

    def _three_point_procedure(
        self, name: str, planes: PlaneSet, prior: PoseSolution | None
    ) -> PoseSolution | Insufficient:
        """The seed paper's occlusion procedure behind ``method = "three_point"``.

        The three-point method needs an initial value: "the three points
        measured just before occlusion began" (Sec. 3.2), measured by the
        conventional method. So while the conventional method applies it is
        used (and named), and its pose becomes the next cycle's prior; the
        three-point method takes over when occlusion leaves it alone.
        """
        receivers = self.objects[name].receivers_obj_mm
        conventional = solve_pose(planes, receivers, method="conventional")
        if isinstance(conventional, PoseSolution):
            return conventional
        return solve_pose(planes, receivers, method="three_point", prior=prior)

    def _solve_tracked(
        self,
        name: str,
        index: int,
        planes: PlaneSet,
        discards: PlaneDiscards,
        prior: PoseSolution | None,
    ) -> CycleResult:
        """The tracker's answer; the static strategy serves its (re)starts and still cycles."""
        receivers = self.objects[name].receivers_obj_mm

        def static_solve(rows: PlaneSet, track_prior: PoseSolution | None) -> (
            PoseSolution | Insufficient
        ):
            return solve_pose(
                rows, receivers, method=self.method, robust=self.robust,
                prior=prior if track_prior is None else track_prior,
            )

        res = self._trackers[name].step(planes, static_solve)
        stats = self.stats
        for counter, hit in (
            (stats.gated_planes, res.gated_rows.size),
            (stats.track_poses, res.source == "track"),
            (stats.track_only_poses, res.source == "track" and not res.determined),
            (stats.still_cycles, res.still),
            (stats.track_restarts, res.restarted),
        ):
            if hit:
                counter[name] = counter.get(name, 0) + int(hit)
        if isinstance(res.solution, PoseSolution):
            self._priors[name] = res.solution
            stats.methods[res.solution.method] = stats.methods.get(res.solution.method, 0) + 1
            if res.source == "cycle":  # the static solver's (a track's chi2 has a prior)
                self._note_static_fit(name, planes, res.solution)
        if res.static_fit is not None:  # a still body's static fit the tracker withheld
            self._note_static_fit(name, planes, res.static_fit)
        self._count(name, res.solution)
        return CycleResult(
            name, index, res.solution, discards, res.source,
            res.velocity_mm_s, res.angular_rate_deg_s, _visibility(planes, res.solution),
            self._calibration_of(name, planes, res.solution) if res.determined else None,
        )

    def locate(self, name: str, index: int, cycle: CycleObservations) -> CycleResult:
        """The position of point ``name`` (a single receiver) from one cycle.

        With tracking, the point's `PointTracker` locates it with every crossing moved
        to one instant by the point's motion (its crossings span up to a revolution: a
        probe located as still at 30 mm/s was published 0.74 mm off at a stated
        0.05 mm); without, it is located as still."""
        planes, discards = planes_from_cycle(
            cycle, self.transmitters, self.sigma_theta_rad, self.period_jitter
        )
        self._count_discards(discards)
        velocity = None
        solution: PointSolution | Insufficient
        if self._point_settings is None:
            solution = locate_point(planes)
        else:
            tracker = self._point_trackers.get(name)
            if tracker is None:
                tracker = self._point_trackers[name] = PointTracker(self._point_settings)
            step = tracker.step(planes)
            solution, velocity = step.solution, step.velocity_mm_s
            stats = self.stats
            for counter, hit in (
                (stats.gated_planes, step.gated_rows.size),
                (stats.still_cycles, int(step.still)),
                (stats.track_restarts, int(step.restarted)),
            ):
                if hit:
                    counter[name] = counter.get(name, 0) + hit
        self._count(name, solution)
        calibration = (
            point_calibration_covariance(planes, solution, self.transmitters)
            if isinstance(solution, PointSolution) else None
        )
        return CycleResult(
            name, index, solution, discards,
            velocity_mm_s=velocity if isinstance(solution, PointSolution) else None,
            calibration_covariance=calibration,
        )

    def _calibration_of(
        self, name: str, planes: PlaneSet, solution: PoseSolution | Insufficient
    ) -> FloatArray | None:
        """`CycleResult.calibration_covariance` of a pose its cycle's rows fix (static,
        motion and track; not a track-only pose). A paper method's pose carries its own
        response to its rows: the product with the rows' derivatives is all that is left,
        so only the least-squares fits' (a solve of their own) are remembered."""
        if self.transmitters.calibration_factor is None or not isinstance(solution, PoseSolution):
            return None
        receivers = self.objects[name].receivers_obj_mm
        if solution.row_sensitivity is not None:
            return pose_calibration_covariance(planes, receivers, solution, self.transmitters)
        memo = self._calibration.get(name)
        if memo is None:
            memo = CalibrationMemo(self.transmitters, receivers)
            self._calibration[name] = memo
        return memo.covariance(planes, solution)

    def _note_static_fit(self, name: str, planes: PlaneSet, solution: PoseSolution) -> None:
        """Feed the fit diagnostics (`VarianceFactor`, `TransmitterMisfit`) with a static
        all-planes fit; a paper method's pose (no chi2: its residuals are not those of a
        least-squares fit of the planes) is left out of both."""
        if not math.isfinite(solution.chi2):
            return
        factor = self._variance.setdefault(name, VarianceFactor()).add(solution)
        if factor is not None:
            self.stats.variance_factor[name] = factor
        self._misfit.add(planes, self.objects[name].receivers_obj_mm, solution)

    def _count(self, name: str, solution: PoseSolution | PointSolution | Insufficient) -> None:
        failed = isinstance(solution, Insufficient)
        counter = self.stats.insufficient if failed else self.stats.solved
        counter[name] = counter.get(name, 0) + 1
        if isinstance(solution, Insufficient):
            self.stats.last_insufficient[name] = f"{solution.method}: {solution.reason}"

    def _count_discards(self, discards: PlaneDiscards) -> None:
        self.stats.unknown_transmitter_planes += discards.unknown_transmitter
        self.stats.invalid_angle_planes += discards.invalid_angle


def _visibility(
    planes: PlaneSet, solution: PoseSolution | Insufficient
) -> dict[int, dict[int, int]] | None:
    """Planes a pose used, per receiver index and transmitter id, both ascending (None
    without a pose)."""
    if not isinstance(solution, PoseSolution):
        return None
    return planes_per_receiver(planes.receiver, planes.transmitter, solution.plane_rows)
