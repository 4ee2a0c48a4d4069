"""What the transmitters' calibration uncertainty does to a pose or a located point.

A solver's covariance covers the scan angles' noise: the estimate's
repeatability. The transmitters' poses in the global frame come from a
calibration with its own 1-sigma (`Transmitter.extrinsic_std`, the calibration
file's ``rotation_std_deg`` and ``translation_std_mm``), and an error there is
not noise: it moves every plane of that transmitter the same way every cycle, so
a still body keeps the same error however many cycles are averaged. This is the
part of the accuracy that the covariance leaves out (docs/solvers.md).

To first order: with the calibration's parametrisation, ``R_tx <- exp([w]x) R_tx``
(about the global axes) and ``T_tx <- T_tx + dT``, a row's residual
``r = n . (q - T_tx) + d_tx`` moves by ``(n x (q - T_tx)) . w - n . dT``. The
weighted least-squares estimate x with whitened Jacobian ``Jw`` then moves by
``dx = -(Jw^T Jw)^-1 Jw^T Cw dc``, ``Cw`` those derivatives whitened alike (the
same weighing as the fit's: `revolution_noise`), and its covariance is
``S diag(std^2) S^T`` over the transmitters the rows came from.

Assumed: the transmitters' errors are independent, as the file states one std
per transmitter (a bundle adjustment's are correlated through the gauge, and its
reference transmitter has none). A track pose gets the sensitivity of a fit of its
own cycle's rows at the track's pose: a bias the same in every cycle leaves a
track where that fit would be. A cycle whose rows do not fix a pose alone gets
none (None), as does a set of transmitters that states no std.
"""

from __future__ import annotations

import numpy as np

from wmps_acq.geometry import FloatArray, IntArray, PlaneSet, TransmitterArray
from wmps_acq.revolution_noise import RowWeights, row_noise
from wmps_acq.solvers.model import MAX_CONDITION, condition, contract_covariance, lever, rms_radius
from wmps_acq.solvers.result import PointSolution, PoseSolution


def pose_calibration_covariance(
    planes: PlaneSet,
    receivers_obj_mm: FloatArray,
    pose: PoseSolution,
    transmitters: TransmitterArray,
) -> FloatArray | None:
    """The 6x6 covariance (the contract's order: rotation about global x, y, z in rad as
    ``R <- exp([w]x) R``, then position in mm) of ``pose`` from the calibration of the
    transmitters whose rows it used (``pose.plane_rows`` of ``planes``); None when no
    transmitter states a std or those rows alone leave the pose undetermined."""
    if transmitters.extrinsic_std is None:
        return None
    used = _used(planes, pose.plane_rows)
    p = receivers_obj_mm[used.receiver]
    q = p @ pose.R_obj2glob.T + pose.T_obj2glob_mm
    centroid = q.mean(axis=0)
    weights = _weights(used, q)
    # Jacobian about the centroid (as the solver's), then mapped to the contract's (w, T)
    Jw = weights.jacobian(np.hstack([np.cross(q - centroid, used.normals), used.normals]))
    info = Jw.T @ Jw
    radius = rms_radius(receivers_obj_mm[np.unique(used.receiver)])
    if not condition(info, radius) <= MAX_CONDITION:
        return None
    centred = _propagated(info, Jw, weights.jacobian(_calibration_jacobian(used, q, transmitters)))
    return contract_covariance(centred, centroid - pose.T_obj2glob_mm)


def point_calibration_covariance(
    planes: PlaneSet, point: PointSolution, transmitters: TransmitterArray
) -> FloatArray | None:
    """The 3x3 covariance (mm^2) of a located point from the calibration of the
    transmitters whose rows it used (``point.plane_rows`` of ``planes``); None when no
    transmitter states a std."""
    if transmitters.extrinsic_std is None:
        return None
    used = _used(planes, point.plane_rows)
    q = np.broadcast_to(point.position_mm, used.normals.shape)
    weights = _weights(used, q)
    Jw = weights.jacobian(used.normals)
    calibration = weights.jacobian(_calibration_jacobian(used, q, transmitters))
    return _propagated(Jw.T @ Jw, Jw, calibration)


def _used(planes: PlaneSet, rows: IntArray) -> PlaneSet:
    """The rows an estimate used (all of them, in order: no copy)."""
    n = rows.size
    if n == len(planes) and bool((rows == np.arange(n)).all()):
        return planes
    return planes.select(rows)


def _weights(planes: PlaneSet, q: FloatArray) -> RowWeights:
    """The rows' a-priori weighing at their receivers' points ``q``, as the fit's."""
    levers = lever(planes, q)
    return row_noise(planes.jitter, levers, planes.sigma_theta_rad * np.abs(levers))


def _calibration_jacobian(
    planes: PlaneSet, q: FloatArray, transmitters: TransmitterArray
) -> FloatArray:
    """``d r / d c`` (N, 6 K) scaled by the std of c: per row, its transmitter's six
    columns ``[n x (q - T_tx), -n] * std``, zero elsewhere."""
    std = transmitters.extrinsic_std
    assert std is not None  # the callers return before
    k = transmitters.indices_of(planes.transmitter)
    n = planes.normals
    out = np.zeros((len(planes), len(transmitters), 6))
    rows = np.arange(len(planes))
    out[rows, k, :3] = np.cross(n, q - transmitters.T_tx2glob_mm[k])
    out[rows, k, 3:] = -n
    out *= std[None]
    return out.reshape(len(planes), -1)


def _propagated(info: FloatArray, Jw: FloatArray, calibration: FloatArray) -> FloatArray:
    """``S S^T`` with ``S = (Jw^T Jw)^-1 Jw^T Cw``: the covariance an estimate with
    whitened Jacobian ``Jw`` takes from independent unit errors along ``Cw``'s columns."""
    S = np.linalg.solve(info, Jw.T @ calibration)
    out: FloatArray = S @ S.T
    return out
