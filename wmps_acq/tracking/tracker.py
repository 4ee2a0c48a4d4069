"""One tracked rigid body: motion-compensated poses, gating, stillness, track-only poses.

Per cycle (`Tracker.step`), the track (pose, rates, accelerations, jerks; see
`state`) is predicted to the mean time ``t`` of the cycle's crossings, the
instant the cycle's pose describes:

1. **Gating.** Each crossing's residual against the prediction is tested with
   its predicted variance (``J P J^T + sigma^2``; chi-square, 1 dof, false
   alarm ``gate_alpha``); rejected rows (reflections, a wrong transmitter
   assignment) are reported and left out. If the rows that pass are
   inconsistent with the prediction *together* (a manoeuvre), the step's
   process noise is scaled up and the gate re-run; if even the largest scale
   leaves them inconsistent, or more gated than reflections explain, the
   prediction is refuted and the track restarts from this cycle alone.
2. **Update.** The remaining crossings, each at its own time, update the
   track by Gauss-Newton (an iterated Kalman update, `update.solve`). The
   published pose is the updated track at ``t`` with its covariance:
   ``source = "track"`` (it is fused with earlier cycles), method ``track``.
   A cycle that fixes a pose alone (>= 6 distinct planes, 3 non-collinear
   receivers, well-conditioned) but whose fit is inconsistent with the noise
   (chi-square) restarts the track.
3. **Stillness** (`stillness`): while the track's poses do not move, the
   static solver's own pose is published (``source = "cycle"``, zero motion):
   a still body loses nothing to the motion states' uncertainty. Leaving
   stillness is a manoeuvre: that update is redone with more process noise.
4. **Track-only**: a cycle that cannot fix a pose alone publishes the updated
   track only while its 1-sigma per axis is within the configured bounds; far
   beyond them (``lose_factor``) the track is dropped.

(Re)start: the static solver on the cycle; if it succeeds and its data could
show motion and do not (>= ``MOVING_START_PLANES`` distinct planes, the motion
fitted to every crossing is not significant, the static fit discarded no more
crossings than reflections explain, and the track it replaces, if any, was not
moving) its pose is published and stillness presumed, else the motion fit
(``all_planes_motion``) starts the track, from the static pose or, when the
static solver refused (a moving body's crossings do not fit one pose), from its
seeds. Either way pose and motion are fitted to this cycle alone, the motion
with a broad prior; a moving start publishes nothing until
``MOVING_START_CONFIRM`` determined cycles have agreed with its prediction
without a manoeuvre (one cycle's fit takes systematic model error for motion).
A start on too few planes to show motion, on a consistent static fit, is such a
moving start whose stillness window opens presumed still with the static pose:
if the confirming cycles' poses have not moved from it, the static solver's pose
is published from the last of them on, as for any still body.

Pure maths and bookkeeping; no clock, no I/O.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Literal

import numpy as np
from numpy.typing import NDArray

from wmps_acq.geometry import FloatArray, IntArray, PlaneSet
from wmps_acq.solvers.all_planes import LINEAR_GATE, MAX_LINEARITY_FACTOR
from wmps_acq.solvers.common import check_inputs, collinear_reason, distinct_planes
from wmps_acq.solvers.lm import Rows, refine
from wmps_acq.solvers.model import (
    MAX_CONDITION,
    VARIANCE_ALLOWANCE,
    chi2_gate,
    condition,
    contract_covariance,
    nonlinearity_bound,
    rms_radius,
)
from wmps_acq.solvers.result import Insufficient, PoseSolution, UncheckedPose, make_pose
from wmps_acq.solvers.seeds import seed_poses
from wmps_acq.tracking.state import (
    ORDER,
    POSE,
    RATE,
    MotionState,
    cross,
    log_so3,
    motion_slice,
    pose_update,
    predict,
)
from wmps_acq.tracking.stillness import StillnessTest
from wmps_acq.tracking.update import (
    Estimate,
    Linearised,
    innovation_chi2,
    innovation_nis,
    linearise,
    linearity_factor,
    solve,
)

if TYPE_CHECKING:
    from wmps_acq.config.models import TrackingConfig

#: Method names of the poses the tracker makes (the static solver names its own):
#: a motion fit from one cycle alone (a start), and the track (fused with earlier cycles).
METHOD_CYCLE = "all_planes_motion"
METHOD_TRACK = "track"

#: Distinct planes of a start's cycle that can show motion: pose and rate are 12 unknowns.
#: A start on a moving body needs them (its fit must expose a wrong root), and so does a
#: stillness presumed from one cycle (with fewer, some rate is fixed by the prior alone).
MOVING_START_PLANES = 12
#: Determined cycles, each consistent with the track's prediction without a manoeuvre,
#: that must follow a moving start before the track publishes (the last of them is its
#: first published pose). A start's motion is fitted to one cycle: systematic errors of
#: the model (an angle scale, a drifted calibration) make a still body's crossings misfit
#: one pose, and the fit takes the misfit for motion. Invented motion mispredicts the
#: next cycles, which restart the track (a manoeuvre cannot confirm); genuine motion
#: predicts them. One cycle was measured to be not enough (a still body at 50 ppm angle
#: error published half its cycles 1.6 mm off), two were (nothing from 50 to 1000 ppm).
MOVING_START_CONFIRM = 2

Source = Literal["cycle", "track"]
StaticSolve = Callable[[PlaneSet, PoseSolution | None], PoseSolution | Insufficient]
_NO_ROWS: IntArray = np.zeros(0, dtype=np.int64)
_UNCONFIRMED = "a moving start: its motion awaits a cycle that confirms it"


@dataclass(frozen=True)
class TrackerSettings:
    """Tuning of the tracker; the two bounds are ``[tracking]`` configuration keys.

    ``order``: derivative levels in the state (3: rate, acceleration, jerk).
    ``psd_mm``, ``psd_rad``: PSD of the white (order+1)-th derivative (snap for
    order 3; mm^2/s^7, rad^2/s^7), sized for robot moves: a 1 m/s minimum-jerk
    move has a snap of ~2e4 mm/s^4 at its ends; the angular PSD is the linear
    one over a 1 m lever (a tool turning as fast as it travels 1 m away).
    ``start_sigma``: 1-sigma of each derivative level when a track (re)starts
    (nothing known), as (rad/s^k, mm/s^k) pairs.
    ``gate_alpha``: false-alarm rate of the per-crossing gate (1e-4: 3.9 sigma).
    ``manoeuvre_alpha``, ``manoeuvre_gated``, ``manoeuvre_scales``: the joint
    test of the rows that pass the gate, the share of gated rows taken for a
    manoeuvre, and the process-noise scales tried in turn.
    ``max_gap_s``: a cycle further than this from the track's instant restarts it.
    ``lose_factor``: a track-only 1-sigma this many times the bound drops the track.
    ``still_cycles``, ``still_alpha``: the stillness window and its tests' false alarm.
    """

    max_position_std_mm: float = 0.5
    max_rotation_std_deg: float = 0.05
    order: int = ORDER
    psd_mm: float = 1e7
    psd_rad: float = 10.0
    gate_alpha: float = 1e-4
    manoeuvre_alpha: float = 1e-6
    manoeuvre_scales: tuple[float, ...] = (1.0, 1e2, 1e4)
    manoeuvre_gated: float = 0.1
    max_gap_s: float = 0.5
    lose_factor: float = 10.0
    start_sigma: tuple[tuple[float, float], ...] = ((2.0, 1500.0), (10.0, 5000.0), (100.0, 5e4))
    still_cycles: int = 10
    still_alpha: float = 1e-5

    def beyond_reflections(self, rejected: int, n: int) -> bool:
        """More of a cycle's ``n`` crossings rejected than reflections explain
        (``manoeuvre_gated``, at least one): the one rule of the gate and a start, the
        objects' (`Tracker`) and a point's (`point_track.PointTracker`)."""
        return rejected > max(1.0, self.manoeuvre_gated * n)

    @classmethod
    def from_config(cls, config: TrackingConfig) -> TrackerSettings | None:
        """Settings from the ``[tracking]`` section; None when tracking is disabled."""
        if not config.enabled:
            return None
        return cls(
            max_position_std_mm=config.max_position_std_mm,
            max_rotation_std_deg=config.max_rotation_std_deg,
        )


@dataclass(frozen=True)
class TrackResult:
    """What one cycle gave: a pose (or why none), where it came from, and the motion.

    ``gated_rows`` index the cycle's PlaneSet: crossings rejected against the
    prediction. ``restarted``: the track was (re)started on this cycle.
    ``determined``: the cycle's own crossings fix the pose (False: a track-only pose).
    ``manoeuvre``: the prediction was inconsistent with the crossings as a whole
    and its process noise was scaled up.
    """

    solution: PoseSolution | Insufficient
    source: Source = "cycle"
    velocity_mm_s: FloatArray | None = None  # of the object origin, global frame
    angular_rate_deg_s: FloatArray | None = None  # about global axes
    gated_rows: IntArray = field(default_factory=lambda: _NO_ROWS.copy())
    still: bool = False
    restarted: bool = False
    manoeuvre: bool = False
    determined: bool = True
    #: The static solver's fit of this cycle when the tracker did not publish it although
    #: the body's static fits show it still (`Tracker._unmoved`): a start whose motion is
    #: unconfirmed, on the pose of the static fit before it. Not a pose to publish: what the
    #: fit diagnostics (variance factor, transmitter misfit) take, as from a still cycle.
    static_fit: PoseSolution | None = None


class Tracker:
    """Track of one rigid body; see the module docstring."""

    def __init__(self, receivers_obj_mm: FloatArray, settings: TrackerSettings) -> None:
        self.receivers = receivers_obj_mm = np.asarray(receivers_obj_mm, dtype=np.float64)
        self.settings = settings
        self.centre = receivers_obj_mm.mean(axis=0)  # the reference point c_obj
        self.radius = max(rms_radius(receivers_obj_mm), 1.0)
        self.motion = motion_slice(settings.order)
        self.dim = 6 * (settings.order + 1)
        self.state: MotionState | None = None
        self._still = StillnessTest(settings.still_cycles, settings.still_alpha)
        self._was_still = False
        #: The newest static pose published while still (the next still cycle's prior).
        self._still_pose: PoseSolution | None = None
        #: Determined cycles still to confirm a moving start's motion (0: none due).
        self._unconfirmed = 0
        #: The newest static fit of the body (a start's, or one published while still), to
        #: tell whether the next start's static fit has moved from it (`_unmoved`).
        self._static_ref: PoseSolution | None = None
        #: (Re)starts since the tracker last published a pose, each within ``max_gap_s`` of
        #: the one before (`_restless`), and the newest one's time.
        self._idle_starts = 0
        self._idle_t = -np.inf

    def step(self, planes: PlaneSet, static_solve: StaticSolve) -> TrackResult:
        """One cycle's crossings in, a result out; ``static_solve(planes, prior)`` is the
        service's static solver (strategy, robust loss), used at starts and when still."""
        res = self._step(planes, static_solve)
        if isinstance(res.solution, PoseSolution):
            self._idle_starts = 0
        return res

    def _step(self, planes: PlaneSet, static_solve: StaticSolve) -> TrackResult:
        if len(planes) == 0:
            return TrackResult(Insufficient(METHOD_TRACK, "no valid plane crossing"))
        bad = check_inputs(METHOD_TRACK, planes, self.receivers)
        t = float(planes.time_s.sum() / len(planes))  # the mean (as np.mean, fewer calls)
        if bad is not None or not np.isfinite(t):  # never let a NaN into the track
            return TrackResult(bad or Insufficient(METHOD_TRACK, "non-finite crossing time"))
        if self.state is not None and abs(t - self.state.t_s) > self.settings.max_gap_s:
            self.state = None
        if self.state is None:
            return self._start(planes, np.arange(len(planes)), static_solve)
        leaving = False
        if self._was_still:
            held = self._still_step(planes, static_solve)
            if held is not None:
                return held
            leaving = not self._was_still  # the body started to move: a manoeuvre
        centred = self._centred(planes)
        pred, lin, keep, scale, consistent = self._gate(planes, centred, t, leaving)
        rows, gated = np.flatnonzero(keep), np.flatnonzero(~keep)
        if not consistent or (self._unconfirmed and scale > 1.0):
            # The prediction is refuted even with the largest process noise: restart.
            return self._start(planes, np.arange(len(planes)), static_solve, self._tracked_motion())
        if scale > 1.0:
            self._forget_stillness()  # a manoeuvre: the body is not still
        sub = planes
        if gated.size:
            sub, centred = planes.select(rows), centred[rows]
            pred = self._predict(float(np.mean(sub.time_s)), scale)
            lin = linearise(pred, sub, centred)
        res = self._update(planes, sub, centred, rows, lin, pred, static_solve)
        if res.still:  # the static solver had every crossing (its robust loss decides)
            return res
        return replace(res, gated_rows=gated, manoeuvre=res.manoeuvre or scale > 1.0)

    # ------------------------------------------------------------------ steps
    def _gate(
        self, planes: PlaneSet, centred: FloatArray, t: float, leaving_still: bool = False
    ) -> tuple[MotionState, Linearised, NDArray[np.bool_], float, bool]:
        """Prediction, its linearisation, the rows that pass the gate, and the noise scale
        (``centred``: each row's receiver relative to the reference point, object frame).

        A manoeuvre (a robot starting, stopping, changing jerk) makes many
        crossings fail the gate, or the ones that pass inconsistent *together*
        with the prediction (their joint chi-square beyond ``manoeuvre_alpha``):
        the process noise of this step is then scaled up (x100, x10^4) and the
        gate re-run, so the track follows instead of lagging or rejecting good
        crossings. Bad crossings (reflections: a few per hundred) fail their
        own gate at every scale; more than ``manoeuvre_gated`` of a cycle's
        crossings failing is taken for the prediction's fault, not theirs. A
        body that has just left stillness is such a manoeuvre by definition: its
        gate starts at the second scale.

        The last value says whether some scale made the crossings consistent with
        the prediction. If none did, the prediction is refuted (the caller restarts):
        the rows that pass a gate centred on a wrong prediction are the ones that
        agree with it, and updating with them alone publishes its error (a stop
        after a 50 mm move in 0.15 s: 12 of 24 clean crossings kept at the largest
        scale, a track pose 3.8 mm off at a stated 0.23 mm).
        """
        s = self.settings
        lin: Linearised | None = None
        scales = s.manoeuvre_scales[1:] if leaving_still else s.manoeuvre_scales
        for scale in scales:
            pred = self._predict(t, scale)
            lin = linearise(pred, planes, centred) if lin is None else lin
            keep = innovation_chi2(lin, pred.cov) <= chi2_gate(1, s.gate_alpha)
            n = int(np.count_nonzero(keep))
            if (
                not self.settings.beyond_reflections(len(planes) - n, len(planes))
                and n
                and innovation_nis(lin, pred, keep) <= chi2_gate(n, s.manoeuvre_alpha)
            ):
                return pred, lin, keep, scale, True
        assert lin is not None
        return pred, lin, keep, scale, False

    def _still_step(self, planes: PlaneSet, static_solve: StaticSolve) -> TrackResult | None:
        """A cycle of a still body: the static solver's pose, if the body is still still.

        While still, the published pose is the static solver's own and the motion
        is zero, so the crossing-by-crossing update would re-estimate, at about
        twice the cost, what the static fit already gives: the track is updated
        with the static pose instead (`_pose_update`) and the stillness test fed
        the updated track's pose, as on the general path. None: the general step
        decides, either because the static solver refused (too few planes: a
        track-only pose may still be published) or because the pose moved
        (stillness is then forgotten and the step is a manoeuvre, redone from
        the track before this cycle).
        """
        static = static_solve(planes, self._still_pose)
        if not isinstance(static, PoseSolution):
            return None
        post = self._pose_update(static)
        if not self._still.add(post.R, post.x_mm, post.cov[POSE, POSE]):
            self._forget_stillness()
            return None
        self.state, self._still_pose = post, static
        self._static_ref = static
        return _still(static)

    def _pose_update(self, static: PoseSolution) -> MotionState:
        """The track updated with a still cycle's static pose as one 6-d measurement.

        For a still body the crossings' times carry nothing (no motion to
        sample), so the static fit, with its covariance, holds all that they say
        about the pose; a linear Kalman update with it keeps the track's pose
        and rate uncertainties what the crossing-by-crossing update would make
        them (tight after a long stillness), at a fraction of the cost. That is
        what the first update after the body starts to move builds on.
        """
        pred = self._predict(static.t_s)
        return pose_update(
            pred, static.R_obj2glob, static.T_obj2glob_mm, static.covariance, self.centre
        )

    def _start(
        self, planes: PlaneSet, rows: IntArray, static_solve: StaticSolve, moved: bool = False
    ) -> TrackResult:
        """(Re)start on one cycle (``rows``: its rows in the caller's PlaneSet).

        A static pose is published (and stillness presumed) only when the cycle's data
        could show motion and do not: the static solver's robust loss can make a moving
        body's blurred crossings fit one pose by discarding half of them as "outliers",
        a pose millimetres off that states hundredths. So the motion is fitted to every
        crossing from the static pose: a consistent fit whose rate is significant
        (`_moving`), or a static fit that discarded more crossings than reflections
        explain (``manoeuvre_gated``), makes this a moving start. So does a restart
        within a track that knew the body to be moving (``moved``, `_tracked_motion`:
        the prediction failed because the motion changed, e.g. a hard stop, and the
        motion fit of a body braking to rest within the cycle need not show it: 0.18 mm
        off at a stated 0.04 mm). So does a cycle of fewer than ``MOVING_START_PLANES``
        distinct planes: with fewer, some rate is fixed by the fit's broad prior alone,
        and a motion that is "not significant" is no evidence of stillness (a body at
        250 mm/s restarting on 8 planes: its static fit, published as still, was 2.8 mm
        off at a stated 0.07 mm); its stillness is left to the next cycles instead
        (`_presume_still`: the window, opened with the static pose, answers from two
        poses on), so a still body loses the start and the first confirming cycle.
        A static fit robust mode cannot check (`UncheckedPose`: a row no other checks)
        starts the track the same way: its prediction must meet the next cycles'
        crossings before a pose is published.

        A start that is not published still tells the fit diagnostics what a still
        cycle would when its static fit has not moved from the body's previous one
        (`_unmoved`): ``static_fit``. A calibration that no longer fits (a transmitter
        knocked 3 mm) makes every start a moving start whose invented motion the next
        cycle refutes, and the diagnostics, fed by still cycles only, starved exactly
        where they should have spoken. Starts in a row that publish nothing say so in
        their reason (`_restless`).
        """
        start_value = self._start_value()
        self.state = None
        self._unconfirmed = 0
        self._forget_stillness()
        t = float(planes.time_s.sum() / len(planes))
        if not t - self._idle_t <= self.settings.max_gap_s:  # not in a row: a gap between
            self._idle_starts = 0
        self._idle_starts, self._idle_t = self._idle_starts + 1, t
        distinct = _distinct_planes(planes)
        if distinct < 6:  # no track to bridge with and too few planes for a pose
            return TrackResult(Insufficient(
                METHOD_CYCLE, f"{distinct} distinct plane(s): a pose needs at least 6"
            ))
        static = static_solve(planes, start_value)
        # A fit robust mode cannot check (a row no other row checks) may start the track
        # all the same: the next cycles' crossings confirm it against its prediction.
        unchecked = static.reason if isinstance(static, UncheckedPose) else None
        if isinstance(static, UncheckedPose):
            static = static.solution
        unmoved: PoseSolution | None = None
        if isinstance(static, PoseSolution):
            seed: tuple[FloatArray, FloatArray] | None = (static.R_obj2glob, static.T_obj2glob_mm)
            if self._unmoved(static):
                unmoved = _reindex(static, rows)
            self._static_ref = static
        else:
            seed = self._moving_seed(planes, start_value)
        est = None if seed is None else self._fit_motion(planes, *seed)
        pending = False  # a still body whose cycle cannot show it: the next cycles decide
        if isinstance(static, PoseSolution):
            discarded = static.outliers.size
            if self.settings.beyond_reflections(discarded, len(planes)):
                refused = f"the static fit discarded {discarded} of {len(planes)} crossings"
            elif moved:
                refused = "the track it replaces was moving"
            elif distinct < MOVING_START_PLANES or unchecked is not None:
                refused = unchecked or f"{distinct} distinct planes cannot show motion"
                pending = True
            elif est is None or not self._moving(est.state):
                return self._start_still(planes, rows, static, est)
            else:
                refused = "the cycle's motion is significant"
        else:
            refused = static.reason
        if est is None:
            if seed is None:  # the static solver refused and no motion fit was possible
                return TrackResult(static)
            reason = "the motion fit is inconsistent with the noise model (outliers?)"
            return TrackResult(
                Insufficient(METHOD_CYCLE, self._restless(f"{refused}; {reason}", unmoved)),
                static_fit=unmoved,
            )
        self.state, self._unconfirmed = est.state, MOVING_START_CONFIRM
        if pending:
            assert isinstance(static, PoseSolution)
            self._presume_still(static)
        return TrackResult(
            Insufficient(METHOD_CYCLE, self._restless(_UNCONFIRMED, unmoved, refused)),
            restarted=True, static_fit=unmoved,
        )

    def _start_value(self) -> PoseSolution | None:
        """The start value of a restart's static solve: the track's newest pose (the
        previous cycle's, refuted or not), None without a track (the caller's own prior
        serves). The static solver checks a start value against every root it may hide
        (it is no constraint); without one it searches them all, 10-40 ms a cycle where
        the data misfit every pose (a calibration that no longer fits: every cycle a
        restart, the solver fell behind the 34 ms cycles), ~1 ms from the last pose."""
        st = self.state
        if st is None:
            return None
        arm = st.R @ self.centre
        return make_pose(
            METHOD_TRACK, st.R, st.x_mm - arm, contract_covariance(st.cov[POSE, POSE], arm),
            np.zeros(0), (), _NO_ROWS, st.t_s,
        )

    def _unmoved(self, static: PoseSolution) -> bool:
        """Whether a start's static fit puts the body where its previous static fit did
        (`_static_ref`, at most ``max_gap_s`` before): the difference of the two poses at
        the reference point against their summed covariances, each scaled by its fit's
        a-posteriori variance factor (chi2 / dof, at least 1), chi-square(6) at the
        stillness test's false alarm.

        The scaling is what keeps a misfit from reading as motion: a calibration off by
        3-5 mm biases every static fit alike, so two fits of a still body differ by
        their noise only, but the robust fit's rows and so its bias vary a little from
        cycle to cycle (unscaled, 12-43 % of the pairs beyond the gate; scaled, none,
        median 2 of a gate of 33). A body at 5 mm/s moves 0.17 mm a cycle: 63 % of its
        pairs fail, and every pair of a faster one while it moves; at 1 mm/s the static
        blur (~6 um) is nothing a diagnostic notices."""
        ref = self._static_ref
        if ref is None or not abs(static.t_s - ref.t_s) <= self.settings.max_gap_s:
            return False
        c = self.centre
        arm_ref, arm = ref.R_obj2glob @ c, static.R_obj2glob @ c
        e = np.concatenate([
            log_so3(static.R_obj2glob @ ref.R_obj2glob.T),
            (arm + static.T_obj2glob_mm) - (arm_ref + ref.T_obj2glob_mm),
        ])
        cov = (contract_covariance(static.covariance, -arm) * _fit_factor(static)
               + contract_covariance(ref.covariance, -arm_ref) * _fit_factor(ref))  # fmt: skip
        try:
            chi2 = float(e @ np.linalg.solve(cov, e))
        except np.linalg.LinAlgError:
            return False
        return chi2 <= self._still.gate

    def _restless(
        self, reason: str, unmoved: PoseSolution | None, refused: str | None = None
    ) -> str:
        """The reason of a start that publishes nothing: ``reason`` for the first in a row
        (`_idle_starts`); after it, that the starts before were refuted, not confirmed, so
        the body's data fit neither one pose nor a motion. Each said "a moving start"
        where a knocked transmitter was the cause; when the static fits have not moved
        (``unmoved``) that is what it says. ``refused``: why this start was no still one
        (``reason`` when None)."""
        n = self._idle_starts
        if n < 2:
            return reason
        head = (f"{n} (re)starts in a row without a pose ({refused or reason}): the "
                "crossings fit neither one pose nor a motion the next cycle confirms")  # fmt: skip
        if unmoved is not None:
            return (f"{head}; the static fits have not moved ({_fit_factor(unmoved):.2g}x "
                    "the noise model's chi2): the transmitters' calibration (one moved?) or "
                    "the noise model does not fit the data")  # fmt: skip
        return (f"{head}: a calibration or noise model that does not fit the data, or a "
                "motion faster than the model follows")

    def _start_still(
        self, planes: PlaneSet, rows: IntArray, static: PoseSolution, fitted: Estimate | None
    ) -> TrackResult:
        """A start on a static fit consistent with stillness: its pose is published and
        stillness presumed; the track's motion is fitted to the static fit's crossings
        (``fitted``: the fit to all of the cycle's, the same when the static fit used them
        all)."""
        used, R, T = static.plane_rows, static.R_obj2glob, static.T_obj2glob_mm
        est = fitted if used.size == len(planes) else self._fit_motion(planes.select(used), R, T)
        if est is None:  # keep the static pose, no track
            return TrackResult(_reindex(static, rows))
        self.state = est.state
        self._presume_still(static)
        self._was_still = True
        self._still_pose = static
        return replace(_still(static, rows), restarted=True)

    def _presume_still(self, static: PoseSolution) -> None:
        """Open the stillness window presumed still (it answers from two poses on) with a
        start's static pose as its first."""
        R, T = static.R_obj2glob, static.T_obj2glob_mm
        arm = R @ self.centre
        self._still.reset(presumed=True)
        self._still.add(R, arm + T, contract_covariance(static.covariance, -arm))

    def _fit_motion(self, planes: PlaneSet, R: FloatArray, T: FloatArray) -> Estimate | None:
        """Pose and motion fitted to one cycle's crossings alone from the pose (R, T), with
        the broad motion prior of a start; None when the fit is inconsistent with the noise."""
        sig = np.concatenate([
            np.repeat(np.asarray(level, dtype=np.float64), 3)
            for level in self.settings.start_sigma[: self.settings.order]
        ])
        guess = MotionState(
            t_s=float(np.mean(planes.time_s)), R=R, x_mm=R @ self.centre + T,
            deriv=np.zeros((self.settings.order, 6)), cov=np.eye(self.dim),
        )
        info = np.zeros((self.dim, self.dim))  # no pose prior: this cycle's crossings fix it
        info[self.motion, self.motion] = np.diag(1.0 / sig**2)
        est = self._solve(planes, guess, guess, info)
        if est is None or est.chi2 > self._chi2_gate(len(planes)):
            return None
        return est

    def _moving(self, state: MotionState) -> bool:
        """Whether a state's angular rate and velocity differ from zero beyond their
        covariance (chi-square, 6 dof, the stillness test's false alarm)."""
        rate = state.deriv[0]
        try:
            chi2 = float(rate @ np.linalg.solve(state.cov[RATE, RATE], rate))
        except np.linalg.LinAlgError:
            return False
        return chi2 > self._still.gate

    def _tracked_motion(self) -> bool:
        """Whether the track, before a restart within it, knew the body to be moving: its
        motion confirmed (not a moving start still awaiting confirmation, whose motion
        may be invented) and its rate significant."""
        return self.state is not None and not self._unconfirmed and self._moving(self.state)

    def _moving_seed(
        self, planes: PlaneSet, start_value: PoseSolution | None = None
    ) -> tuple[FloatArray, FloatArray] | None:
        """Best static fit from the static solver's seeds, chi2 unchecked (blurred by motion).

        Only with ``MOVING_START_PLANES`` distinct planes: the joint fit that follows
        must have the redundancy to reject a wrong root (the static solver, which
        refuses ambiguous roots, has already failed on this cycle).

        With a ``start_value`` (the track's newest pose, `_start_value`) the fit from it
        is taken when it ends within the body's RMS radius of it: the root nearest the
        body's pose of a cycle ago is the body's, as the static solver takes the one
        nearest its prior. Only when it ends farther do the seeds decide: refining all
        of them cost 15 ms a cycle where a misfitting calibration made every cycle a
        restart.
        """
        used = np.unique(planes.receiver)
        if _distinct_planes(planes) < MOVING_START_PLANES:
            return None
        if collinear_reason(self.receivers, used) is not None:
            return None
        rows = Rows(planes, self.receivers[planes.receiver])
        radius = max(rms_radius(self.receivers[used]), 1.0)
        if start_value is not None:
            R1, T1 = start_value.R_obj2glob, start_value.T_obj2glob_mm
            near = refine(rows, R1[None], T1[None], radius_mm=radius, lambda0=1e-3)
            moved = (self.receivers[used] @ (near.R[0] - R1).T) + (near.T[0] - T1)
            if (
                near.converged[0] and near.fan_side_ok[0] and np.isfinite(near.chi2[0])
                and float(np.max(np.linalg.norm(moved, axis=1))) <= self.radius
            ):
                return near.R[0], near.T[0]
        R0, T0 = seed_poses(planes, self.receivers)
        fit = refine(rows, R0, T0, radius_mm=radius, lambda0=1e-3)
        ok = np.flatnonzero(fit.converged & fit.fan_side_ok & np.isfinite(fit.chi2))
        if ok.size == 0:
            return None
        k = int(ok[np.argmin(fit.chi2[ok])])
        return fit.R[k], fit.T[k]

    def _update(
        self,
        planes: PlaneSet,
        sub: PlaneSet,
        centred: FloatArray,
        rows: IntArray,
        lin: Linearised,
        pred: MotionState,
        static_solve: StaticSolve,
    ) -> TrackResult:
        """The filter update with the cycle's crossings ``rows`` (those that passed the
        gate; ``sub`` holds them, ``centred`` and ``lin`` are theirs), and what it
        publishes. When still, the static solver gets the whole cycle, gated rows
        included: a still body gets exactly its answer.
        """
        used = np.unique(sub.receiver)
        determined = self._determined(sub, used, lin)
        post = self._solve(sub, pred, pred, pred.information, lin, centred)
        # The crossings' chi2 at the update has up to n dof (the prior fixes the pose too).
        if determined and (post is None or post.chi2 > self._chi2_gate(len(sub), 0)):
            # the prediction misled the fit
            return self._start(sub, rows, static_solve, self._tracked_motion())
        if post is None:
            self._forget_stillness()
            return TrackResult(Insufficient(METHOD_TRACK, "the track update failed"))
        checked = self._first_order(sub, centred, post, pred.information)
        if isinstance(checked, Insufficient):
            return TrackResult(checked)
        post = checked
        if not determined:
            self.state = post.state
            self._forget_stillness()
            out = self._within_bounds(self._pose(post, used, rows, METHOD_TRACK, "track"), len(sub))
            if self._unconfirmed and isinstance(out.solution, PoseSolution):
                out = TrackResult(Insufficient(METHOD_TRACK, _UNCONFIRMED))
            return replace(out, determined=False)
        if self._unconfirmed:
            self._unconfirmed -= 1
            self.state = post.state
            if self._unconfirmed:
                return TrackResult(Insufficient(METHOD_TRACK, _UNCONFIRMED))
        was_still = self._was_still
        st = post.state
        self._was_still = still = self._still.add(st.R, st.x_mm, st.cov[POSE, POSE])
        if was_still and not still:
            # Leaving stillness is a manoeuvre the still track's small motion covariance
            # would lag behind: redo the update with the process noise scaled up.
            scaled = self._predict(pred.t_s, self.settings.manoeuvre_scales[1])
            redone = self._solve(sub, scaled, scaled, scaled.information, lin, centred)
            if redone is not None:
                checked = self._first_order(sub, centred, redone, scaled.information)
                if isinstance(checked, Insufficient):
                    return TrackResult(checked)
                post = checked
        self.state = post.state
        sol = self._solution(post, used, rows, METHOD_TRACK)
        if still:  # the track's pose is only the static solver's prior then
            static = static_solve(planes, sol)
            if isinstance(static, PoseSolution):
                self._still_pose = self._static_ref = static
                return _still(static)
        return replace(self._motion_of(sol, "track"), manoeuvre=was_still and not still)

    def _first_order(
        self, sub: PlaneSet, centred: FloatArray, post: Estimate, prior_info: FloatArray
    ) -> Estimate | Insufficient:
        """The update ``post`` with its covariance checked over its own 1-sigma region, as
        the static solver checks a fit (`update.linearity_factor`, the same rule and limit:
        `all_planes.MAX_LINEARITY_FACTOR`): unchanged where the cheap bound allows no change
        worth correcting, the whole state covariance inflated by the factor where the
        covariance grows across the region, and where that needs more than the limit, no
        estimate: the track is dropped and the refusal is the cycle's answer.

        Why the whole state and the track itself: the update's covariance is the next
        cycle's prior. A covariance stated at an estimate that landed where a near-critical
        geometry's information is large (receivers 1, 3, 5 by one transmitter each, 3.5 m
        from both) made each prior too tight, the next update trusted it, and the track of
        a still body drifted 1-3 mm at a stated 0.35-0.5 mm (NEES mean 50). A track whose
        pose its crossings no longer fix to first order carries nothing a restart would not
        rebuild honestly."""
        st = post.state
        cov = st.cov[POSE, POSE]
        if not nonlinearity_bound(cov, _stiffness(post.lin.info, cov, self.radius),
                                  self.radius) > LINEAR_GATE:  # fmt: skip
            return post
        factor = linearity_factor(
            sub, centred, post, prior_info, self.radius, MAX_LINEARITY_FACTOR
        )
        if not factor <= MAX_LINEARITY_FACTOR:
            self.state = None
            self._unconfirmed = 0
            self._forget_stillness()
            return Insufficient(
                METHOD_TRACK,
                f"not determined to first order: across its own 1-sigma region the track's "
                f"covariance from {len(sub)} planes grows by a factor {factor:.3g} "
                f"(> {MAX_LINEARITY_FACTOR:g}), so no covariance at the estimate describes "
                "the pose's uncertainty (a near-critical geometry); track dropped",
            )
        if factor > 1.0:
            post = replace(post, state=replace(st, cov=st.cov * factor))
        return post

    def _within_bounds(self, out: TrackResult, n_planes: int) -> TrackResult:
        """A track-only pose, or Insufficient when its 1-sigma exceeds the bounds."""
        s = out.solution
        assert isinstance(s, PoseSolution)
        lim = self.settings
        std_p, std_r = float(np.max(s.std_position_mm)), float(np.max(s.std_rotation_deg))
        excess = max(std_p / lim.max_position_std_mm, std_r / lim.max_rotation_std_deg)
        if excess <= 1.0:
            return out
        lost = excess > lim.lose_factor
        if lost:  # far beyond linear: the track is no longer worth continuing
            self.state = None
        return TrackResult(Insufficient(
            METHOD_TRACK,
            f"{n_planes} plane(s) do not fix a pose and the track's 1-sigma "
            f"({std_p:.3g} mm, {std_r:.3g} deg) exceeds the bound "
            f"({lim.max_position_std_mm} mm, {lim.max_rotation_std_deg} deg)"
            + ("; track lost" if lost else ""),
        ))

    # ------------------------------------------------------------------ helpers
    def _predict(self, t: float, scale: float = 1.0) -> MotionState:
        assert self.state is not None
        s = self.settings
        return predict(self.state, t, s.psd_mm * scale, s.psd_rad * scale)

    def _centred(self, planes: PlaneSet) -> FloatArray:
        out: FloatArray = self.receivers[planes.receiver] - self.centre
        return out

    def _solve(
        self,
        planes: PlaneSet,
        start: MotionState,
        prior: MotionState,
        info: FloatArray,
        lin: Linearised | None = None,
        centred: FloatArray | None = None,
    ) -> Estimate | None:
        centred = self._centred(planes) if centred is None else centred
        return solve(planes, centred, start, prior, info, radius_mm=self.radius, lin=lin)

    def _chi2_gate(self, n: int, unknowns: int = 6) -> float:
        return chi2_gate(n - unknowns) * VARIANCE_ALLOWANCE

    def _determined(self, planes: PlaneSet, used: IntArray, lin: Linearised) -> bool:
        """Whether the rows fix a pose alone: the static solver's data requirement, counting
        a plane seen twice in one cycle (a faster transmitter's second revolution) once."""
        if _distinct_planes(planes) < 6:
            return False
        if collinear_reason(self.receivers, used) is not None:
            return False
        return condition(lin.info[POSE, POSE], self.radius) <= MAX_CONDITION

    def _forget_stillness(self) -> None:
        self._still.reset()
        self._was_still = False

    def _pose(
        self, est: Estimate, used: IntArray, rows: IntArray, method: str, source: Source
    ) -> TrackResult:
        """The estimate as a PoseSolution with the track's motion (see `_solution`)."""
        return self._motion_of(self._solution(est, used, rows, method), source)

    def _solution(
        self, est: Estimate, used: IntArray, rows: IntArray, method: str
    ) -> PoseSolution:
        """The estimate as a PoseSolution (contract parametrisation); ``used``: the
        receivers of its crossings (sorted, unique)."""
        st = est.state
        arm = st.R @ self.centre  # reference point minus object origin
        cov = contract_covariance(st.cov[POSE, POSE], arm)
        return make_pose(
            method, st.R, st.x_mm - arm, cov, est.lin.r,
            tuple(used.tolist()), rows, st.t_s,
            chi2=est.chi2, iterations=est.iterations,
        )

    def _motion_of(self, sol: PoseSolution, source: Source = "cycle") -> TrackResult:
        """A result carrying the track's current motion, for the object origin."""
        st = self.state
        if st is None:
            return TrackResult(sol, source)
        arm = st.R @ self.centre
        return TrackResult(
            sol, source,
            velocity_mm_s=st.v - cross(st.omega, arm),
            angular_rate_deg_s=np.degrees(st.omega),
        )


def _fit_factor(fit: PoseSolution) -> float:
    """A static fit's a-posteriori variance factor, chi2 over its ``n_planes - 6`` degrees
    of freedom, at least 1 (1 without any: nothing to scale by)."""
    dof = fit.n_planes - 6
    factor = fit.chi2 / dof if dof > 0 else 1.0
    return max(factor, 1.0) if np.isfinite(factor) else 1.0


def _stiffness(info: FloatArray, cov: FloatArray, radius_mm: float) -> float:
    """`model.nonlinearity_bound`'s condition number for a filter update: the root of the
    largest eigenvalue of the cycle's pose information times the largest of the posterior
    pose covariance (both scaled as `model.information` scales them, rotation by the
    radius). How far a relative change of the crossings' Jacobian can move the posterior's
    smallest singular value; for a fit without prior (covariance the information's inverse)
    it is the static condition number the bound takes."""
    scale = np.array([radius_mm] * 3 + [1.0] * 3)
    ratio = np.outer(scale, scale)
    top_info = float(np.linalg.eigvalsh(info[POSE, POSE] / ratio)[-1])
    top_cov = float(np.linalg.eigvalsh(cov * ratio)[-1])
    return float(np.sqrt(max(top_info * top_cov, 0.0)))


def _distinct_planes(planes: PlaneSet) -> int:
    """All the cycle's planes, each (receiver, transmitter, fan) counted once."""
    return int(distinct_planes(planes)[1].sum())


def _still(static: PoseSolution, rows: IntArray | None = None) -> TrackResult:
    """The static solver's pose of a still body: its model is zero motion, so is its report.

    ``rows``: the cycle's rows the static solver was given, None when it had them all
    (its row indices are the cycle's then: nothing to map, on every still cycle).
    """
    zero = np.zeros(3)
    sol = static if rows is None else _reindex(static, rows)
    return TrackResult(sol, "cycle", zero, zero.copy(), still=True)


def _reindex(sol: PoseSolution, rows: IntArray) -> PoseSolution:
    """A solution on a subset of rows with its row indices mapped back to the cycle's."""
    return replace(sol, plane_rows=rows[sol.plane_rows], outliers=rows[sol.outliers])
