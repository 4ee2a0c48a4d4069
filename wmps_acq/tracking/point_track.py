"""The motion track of a single receiver located as a point (``[[points]]``, a probe).

A point's crossings of one cycle happen at different instants (up to a revolution
apart across transmitters), so a moving probe does not lie on one point: located as
still it is published millimetres off at a stated 1-sigma of hundredths (0.74 mm at
0.05 mm for a probe at 30 mm/s, 23 mm at 1 m/s), and with the usual 4 planes the
chi2 test has one degree of freedom and misses most of it. One cycle cannot tell
the motion (4-6 planes for 3 coordinates); the point's recent cycles can.

`PointTracker` keeps the point's position and motion (velocity, acceleration, jerk:
`TrackerSettings.order` levels, white noise on the next with PSD
`TrackerSettings.psd_mm`, the objects' tracker's own motion model) from every
crossing at its own time (a linear Kalman filter: the model is linear in the state).
Each cycle, the track is predicted to the mean time of the cycle's crossings and the
point is located from **this cycle's planes** with the predicted motion as a prior
(`solvers.locate.locate_point` with a `MotionPrior`): every crossing is moved to that
instant, the position is the cycle's own (no prior on it) and its covariance carries
the motion's uncertainty. The point is published only when that 1-sigma is within
``[tracking] max_position_std_mm``: a start (the first cycle, or the first after a gap
or a restart) has no motion to go by and publishes nothing until the track knows it.

A still point is best located as still (no motion states to estimate: the motion
prior adds ~40 % (15-70 %) to a still probe's 1-sigma on the seed setup): while the
point's static fixes of the last ``still_cycles`` cycles do not move (the objects'
`StillnessTest` on positions: has the newest moved from the mean of the others, or
the mean of the newer half from the older half; chi-square, 3 dof, ``still_alpha``
each), the static fix itself is published, exactly what the service gave before; the
track is still updated every cycle, ready for the point to move. That test answers
"still" only with a full window: one cycle's few crossings cannot tell a moving point
from a still one, and two fixes only catch ~10 mm/s on the seed setup (fixes of
~0.05 mm 1-sigma, 33 ms apart), where a still fit is blurred by ~4 sigma; ten catch
~1 mm/s (blur ~0.4 sigma). The fixes of a moving point are blurred but their mean
follows it, which is all the test needs.

Each crossing is gated against the prediction (the objects' tracker's rules,
`PointTracker._gate`): a reflection is left out and the point located from the
others, where the cycle's own chi2 (1 dof with 4 planes) could tell that a crossing
is wrong but not which. Crossings that contradict the prediction together are a
manoeuvre (its process noise scaled up); a cycle that no prediction explains
restarts the track. A cycle that cannot be located (too few planes) still updates
the track when consistent with it, so a probe briefly seen by one transmitter keeps
its motion. A gap longer than ``max_gap_s`` restarts the track and the stillness test.

Pure maths and bookkeeping; no clock, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import cache

import numpy as np
from numpy.typing import NDArray

from wmps_acq.geometry import FloatArray, IntArray, PlaneSet
from wmps_acq.solvers.locate import (
    METHOD,
    MotionPrior,
    fit_with_prior,
    locate_point,
    motion_design,
    scaled_inverse,
)
from wmps_acq.solvers.model import chi2_gate, sigma_mm
from wmps_acq.solvers.result import Insufficient, PointSolution
from wmps_acq.tracking.state import process_noise as body_process_noise
from wmps_acq.tracking.stillness import StillnessTest
from wmps_acq.tracking.tracker import TrackerSettings

#: A cycle whose gate, at every process-noise scale, rejects more crossings than
#: reflections explain still updates the track with the others while they are at least
#: this share of it (and agree with it): a point has 4-6 crossings, so two reflections in
#: one cycle is not a refuted track, and a restart costs ~4 cycles without a point.
HELD_FRACTION = 0.5
#: Why a (re)started track publishes nothing yet.
START_REASON = (
    "a start: the point's motion is not known yet (one cycle's few crossings cannot tell "
    "a moving point from a still one)"
)


@dataclass(frozen=True)
class PointState:
    """The track at ``t_s``: ``z = [x, velocity, acceleration, ...]`` (mm, mm/s^k, global
    axes, level-major) and its covariance."""

    t_s: float
    z: FloatArray
    cov: FloatArray

    @property
    def order(self) -> int:
        return self.z.size // 3 - 1

    @property
    def velocity_mm_s(self) -> FloatArray:
        out: FloatArray = self.z[3:6].copy()
        return out


@dataclass(frozen=True)
class PointStep:
    """What one cycle gave: the point (or why none) and the track's velocity then.

    ``restarted``: the track was (re)started on this cycle; ``still``: the point is still
    and the solution is its static fix.
    """

    solution: PointSolution | Insufficient
    velocity_mm_s: FloatArray | None = None
    restarted: bool = False
    still: bool = False
    gated_rows: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))


def transition(dt: float, order: int) -> FloatArray:
    """The state's transition over ``dt`` s: each level moves with the higher ones,
    ``d_k' = sum_{m >= k} d_m dt^(m-k) / (m-k)!``, per axis."""
    f = np.zeros((order + 1, order + 1))
    for k in range(order + 1):
        for m in range(k, order + 1):
            f[k, m] = dt ** (m - k) / math.factorial(m - k)
    out: FloatArray = np.asarray(np.kron(f, np.eye(3)), dtype=np.float64)
    return out


def process_noise(dt: float, order: int, psd: float) -> FloatArray:
    """Discrete process noise over ``dt`` s of white noise on the (order+1)-th derivative
    with PSD ``psd`` per axis: the position part of the objects' tracker's
    (`state.process_noise`, compiled), the rotation's left out."""
    full = body_process_noise(abs(dt), order, psd, 0.0)
    out: FloatArray = full[np.ix_(_positions(order), _positions(order))]
    return out


@cache
def _positions(order: int) -> IntArray:
    """Where the position components of each derivative level sit in the objects' state
    (per level: rotation, then position)."""
    out: IntArray = np.concatenate([np.arange(6 * k + 3, 6 * k + 6) for k in range(order + 1)])
    return out


def predict(state: PointState, t_s: float, psd: float) -> PointState:
    """The track propagated to ``t_s``, its covariance grown by the process noise."""
    dt = t_s - state.t_s
    F = transition(dt, state.order)
    cov = F @ state.cov @ F.T + process_noise(dt, state.order, psd)
    return PointState(t_s, F @ state.z, 0.5 * (cov + cov.T))


def motion_prior(state: PointState) -> MotionPrior:
    """The motion part of a (predicted) track, as `locate_point` takes it: its marginal
    (the position is left to the cycle's planes)."""
    k = state.order
    return MotionPrior(state.t_s, state.z[3:].reshape(k, 3).copy(), state.cov[3:, 3:].copy())


class PointTracker:
    """Track of one ``[[points]]`` receiver; see the module docstring."""

    def __init__(self, settings: TrackerSettings) -> None:
        self.settings = settings
        self.order = settings.order
        self.state: PointState | None = None
        self._still = StillnessTest(settings.still_cycles, settings.still_alpha, rotation=False)

    def step(self, planes: PlaneSet) -> PointStep:
        """One cycle's crossings of the point in, its position out: the static fix while the
        point is still, else the motion-compensated one (module docstring)."""
        n = len(planes)
        if n == 0:
            return PointStep(Insufficient(METHOD, "no valid plane crossing"))
        t = float(planes.time_s.sum() / n)
        static = locate_point(planes)  # also refuses non-finite planes
        if not (
            math.isfinite(t)
            and np.all(np.isfinite(planes.normals))
            and np.all(np.isfinite(planes.offsets))
        ):  # never let a NaN into the track
            return PointStep(static if math.isfinite(t) else Insufficient(
                METHOD, "non-finite crossing time"
            ))
        if self.state is not None and abs(t - self.state.t_s) > self.settings.max_gap_s:
            self.state = None  # unseen for a while: it may have moved meanwhile
            self._still.reset()
        moving = self._start(planes, t) if self.state is None else self._moving_step(planes, t)
        if isinstance(static, PointSolution) and self._still.add_point(
            static.position_mm, static.covariance_mm2
        ):
            # the static fix had every crossing (its own outlier test decides)
            return replace(
                moving, solution=static, velocity_mm_s=np.zeros(3), still=True,
                gated_rows=np.zeros(0, dtype=np.int64),
            )
        return moving

    def _moving_step(self, planes: PlaneSet, t: float) -> PointStep:
        """The cycle located with the track's predicted motion, and the track's update."""
        pred, keep, update = self._gate(planes, t)
        if update is None:  # no prediction explains the cycle: the track is lost
            return self._start(planes, t)
        rows = np.flatnonzero(keep)
        gated = np.flatnonzero(~keep)
        sub = planes if gated.size == 0 else planes.select(rows)
        sol = locate_point(sub, motion=motion_prior(pred))
        self.state = update  # the crossings agree with the track: it learns from them
        if isinstance(sol, Insufficient):  # too few planes for a point: the track bridges
            return PointStep(sol, gated_rows=gated)
        if sol.plane_rows.size != rows.size:  # the location dropped a crossing of its own
            again = self._update(pred, sub.select(sol.plane_rows))
            if again is not None:
                self.state = again
        sol = replace(sol, plane_rows=rows[sol.plane_rows])
        velocity = self.state.velocity_mm_s
        bound = self.settings.max_position_std_mm
        std = float(np.max(sol.std_mm))
        if std > bound:
            return PointStep(
                Insufficient(
                    METHOD,
                    f"the point's motion is not known well enough to compensate: its "
                    f"1-sigma {std:.3g} mm exceeds the bound ({bound} mm)",
                ),
                velocity, gated_rows=gated,
            )
        return PointStep(sol, velocity, gated_rows=gated)

    def _gate(
        self, planes: PlaneSet, t: float
    ) -> tuple[PointState, NDArray[np.bool_], PointState | None]:
        """The prediction to ``t``, the crossings that pass the gate against it, the track's
        update with them (the objects' tracker's rules).

        Each crossing's innovation is tested with its predicted variance (``h P h^T +
        sigma^2``; chi-square, 1 dof, ``gate_alpha``): a reflection or a wrong transmitter
        fails it, and with the track's prediction this holds for a point seen by 4
        planes, whose own chi2 (1 dof) can tell that a crossing is wrong but not which.
        More rejected crossings than reflections explain (``manoeuvre_gated``), or those
        that pass jointly inconsistent with the prediction (the update's chi-square, n
        dof, ``manoeuvre_alpha``), is a manoeuvre: the next of ``manoeuvre_scales``. At
        the last, the crossings that pass update the track if they are at least half and
        agree with it (two reflections among a point's four crossings are not a lost
        track); otherwise the update is None: the track is lost.
        """
        assert self.state is not None
        s = self.settings
        n = len(planes)
        H, basis = motion_design(planes, t, self.order)
        keep = np.ones(n, dtype=bool)
        for scale in s.manoeuvre_scales:
            pred = predict(self.state, t, s.psd_mm * scale)
            q = basis @ pred.z.reshape(self.order + 1, 3)
            r = H @ pred.z + planes.offsets
            var = np.einsum("ij,jk,ik->i", H, pred.cov, H) + sigma_mm(planes, q) ** 2
            keep = r * r <= chi2_gate(1, s.gate_alpha) * var
            kept = int(np.count_nonzero(keep))
            if kept == 0 or s.beyond_reflections(n - kept, n):
                continue
            update = self._update(pred, planes if kept == n else planes.select(keep))
            if update is not None:
                return pred, keep, update
        kept = int(np.count_nonzero(keep))
        if kept and n - kept <= HELD_FRACTION * n:  # a few bad crossings: no restart
            return pred, keep, self._update(pred, planes.select(keep))
        return pred, keep, None

    def _update(self, pred: PointState, planes: PlaneSet) -> PointState | None:
        """The track updated with ``planes`` (each crossing at its own time: a linear Kalman
        update); None when they are inconsistent with the prediction (its chi-square is the
        joint innovation's, n dof, ``manoeuvre_alpha``) or a transmitter lies on the point."""
        fit = fit_with_prior(planes, pred.t_s, pred.z, scaled_inverse(pred.cov))
        if fit is None or fit.chi2 > chi2_gate(len(planes), self.settings.manoeuvre_alpha):
            return None
        return PointState(pred.t_s, fit.z, fit.cov)

    def _start(self, planes: PlaneSet, t: float) -> PointStep:
        """(Re)start on one cycle: located with a broad motion prior (nothing known:
        `TrackerSettings.start_sigma`'s linear levels), which starts the track; nothing is
        published (`START_REASON`)."""
        self.state = None
        sig = np.concatenate([
            np.repeat(float(level[1]), 3) for level in self.settings.start_sigma[: self.order]
        ])
        prior = MotionPrior(t, np.zeros((self.order, 3)), np.diag(sig**2))
        sol = locate_point(planes, motion=prior)
        if isinstance(sol, Insufficient):
            return PointStep(sol)
        mean, info = prior.information()
        fit = fit_with_prior(planes.select(sol.plane_rows), t, mean, info)
        if fit is None:
            return PointStep(Insufficient(METHOD, "a plane's transmitter lies on the point"))
        self.state = PointState(t, fit.z, fit.cov)
        return PointStep(Insufficient(METHOD, START_REASON), restarted=True)
