"""The whole estimation: checks, initialisation, gauge, bundle adjustment, report.

`calibrate` is the one entry point the command (and any other caller) uses.
It fails early with a `CalibrationError` that says what the session lacks:
too few bar positions, a transmitter that never saw the bar, a bar that was
never rotated, too few control points.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from wmps_acq.calibration.bundle import BundleResult, adjust
from wmps_acq.calibration.chain import initial_extrinsics, intersect_planes
from wmps_acq.calibration.model import CalibrationProblem
from wmps_acq.calibration.report import (
    MIN_DIRECTION_SPREAD,
    CalibrationReport,
    build_report,
    direction_spread,
)
from wmps_acq.errors import CalibrationError
from wmps_acq.geometry import FloatArray

#: Fewer whole bar positions than this cannot calibrate (nor show that it did).
MIN_BAR_POSITIONS = 10
#: Control points must span a triangle with at least this smallest singular value (mm).
MIN_CONTROL_SPREAD_MM = 10.0
#: No rotary-laser transmitter measures closer than this (mm; they work from ~0.5 m): bar
#: ends nearer than this, in the median, mean a bar length not given in millimetres (at
#: 100 mm a 1200 mm bar typed in centimetres, 120, put a 4 m cell at 0.42 m and was
#: written, sigma0 6 and 60 % of the crossings rejected).
MIN_RANGE_MM = 500.0

Progress = Callable[[str], None]


@dataclass(frozen=True)
class Calibration:
    """The adjusted session and its report."""

    result: BundleResult
    report: CalibrationReport


def _quiet(_message: str) -> None:
    """Default progress sink: nothing."""


def calibrate(
    problem: CalibrationProblem,
    *,
    refine_intrinsics: bool = False,
    held_intrinsics: Sequence[FloatArray | None] = (),
    progress: Progress = _quiet,
) -> Calibration:
    """Estimate every transmitter's extrinsics (and optionally intrinsics) of a session.

    The gauge is the reference transmitter's frame, or with control points
    their frame. ``held_intrinsics``: each transmitter's intrinsics' stated covariance
    (None: not stated), for the report's uncertainty where they are held. ``progress``
    receives one line per stage.
    """
    crossed = np.zeros(problem.n_points, dtype=bool)
    crossed[problem.crossings.point] = True
    still = int(np.count_nonzero(crossed[problem.bar_a] & crossed[problem.bar_b]))
    if still < MIN_BAR_POSITIONS:  # else said as a transmitter pair's too few bearings
        raise CalibrationError(
            f"only {still} still bar positions with both ends seen; at least "
            f"{MIN_BAR_POSITIONS} are needed (50 to 200 are typical: hold the bar still "
            f"0.5 s or more at each)"
        )
    ids = problem.intrinsics.ids.tolist()
    progress(f"initial orientation of transmitters {ids} from bearings")
    R, T = initial_extrinsics(problem)
    points = intersect_planes(problem, R, T)
    whole = np.all(np.isfinite(points[problem.bar_a]) & np.isfinite(points[problem.bar_b]), 1)
    if whole.sum() < MIN_BAR_POSITIONS:
        raise CalibrationError(
            f"only {int(whole.sum())} bar positions have both ends seen by two transmitters; "
            f"at least {MIN_BAR_POSITIONS} are needed"
        )
    _check_scale(problem, T, points)
    spread = direction_spread(points, problem.bar_a, problem.bar_b)
    if spread[1] < MIN_DIRECTION_SPREAD:
        cone = np.degrees(np.arcsin(np.sqrt(1.0 - spread[0])))
        raise CalibrationError(
            f"the bar was never rotated: all {int(whole.sum())} positions keep it within "
            f"~{cone:.1f} degrees of one direction, so its length checks the scale along that "
            f"direction only; turn the bar (horizontal, vertical and diagonal) as it is moved"
        )
    if problem.control is not None:
        progress(f"moving the gauge onto {len(problem.control)} control points")
        R, T, points = _to_control_frame(problem, R, T, points)
    progress(f"bundle adjustment over {len(problem.crossings)} plane crossings")
    result = adjust(problem, R, T, points, refine_intrinsics=refine_intrinsics)
    progress("report")
    return Calibration(result, build_report(problem, result, held_intrinsics))


def _check_scale(problem: CalibrationProblem, T: FloatArray, points: FloatArray) -> None:
    """Refuse a scale no transmitter can have: a bar length in metres (1.2 for 1200 mm)
    scales the whole initial solution down a thousandfold, which the adjustment would
    fit with a few rejected crossings and a warning only."""
    c = problem.crossings
    distance = float(np.nanmedian(np.linalg.norm(points[c.point] - T[c.transmitter], axis=1)))
    if distance < MIN_RANGE_MM:
        raise CalibrationError(
            f"with a {problem.bar_length_mm:g} mm bar the bar ends come out {distance:.1f} mm "
            f"from the transmitters (median), closer than any transmitter measures: the "
            f"bar length must be given in millimetres (not metres, not centimetres)"
        )


def _to_control_frame(
    problem: CalibrationProblem, R: FloatArray, T: FloatArray, points: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Rigidly move an initial solution (reference frame) onto the control points."""
    assert problem.control is not None
    ctl = problem.control
    located = np.all(np.isfinite(points[ctl.point]), axis=1)
    known = ctl.xyz_mm[located]
    measured = points[ctl.point[located]]
    spread = np.linalg.svd(known - known.mean(axis=0), compute_uv=False) if len(known) else [0.0]
    if len(known) < 3 or spread[1] < MIN_CONTROL_SPREAD_MM:
        raise CalibrationError(
            f"{len(known)} control points are seen by two transmitters "
            f"({len(ctl)} given); at least 3 not on one line are needed to fix the gauge"
        )
    rot, _ = Rotation.align_vectors(known - known.mean(axis=0), measured - measured.mean(axis=0))
    Ra = rot.as_matrix()
    ta = known.mean(axis=0) - Ra @ measured.mean(axis=0)
    return Ra @ R, T @ Ra.T + ta, points @ Ra.T + ta
