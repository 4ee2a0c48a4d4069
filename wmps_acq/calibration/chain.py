"""Initial extrinsics without any prior: pairwise relative orientation chained from the
reference transmitter, scaled by the bar, then points by plane intersection.

The transmitters are added one at a time (Prim's maximum spanning tree over the
number of shared bearings), so a transmitter that shares no view with the
reference is reached through one that does. Each new transmitter j is oriented
relative to the located transmitter i it shares most bearings with; the unit
baseline is scaled so that the bars seen by both have the bar's length. The
result is good to ~1e-3 relative, enough for the bundle adjustment to converge.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from wmps_acq.calibration.bearings import Rays, bearing_rays
from wmps_acq.calibration.model import CalibrationProblem, Intrinsics
from wmps_acq.calibration.relative import MIN_SHARED_BEARINGS, relative_pose, triangulate
from wmps_acq.errors import CalibrationError
from wmps_acq.geometry import FloatArray, IntArray

#: A pair is scaled from at least this many bars seen whole by both transmitters.
MIN_SHARED_BARS = 3
#: A point is located only when its planes constrain all three directions this well
#: (smallest eigenvalue of the sum of n n^T; one transmitter alone gives 0).
MIN_PLANE_SPREAD = 1e-2


@dataclass(frozen=True)
class BearingTable:
    """One row per (point, transmitter) crossed by both planes: the ray in that frame."""

    point: IntArray
    transmitter: IntArray
    rays: Rays


def bearing_table(problem: CalibrationProblem) -> BearingTable:
    """The rays of every point seen with both fans of a transmitter."""
    c = problem.crossings
    K = len(problem.intrinsics)
    key = c.point * K + c.transmitter
    theta = np.full((problem.n_points * K, 2), np.nan)
    theta[key, c.plane] = c.theta
    both = np.flatnonzero(np.all(np.isfinite(theta), axis=1))
    point, tx = both // K, both % K
    normals = problem.intrinsics.normals[tx]
    rays = bearing_rays(
        normals[:, 0], normals[:, 1], problem.intrinsics.offsets[tx, 1],
        theta[both, 0], theta[both, 1],
    )
    ok = np.all(np.isfinite(rays.directions), axis=1)
    return BearingTable(point[ok], tx[ok], Rays(rays.origins[ok], rays.directions[ok]))


def _shared(table: BearingTable, i: int, j: int) -> tuple[IntArray, IntArray, IntArray]:
    """Points seen by both i and j, and their rows in the table for i and for j."""
    rows_i = np.flatnonzero(table.transmitter == i)
    rows_j = np.flatnonzero(table.transmitter == j)
    points, ai, aj = np.intersect1d(
        table.point[rows_i], table.point[rows_j], assume_unique=True, return_indices=True
    )
    return points, rows_i[ai], rows_j[aj]


def _bars_shared(problem: CalibrationProblem, points: IntArray) -> IntArray:
    """Indices of the bar positions whose both ends are in ``points``."""
    seen = np.zeros(problem.n_points, dtype=bool)
    seen[points] = True
    return np.flatnonzero(seen[problem.bar_a] & seen[problem.bar_b])


def _locate_pair(
    problem: CalibrationProblem, table: BearingTable, i: int, j: int
) -> tuple[FloatArray, FloatArray]:
    """``(R_ij, t_ij)`` with ``X_i = R_ij X_j + t_ij`` in mm, from shared bearings and bars."""
    points, rows_i, rows_j = _shared(table, i, j)
    try:
        rel = relative_pose(table.rays.directions[rows_i], table.rays.directions[rows_j])
    except CalibrationError as exc:
        ids = problem.intrinsics.ids
        raise CalibrationError(f"transmitters {ids[i]} and {ids[j]}: {exc}") from exc
    unit_i = Rays(np.zeros((len(points), 3)), table.rays.directions[rows_i])
    unit_j = Rays(np.broadcast_to(rel.t_ab, (len(points), 3)),
                  table.rays.directions[rows_j] @ rel.R_ab.T)
    where = np.full(problem.n_points, -1)
    where[points] = np.arange(len(points))
    xyz = triangulate(unit_i, unit_j)
    bars = _bars_shared(problem, points)
    lengths = np.linalg.norm(xyz[where[problem.bar_a[bars]]] - xyz[where[problem.bar_b[bars]]],
                             axis=1)
    scale = problem.bar_length_mm / float(np.median(lengths))
    return rel.R_ab, scale * rel.t_ab


def _missing_message(
    problem: CalibrationProblem, table: BearingTable, located: list[int], pending: list[int]
) -> str:
    ids = problem.intrinsics.ids
    if located == [problem.reference] and not np.any(
        problem.crossings.transmitter == problem.reference
    ):  # the others did see it: they are not what is missing
        return (
            f"cannot locate every transmitter: the reference transmitter {ids[problem.reference]} "
            "never saw the bar (no plane crossings at all); choose another "
            "(--reference-transmitter)"
        )
    parts = []
    for j in pending:
        n_cross = int(np.count_nonzero(problem.crossings.transmitter == j))
        if n_cross == 0:
            parts.append(f"transmitter {ids[j]} never saw the bar (no plane crossings at all)")
            continue
        best = max(len(_shared(table, i, j)[0]) for i in located)
        parts.append(
            f"transmitter {ids[j]} shares at most {best} bearings (both fans on a bar end) "
            f"with the located transmitters {ids[located].tolist()}; at least "
            f"{MIN_SHARED_BEARINGS} bearings and {MIN_SHARED_BARS} whole bars are needed"
        )
    return "cannot locate every transmitter: " + "; ".join(parts)


def initial_extrinsics(problem: CalibrationProblem) -> tuple[FloatArray, FloatArray]:
    """``(R, T)`` (K, 3, 3), (K, 3) of every transmitter in the reference transmitter's frame.

    Raises `CalibrationError` naming each transmitter that cannot be reached.
    """
    table = bearing_table(problem)
    K = len(problem.intrinsics)
    R = np.tile(np.eye(3), (K, 1, 1))
    T = np.zeros((K, 3))
    located = [problem.reference]
    pending = [k for k in range(K) if k != problem.reference]
    while pending:
        best: tuple[int, int, int] | None = None
        for i in located:
            for j in pending:
                points = _shared(table, i, j)[0]
                n = len(points)
                if (
                    n >= MIN_SHARED_BEARINGS
                    and len(_bars_shared(problem, points)) >= MIN_SHARED_BARS
                    and (best is None or n > best[0])
                ):
                    best = (n, i, j)
        if best is None:
            raise CalibrationError(_missing_message(problem, table, located, pending))
        _, i, j = best
        R_ij, t_ij = _locate_pair(problem, table, i, j)
        R[j] = R[i] @ R_ij
        T[j] = R[i] @ t_ij + T[i]
        located.append(j)
        pending.remove(j)
    return R, T


def plane_normal_sums(point: IntArray, normals: FloatArray, n_points: int) -> FloatArray:
    """Per point, the sum of ``n n^T`` over its planes' unit normals, (P, 3, 3): the
    normal matrix of its planes' intersection."""
    sums = np.zeros((n_points, 3, 3))
    np.add.at(sums, point, np.einsum("ni,nj->nij", normals, normals))
    return sums


def planes_fix(normal_sums: FloatArray) -> NDArray[np.bool_]:
    """Per point, whether its planes fix all three coordinates (their normals spread by
    more than `MIN_PLANE_SPREAD` in every direction)."""
    fixed: NDArray[np.bool_] = np.linalg.eigvalsh(normal_sums)[:, 0] > MIN_PLANE_SPREAD
    return fixed


def intersect_planes(
    problem: CalibrationProblem, R: FloatArray, T: FloatArray, intrinsics: Intrinsics | None = None
) -> FloatArray:
    """Least-squares intersection of every point's planes, (P, 3) mm; NaN rows where the
    planes do not fix all three coordinates (a point seen by one transmitter only)."""
    array = (problem.intrinsics if intrinsics is None else intrinsics).with_extrinsics(R, T)
    c = problem.crossings
    n, d, _, _ = array.planes(c.transmitter, c.plane, c.theta)
    A = plane_normal_sums(c.point, n, problem.n_points)
    b = np.zeros((problem.n_points, 3))
    np.add.at(b, c.point, -d[:, None] * n)
    ok = planes_fix(A)
    points = np.full((problem.n_points, 3), np.nan)
    points[ok] = np.linalg.solve(A[ok], b[ok][..., None])[..., 0]
    return points
