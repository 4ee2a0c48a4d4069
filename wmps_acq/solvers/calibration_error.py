"""What the transmitters' calibration uncertainty does to a pose or a located point.

A solver's covariance covers the scan angles' noise: the estimate's
repeatability. The transmitters' poses in the global frame come from a
calibration with its own covariance (`TransmitterArray.calibration_factor`: from the
calibration file's, or from ``rotation_std_deg`` and ``translation_std_mm``; the
intrinsics' from ``normal_std_deg`` and ``delta_d_std_mm``), and an
error there is not noise: it moves every plane of that transmitter the same way
every cycle, so a still body keeps the same error however many cycles are
averaged. This is the part of the accuracy that the covariance leaves out
(docs/solvers.md).

To first order: with the calibration's parametrisation, ``R_tx <- exp([w]x) R_tx``
(about the global axes) and ``T_tx <- T_tx + dT``, a row's residual
``r = n . (q - T_tx) + d_tx`` moves by ``(n x (q - T_tx)) . w - n . dT`` (and by an
intrinsic's own derivative, `_intrinsic_derivatives`). The
weighted least-squares estimate x with whitened Jacobian ``Jw`` then moves by
``dx = -(Jw^T Jw)^-1 Jw^T Cw dc``, ``Cw`` those derivatives whitened alike (the
same weighing as the fit's: `revolution_noise`), and its covariance is
``S Sigma S^T``, Sigma the calibration parameters' covariance (`TransmitterArray`: the
joint one a calibration of all transmitters gives, else each transmitter's own,
independent; six extrinsics per transmitter, or ten with its intrinsics).
The correlations matter: a bundle's rotation and translation errors largely cancel
in the working volume (its 1-sigmas alone overstate a pose's position error there
2.7-6.9x), and its transmitters' errors are correlated through the gauge
(docs/solvers.md).

A track pose gets the sensitivity of a fit of its own cycle's rows at the track's
pose: a bias the same in every cycle leaves a track where that fit would be; a
track-only pose (its cycle's rows do not fix a pose alone) gets none. A paper
method's pose is not that fit: it carries its own response to its rows
(`PoseSolution.row_sensitivity`, `sensitivity`), and its covariance is that response
times the same derivatives.

Cost: 115-230 us per pose (24-128 rows, 2-8 transmitters) on a host where a static
fit costs 130-145 us, paid only where a covariance is stated (docs/performance.md).
"""

from __future__ import annotations

import numpy as np

from wmps_acq.geometry import FloatArray, IntArray, PlaneSet, TransmitterArray
from wmps_acq.revolution_noise import RowWeights, row_noise
from wmps_acq.solvers.model import (
    MAX_CONDITION,
    contract_covariance,
    information,
    lever,
    rms_radius,
)
from wmps_acq.solvers.result import PointSolution, PoseSolution

#: ``(a x b)_i = a_(i+1) b_(i+2) - a_(i+2) b_(i+1)``, indices mod 3.
_NEXT = np.array([1, 2, 0])
_AFTER = np.array([2, 0, 1])


def pose_calibration_covariance(
    planes: PlaneSet,
    receivers_obj_mm: FloatArray,
    pose: PoseSolution,
    transmitters: TransmitterArray,
) -> FloatArray | None:
    """The 6x6 covariance (the contract's order: rotation about global x, y, z in rad as
    ``R <- exp([w]x) R``, then position in mm) of ``pose`` from the calibration of the
    transmitters whose rows it used (``pose.plane_rows`` of ``planes``); None when none
    of them states one or those rows alone leave the pose undetermined (the solver's
    test). A paper method's pose by its own ``row_sensitivity``, the least-squares fits'
    by their rows' weighing."""
    if transmitters.calibration_factor is None:  # nothing stated: no work
        return None
    used = _used(planes, pose.plane_rows)
    if not _stated(used, transmitters):
        return None
    q = receivers_obj_mm[used.receiver] @ pose.R_obj2glob.T + pose.T_obj2glob_mm
    if pose.row_sensitivity is not None:  # a paper method's own response to its rows
        k, derivatives = _derivatives(used, q, transmitters)
        S = pose.row_sensitivity @ _spread(k, derivatives, transmitters)
        out: FloatArray = S @ S.T
        return out
    centroid = q.sum(axis=0) / len(used)
    weights = _weights(used, q)
    # about the centroid, as the solver's Jacobian (well scaled), then mapped to (w, T)
    Jw = weights.jacobian(np.hstack([_cross(q - centroid, used.normals), used.normals]))
    lever_arm = centroid - pose.T_obj2glob_mm
    radius = max(rms_radius(receivers_obj_mm[np.unique(used.receiver)]), 1.0)  # the solver's
    info = information(Jw, lever_arm, radius)
    if not info.condition <= MAX_CONDITION:
        return None
    S = info.covariance_centred @ _projected(Jw, used, q, transmitters, weights)
    return contract_covariance(S @ S.T, lever_arm)


def point_calibration_covariance(
    planes: PlaneSet, point: PointSolution, transmitters: TransmitterArray
) -> FloatArray | None:
    """The 3x3 covariance (mm^2) of a located point from the calibration of the
    transmitters whose rows it used (``point.plane_rows`` of ``planes``); None when none
    of them states one."""
    if transmitters.calibration_factor is None:  # nothing stated: no work
        return None
    used = _used(planes, point.plane_rows)
    if not _stated(used, transmitters):
        return None
    q = np.broadcast_to(point.position_mm, used.normals.shape)
    weights = _weights(used, q)
    Jw = weights.jacobian(used.normals)
    S = np.linalg.solve(Jw.T @ Jw, _projected(Jw, used, q, transmitters, weights))
    out: FloatArray = S @ S.T
    return out


def _used(planes: PlaneSet, rows: IntArray) -> PlaneSet:
    """The rows an estimate used (all of them, in order: no copy)."""
    return planes if planes.is_every_row(rows) else planes.select(rows)


def _stated(planes: PlaneSet, transmitters: TransmitterArray) -> bool:
    """Whether any transmitter of the rows states its uncertainty (zeros published for
    transmitters that state none would read as an exact calibration)."""
    return bool(transmitters.calibration_stated[transmitters.indices_of(planes.transmitter)].any())


def _weights(planes: PlaneSet, q: FloatArray) -> RowWeights:
    """The rows' a-priori weighing at their receivers' points ``q``, as the fit's."""
    levers = lever(planes, q)
    return row_noise(planes.jitter, levers, planes.sigma_theta_rad * np.abs(levers))


def _projected(
    Jw: FloatArray,
    planes: PlaneSet,
    q: FloatArray,
    transmitters: TransmitterArray,
    weights: RowWeights,
) -> FloatArray:
    """``Jw^T Cw A`` (P, 6 K): the whitened Jacobian ``Jw`` (N, P) against the rows'
    whitened `_derivatives`. A row's six are whitened before they are `_spread` into its
    transmitter's columns: the rows sharing noise are one revolution's, so one
    transmitter's."""
    k, derivatives = _derivatives(planes, q, transmitters)
    out: FloatArray = Jw.T @ _spread(k, weights.jacobian(derivatives), transmitters)
    return out


def _derivatives(
    planes: PlaneSet, q: FloatArray, transmitters: TransmitterArray
) -> tuple[IntArray, FloatArray]:
    """Each row's transmitter (its index in ``transmitters``) and its residual's
    derivatives by that transmitter's calibration parameters (N, P), at its receiver's
    point ``q``: by the extrinsics ``[n x (q - T_tx), -n]``, then, where the intrinsics
    count, `_intrinsic_derivatives`."""
    k = transmitters.indices_of(planes.transmitter)
    n = planes.normals
    v = q - transmitters.T_tx2glob_mm[k]
    extrinsic = np.hstack([_cross(n, v), -n])
    if transmitters.calibration_parameters == 6:
        return k, extrinsic
    return k, np.hstack([extrinsic, _intrinsic_derivatives(planes, v, k, transmitters)])


def _intrinsic_derivatives(
    planes: PlaneSet, v: FloatArray, k: IntArray, transmitters: TransmitterArray
) -> FloatArray:
    """(N, 4): a row's residual ``r = n . v + d_p`` (``v = q - T_tx``, ``d_1 = 0``,
    ``d_2 = n_2z delta_d``) by its transmitter's intrinsics (`INTRINSIC_NAMES`). An angle
    turns the plane's initial normal by its direction b (`intrinsic_directions`), so
    ``n = R Rz(theta) n_p`` moves by ``R Rz(theta) b`` and ``d_2`` by ``b_z delta_d``;
    delta_d moves ``d_2`` by ``n_2z``. ``Rz(theta)`` is the row's own: the turn about z
    that takes the initial normal to the row's, read from the two."""
    R = transmitters.R_tx2glob[k]
    second = planes.plane == 2
    n_p = transmitters.normals_tx[k, second.astype(np.int64)]  # the row's initial normal
    n_turned = np.einsum("nji,nj->ni", R, planes.normals)  # Rz(theta) n_p
    v_tx = np.einsum("nji,nj->ni", R, v)
    rho2 = n_p[:, 0] ** 2 + n_p[:, 1] ** 2
    c = (n_p[:, 0] * n_turned[:, 0] + n_p[:, 1] * n_turned[:, 1]) / rho2
    s = (n_p[:, 0] * n_turned[:, 1] - n_p[:, 1] * n_turned[:, 0]) / rho2
    b = transmitters.intrinsic_directions_tx[k]  # (N, 3 directions, 3)
    # Rz(theta) b . v_tx for each direction
    along = (
        (c[:, None] * b[..., 0] - s[:, None] * b[..., 1]) * v_tx[:, None, 0]
        + (s[:, None] * b[..., 0] + c[:, None] * b[..., 1]) * v_tx[:, None, 1]
        + b[..., 2] * v_tx[:, None, 2]
    )
    delta_d = transmitters.delta_d_mm[k]
    out = np.zeros((len(k), 4))
    out[:, 0] = np.where(second, 0.0, along[:, 0])
    out[:, 1:3] = np.where(second[:, None], along[:, 1:3] + b[:, 1:3, 2] * delta_d[:, None], 0.0)
    out[:, 3] = np.where(second, n_p[:, 2], 0.0)
    return out


def _spread(k: IntArray, derivatives: FloatArray, transmitters: TransmitterArray) -> FloatArray:
    """``C A`` (N, P K): each row's P ``derivatives`` in its transmitter's columns (``k``),
    zero elsewhere, in units of the calibration's joint covariance's square root A."""
    factor = transmitters.calibration_factor
    assert factor is not None  # the callers return before
    spread = np.zeros((len(k), len(transmitters), transmitters.calibration_parameters))
    spread[np.arange(len(k)), k] = derivatives
    out: FloatArray = spread.reshape(len(k), -1) @ factor
    return out


def _cross(a: FloatArray, b: FloatArray) -> FloatArray:
    """Row-wise ``a x b`` (N, 3) by two gathers of the cyclic components: `np.cross`
    costs 3-6x this on 24-128 rows (an einsum with the Levi-Civita tensor 1-2.5x)."""
    out: FloatArray = a[:, _NEXT] * b[:, _AFTER] - a[:, _AFTER] * b[:, _NEXT]
    return out
