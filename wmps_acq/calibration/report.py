"""What a calibration is worth: residuals per transmitter, bar-length errors, coverage.

Pure functions over a `BundleResult`. The bar check is independent of the bar
constraint: each bar end is re-intersected from its own planes with the
calibrated transmitters and the distance compared with the bar's length, the
way a scale-bar acceptance test (VDI/VDE 2634 style) does it. Coverage is the
extent of the bar ends along their principal axes and the fraction of a 3x3x3
grid over them that the bar visited: a calibration is only good where the bar
has been.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from wmps_acq.calibration.bundle import BundleResult
from wmps_acq.calibration.chain import intersect_planes
from wmps_acq.calibration.model import CalibrationProblem
from wmps_acq.geometry import FloatArray, IntArray, PlaneSet
from wmps_acq.solvers import PointSolution, locate_point
from wmps_acq.solvers.calibration_error import point_calibration_covariance

RAD_TO_ARCSEC = 180.0 / np.pi * 3600.0
#: The smallest principal extent of the bar ends below this fraction of the largest is thin.
THIN_RATIO = 0.25
#: Cells of the 3x3x3 grid over the bar ends that must be visited, as a fraction.
MIN_OCCUPANCY = 0.5
GRID = 3
#: Bar direction spread (eigenvalues of the mean of d d^T, sorted): below this the bar
#: stayed (nearly) parallel to one line (second eigenvalue) or one plane (third).
MIN_DIRECTION_SPREAD = 0.02


@dataclass(frozen=True)
class TransmitterStats:
    """Per transmitter: crossings used and rejected, the median distance of the bar ends
    it saw (mm: a cell the engineer knows, so a bar length ten times off shows as a cell
    ten times too large, which the residuals hardly do), scan-angle residuals (arcsec),
    point-to-plane residuals (mm) and the 1-sigma of its extrinsics (degrees about the
    gauge axes, mm). With refined intrinsics, ``intrinsic_std`` holds the 1-sigma of the
    n1 tilt, n2 tilt, n2 azimuth (rad) and delta_d (mm), ``delta_d_mm`` its estimate."""

    id: int
    n_crossings: int
    n_outliers: int
    range_mm: float
    rms_arcsec: float
    max_arcsec: float
    rms_mm: float
    rotation_std_deg: FloatArray
    translation_std_mm: FloatArray
    delta_d_mm: float
    intrinsic_std: FloatArray | None


@dataclass(frozen=True)
class BarStats:
    """Independently re-measured bar lengths minus the nominal length (mm)."""

    errors_mm: FloatArray

    @property
    def rms_mm(self) -> float:
        return float(np.sqrt(np.mean(self.errors_mm**2))) if self.errors_mm.size else np.nan

    @property
    def mean_mm(self) -> float:
        return float(np.mean(self.errors_mm)) if self.errors_mm.size else np.nan

    @property
    def p95_abs_mm(self) -> float:
        """95th percentile of |error| (mm)."""
        return float(np.percentile(np.abs(self.errors_mm), 95)) if self.errors_mm.size else np.nan

    @property
    def max_abs_mm(self) -> float:
        return float(np.max(np.abs(self.errors_mm))) if self.errors_mm.size else np.nan


@dataclass(frozen=True)
class Coverage:
    """Where the bar went: principal extents (mm) and axes (rows) of its ends, the
    visited fraction of a 3x3x3 grid over them and the bar direction spread."""

    extent_mm: FloatArray
    axes: FloatArray
    occupancy: float
    direction_spread: FloatArray


@dataclass(frozen=True)
class VolumeUncertainty:
    """What the calibration's own uncertainty leaves a single receiver located where the
    bar went (its ends' planes, the joint covariance; `solvers.calibration_error`): the
    1-sigma of its position's error, ``sqrt(trace)`` of the 3x3, per located point (mm).
    A bias every later measurement there shares, not noise."""

    std_mm: FloatArray

    @property
    def median_mm(self) -> float:
        return float(np.median(self.std_mm))

    @property
    def p95_mm(self) -> float:
        return float(np.percentile(self.std_mm, 95))

    @property
    def max_mm(self) -> float:
        return float(np.max(self.std_mm))


@dataclass(frozen=True)
class CalibrationReport:
    """Everything the user should see about a calibration, plus its warnings."""

    transmitters: list[TransmitterStats]
    bar: BarStats
    coverage: Coverage
    volume: VolumeUncertainty
    sigma0: float
    rms_mm: float
    warnings: list[str]


def direction_spread(points: FloatArray, bar_a: IntArray, bar_b: IntArray) -> FloatArray:
    """Eigenvalues (descending, sum 1) of the mean ``d d^T`` of the bar directions."""
    d = points[bar_b] - points[bar_a]
    d = d[np.all(np.isfinite(d), axis=1)]
    if len(d) == 0:
        return np.zeros(3)
    u = d / np.linalg.norm(d, axis=1, keepdims=True)
    spread: FloatArray = np.linalg.eigvalsh(u.T @ u / len(u))[::-1]
    return spread


def coverage(points: FloatArray, spread: FloatArray) -> Coverage:
    """Principal extents and grid occupancy of the located points (mm)."""
    p = points[np.all(np.isfinite(points), axis=1)]
    centred = p - p.mean(axis=0)
    _, eigvec = np.linalg.eigh(centred.T @ centred / max(len(p), 1))
    axes = eigvec[:, ::-1].T
    local = centred @ axes.T
    lo, hi = local.min(axis=0), local.max(axis=0)
    cells = np.clip(((local - lo) / np.maximum(hi - lo, 1e-9) * GRID).astype(int), 0, GRID - 1)
    visited = len({tuple(c) for c in cells.tolist()})
    return Coverage(hi - lo, axes, visited / GRID**3, spread)


def build_report(
    problem: CalibrationProblem, result: BundleResult, held: Sequence[FloatArray | None] = ()
) -> CalibrationReport:
    """Statistics and warnings for an adjusted session; ``held`` each transmitter's held
    intrinsics' stated covariance, where one is."""
    c = problem.crossings
    stats = []
    for k, tid in enumerate(problem.intrinsics.ids.tolist()):
        mine = c.transmitter == k
        res = result.angle_residuals[mine & result.used] * RAD_TO_ARCSEC
        dist = result.distance_residuals[mine & result.used]
        std = np.sqrt(np.diag(result.covariance[k]))
        ranges = np.linalg.norm(result.points[c.point[mine & result.used]] - result.T[k], axis=1)
        ranges = ranges[np.isfinite(ranges)]  # a bar end left out as undetermined is NaN
        stats.append(TransmitterStats(
            id=tid,
            n_crossings=int(res.size),
            n_outliers=int(np.count_nonzero(mine & ~result.used)),
            range_mm=float(np.median(ranges)) if ranges.size else np.nan,
            rms_arcsec=float(np.sqrt(np.mean(res**2))) if res.size else np.nan,
            max_arcsec=float(np.max(np.abs(res))) if res.size else np.nan,
            rms_mm=float(np.sqrt(np.mean(dist**2))) if dist.size else np.nan,
            rotation_std_deg=np.degrees(std[:3]),
            translation_std_mm=std[3:],
            delta_d_mm=float(result.intrinsics.delta_d_mm[k]),
            intrinsic_std=None if result.intrinsic_std is None else result.intrinsic_std[k],
        ))
    used = dataclasses.replace(problem, crossings=c.select(result.used))
    free = intersect_planes(used, result.R, result.T, result.intrinsics)
    lengths = np.linalg.norm(free[problem.bar_a] - free[problem.bar_b], axis=1)
    bar = BarStats(lengths[np.isfinite(lengths)] - problem.bar_length_mm)
    spread = direction_spread(result.points, problem.bar_a, problem.bar_b)
    cov = coverage(result.points[np.concatenate([problem.bar_a, problem.bar_b])], spread)
    dist = result.distance_residuals[result.used]
    rms_mm = float(np.sqrt(np.mean(dist**2))) if dist.size else np.nan
    warnings = _warnings(stats, cov, result.sigma0)
    volume = volume_uncertainty(used, result, held)
    return CalibrationReport(stats, bar, cov, volume, result.sigma0, rms_mm, warnings)


def volume_uncertainty(
    problem: CalibrationProblem, result: BundleResult, held: Sequence[FloatArray | None] = ()
) -> VolumeUncertainty:
    """`VolumeUncertainty` of every point of ``problem`` (its crossings used) that its
    planes locate, with the adjusted transmitters and their joint covariance (their
    intrinsics' too: refined, or ``held`` with what the extrinsics absorbed of them)."""
    joint = result.calibration_covariance
    if joint is not None:
        array = result.intrinsics.with_extrinsics(result.R, result.T, joint)
    else:
        array = result.intrinsics.with_extrinsics(
            result.R, result.T, result.extrinsic_covariance, held, result.intrinsic_response
        )
    c = problem.crossings
    normals, offsets, tangents, pivots = array.planes(c.transmitter, c.plane, c.theta)
    order = np.argsort(c.point, kind="stable")
    starts = np.flatnonzero(np.diff(c.point[order], prepend=-1))
    std = []
    for rows in np.split(order, starts[1:]):
        n = rows.size
        planes = PlaneSet(
            normals[rows], offsets[rows], tangents[rows], pivots[rows],
            receiver=np.zeros(n, dtype=np.int64), transmitter=array.ids[c.transmitter[rows]],
            plane=c.plane[rows] + 1, time_s=np.zeros(n), sigma_theta_rad=c.sigma_theta[rows],
        )  # fmt: skip
        # the calibration's own exact crossings, located for their uncertainty alone: no
        # reflection to guard against, so a crossing no other checks is kept
        point = locate_point(planes, min_redundancy=0.0)
        if isinstance(point, PointSolution):
            covariance = point_calibration_covariance(planes, point, array)
            if covariance is not None:
                std.append(math.sqrt(float(np.trace(covariance))))
    return VolumeUncertainty(np.array(std))


def _warnings(stats: list[TransmitterStats], cov: Coverage, sigma0: float) -> list[str]:
    out = []
    extent = cov.extent_mm
    if extent[2] < THIN_RATIO * extent[0]:
        axis = np.round(cov.axes[2], 2).tolist()
        out.append(
            f"coverage is thin: the bar ends span {extent[0]:.0f} x {extent[1]:.0f} x "
            f"{extent[2]:.0f} mm, only {extent[2]:.0f} mm along {axis}; measurements away "
            f"from that layer are extrapolated"
        )
    if cov.occupancy < MIN_OCCUPANCY:
        out.append(
            f"coverage is thin: the bar visited {cov.occupancy:.0%} of a {GRID}x{GRID}x{GRID} "
            f"grid over its volume; move it through the empty regions too"
        )
    if cov.direction_spread[2] < MIN_DIRECTION_SPREAD:
        out.append("the bar stayed nearly parallel to one plane: tilt it out of that plane too")
    if sigma0 > 1.5:
        out.append(
            f"residuals are {sigma0:.2f} times their stated sigma: the angular noise is larger "
            f"than assumed or the model does not fit (uncertainties were scaled accordingly)"
        )
    for s in stats:
        if s.n_outliers > 0.05 * max(s.n_crossings, 1):
            out.append(f"transmitter {s.id}: {s.n_outliers} crossings rejected as outliers")
    return out


def format_report(report: CalibrationReport) -> str:
    """The report as text for the terminal (units in every column header)."""
    lines = [f"sigma0 (a-posteriori, 1 = as stated): {report.sigma0:.3f}",
             "transmitter  crossings  outliers  range[m]  rms[arcsec]  max[arcsec]  rms[mm]  "
             "rot_std[arcsec x,y,z]       trans_std[mm x,y,z]"]
    for s in report.transmitters:
        rot = " ".join(f"{v * 3600:6.2f}" for v in s.rotation_std_deg)
        tra = " ".join(f"{v:7.4f}" for v in s.translation_std_mm)
        lines.append(f"{s.id:>11}  {s.n_crossings:>9}  {s.n_outliers:>8}  "
                     f"{s.range_mm / 1000:>8.2f}  {s.rms_arcsec:>11.2f}  "
                     f"{s.max_arcsec:>11.2f}  {s.rms_mm:7.4f}  {rot}   {tra}")
    for s in report.transmitters:
        if s.intrinsic_std is not None:
            tilt1, tilt2, azimuth2 = (v * RAD_TO_ARCSEC for v in s.intrinsic_std[:3])
            lines.append(f"refined intrinsics of {s.id}: delta_d {s.delta_d_mm:.4f} +- "
                         f"{s.intrinsic_std[3]:.4f} mm; 1-sigma n1 tilt {tilt1:.2f}, n2 tilt "
                         f"{tilt2:.2f}, n2 azimuth {azimuth2:.2f} arcsec")
    b = report.bar
    lines.append(f"bar length error over {b.errors_mm.size} positions (re-measured, mm): "
                 f"mean {b.mean_mm:+.4f}  rms {b.rms_mm:.4f}  95% |e| {b.p95_abs_mm:.4f}  "
                 f"max |e| {b.max_abs_mm:.4f}")
    v = report.volume
    if v.std_mm.size:
        lines.append(f"calibration 1-sigma of a point located where the bar went ({v.std_mm.size} "
                     f"points, a bias later measurements there share, mm): median "
                     f"{v.median_mm:.4f}  95% {v.p95_mm:.4f}  max {v.max_mm:.4f}")
    c = report.coverage
    lines.append(f"coverage: extents {' x '.join(f'{e:.0f}' for e in c.extent_mm)} mm, "
                 f"grid {c.occupancy:.0%} visited, bar direction spread "
                 f"{' '.join(f'{s:.2f}' for s in c.direction_spread)}")
    lines.extend(f"WARNING: {w}" for w in report.warnings)
    return "\n".join(lines)
