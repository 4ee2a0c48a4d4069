"""The wMPS transmitter model: scan angles and laser-plane equations.

Conventions (written down once, used everywhere):

* Units: millimetres, radians, seconds inside the code.
* Frames: ``x_glob = R_tx2glob @ x_tx + T_tx2glob`` (seed paper Eq. 5,
  WSP/1 section 1). Object poses: ``P_glob = R_obj2glob @ P_obj + T_obj2glob``.
* Transmitter frame: z is the spin axis, the head turns anticlockwise about +z;
  plane p at scan angle theta has normal ``Rz(theta) @ n_p`` and offset
  ``d_1 = 0``, ``d_2 = n_2z * delta_d`` (seed paper Eqs. 1-3).
* A plane is stored as ``(n, d)`` with ``n . x + d = 0``; n is a unit vector
  because Rz and R are rotations of a unit intrinsic normal.

Everything here is pure and vectorised over sweeps: the hot path builds the
planes of a whole cycle (or a whole recording) with a handful of numpy calls.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from wmps_acq.errors import GeometryError
from wmps_acq.revolution_noise import RevolutionJitter

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: A unit normal closer than this (in sin of the angle) to the spin axis is rejected:
#: such a plane barely turns with the head, so its scan angle carries no information.
MIN_NORMAL_TILT = 1e-3
#: A printed rotation may deviate from orthonormal by rounding; beyond this it is a typo.
MAX_ROTATION_DEVIATION = 1e-2
#: A stated covariance may deviate from symmetric, positive semi-definite by this much in
#: its correlations (rounding of printed values to ~7 digits); beyond it, it is a typo.
COVARIANCE_TOLERANCE = 1e-6

TWO_PI = 2.0 * np.pi


#: Largest element a vector's norm is taken of as it is (its square stays finite).
_NORM_SAFE = 1e150


def unit_normal(vector: ArrayLike) -> FloatArray:
    """Normalise a laser-plane normal without re-orienting it.

    The sign is part of the intrinsics (it selects the fan side), so it is kept.
    Raises `GeometryError` for a wrong shape, a zero vector, or a normal within
    `MIN_NORMAL_TILT` of the spin axis.
    """
    n = np.asarray(vector, dtype=np.float64)
    if n.shape != (3,):
        raise GeometryError(f"a normal needs 3 components, got shape {n.shape}")
    largest = float(np.max(np.abs(n)))
    if not np.isfinite(largest) or largest == 0.0:
        raise GeometryError("a normal must be a finite non-zero vector")
    if largest > _NORM_SAFE:  # (1e308s would overflow the norm; others keep their digits)
        n = n / largest
    n = n / float(np.linalg.norm(n))
    if float(np.hypot(n[0], n[1])) < MIN_NORMAL_TILT:
        raise GeometryError(
            f"normal {n.tolist()} lies within {MIN_NORMAL_TILT} of the spin axis z"
        )
    return n


def covariance_matrix(matrix: ArrayLike, size: int = 6) -> FloatArray:
    """Check a stated covariance: ``size`` x ``size``, finite, symmetric and positive
    semi-definite; returns it made exactly symmetric.

    Judged as correlations (each element over the roots of its two variances), so
    that a block in rad^2 beside one in mm^2 is held to the same rounding,
    `COVARIANCE_TOLERANCE`; a variance of 0 (an exact parameter) must have no
    covariance. Raises `GeometryError` otherwise: a covariance that is not one (a
    typo, a transposed block) would give uncertainties that mean nothing.
    """
    m = np.asarray(matrix, dtype=np.float64)
    if m.shape != (size, size):
        raise GeometryError(f"a covariance needs {size} rows of {size}, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise GeometryError("a covariance must have finite elements")
    variances = np.diag(m)
    if np.any(variances < 0.0):
        raise GeometryError("a covariance must have variances >= 0 on its diagonal")
    exact = variances == 0.0
    if np.any(m[exact]) or np.any(m[:, exact]):
        raise GeometryError("a parameter of variance 0 must have covariance 0 with every other")
    free = ~exact
    roots = np.sqrt(variances[free])
    correlation = m[np.ix_(free, free)] / np.outer(roots, roots)
    if float(np.max(np.abs(correlation - correlation.T), initial=0.0)) > COVARIANCE_TOLERANCE:
        raise GeometryError("a covariance must be symmetric")
    # Halved before the sum: m + m.T overflows to inf above ~9e307, a finite covariance
    # made infinite. An element already equal to its mirror stays bit for bit (halving a
    # subnormal would round it).
    symmetric: FloatArray = np.where(m == m.T, m, 0.5 * m + 0.5 * m.T)
    if correlation.size:
        lowest = float(np.linalg.eigvalsh(0.5 * (correlation + correlation.T))[0])
        if lowest < -COVARIANCE_TOLERANCE:
            raise GeometryError(
                "a covariance must be positive semi-definite (its correlation matrix has "
                f"an eigenvalue {lowest:.3g})"
            )
    return symmetric


def parameter_rows(blocks: ArrayLike, size: int, count: int, first: int = 0) -> IntArray:
    """Indices of parameters ``first .. first + count - 1`` of each of ``blocks`` in a
    vector of consecutive blocks of ``size`` (the calibration parameters of each
    transmitter, one block each), block by block."""
    b = np.asarray(blocks, dtype=np.int64)
    out: IntArray = (size * b[:, None] + first + np.arange(count)).ravel()
    return out


def _square_root(covariance: FloatArray) -> FloatArray:
    """A with ``A A^T = covariance`` (PSD, possibly singular: a gauge's reference
    transmitter is exact), from the eigen-decomposition of its correlations: rotations
    in rad^2 beside translations in mm^2 keep their own relative precision."""
    roots = np.sqrt(np.diag(covariance))
    free = roots > 0.0
    out = np.zeros_like(covariance)
    if free.any():
        scaled = covariance[np.ix_(free, free)] / np.outer(roots[free], roots[free])
        values, vectors = np.linalg.eigh(scaled)
        out[np.ix_(free, free)] = roots[free, None] * vectors * np.sqrt(np.maximum(values, 0.0))
    return out


def nearest_rotation(matrix: ArrayLike) -> FloatArray:
    """Project a printed (rounded) rotation matrix onto SO(3).

    The nearest rotation in the Frobenius sense is ``U @ V.T`` from the SVD.
    Raises `GeometryError` when the input is not 3x3, has ``det <= 0`` or has an
    element of ``M.T @ M - I`` larger than `MAX_ROTATION_DEVIATION`: those are
    typos, not rounding, and projecting them would hide the mistake.
    """
    m = np.asarray(matrix, dtype=np.float64)
    if m.shape != (3, 3):
        raise GeometryError(f"a rotation needs 3 rows of 3, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise GeometryError("a rotation must have finite elements")
    largest = float(np.max(np.abs(m)))
    if largest > 1.0 + MAX_ROTATION_DEVIATION:  # (and its products could overflow)
        raise GeometryError(f"not a rotation: an element is {largest:.3g}, beyond 1")
    if np.linalg.det(m) <= 0.0:
        raise GeometryError("a rotation must have a positive determinant")
    deviation = float(np.max(np.abs(m.T @ m - np.eye(3))))
    if deviation > MAX_ROTATION_DEVIATION:
        raise GeometryError(
            f"not a rotation: R^T R deviates from I by {deviation:.3g} "
            f"(at most {MAX_ROTATION_DEVIATION} is accepted as rounding)"
        )
    u, _, vt = np.linalg.svd(m)
    rotation: FloatArray = u @ vt
    return rotation


def rot_z(theta: ArrayLike) -> FloatArray:
    """Rz(theta) for an array of angles: shape ``theta.shape + (3, 3)``."""
    t = np.asarray(theta, dtype=np.float64)
    c, s = np.cos(t), np.sin(t)
    zero, one = np.zeros_like(t), np.ones_like(t)
    return np.stack(
        [np.stack([c, -s, zero], -1), np.stack([s, c, zero], -1), np.stack([zero, zero, one], -1)],
        -2,
    )


def scan_angle(
    dt_ticks: ArrayLike,
    period_ticks: ArrayLike,
    tick_hz: ArrayLike,
    omega_nominal_rad_s: ArrayLike = np.nan,
) -> FloatArray:
    """Scan angle theta of each plane crossing (WSP/1 section 1), in radians.

    ``theta = 2 pi dt / period`` when the period is known (> 0), else
    ``omega_nominal * dt / tick_hz``. Invalid results are NaN: a delay of a full
    period or more, a negative delay, or an unknown period without a nominal
    speed. Callers drop (and count) NaN planes.
    """
    dt = np.asarray(dt_ticks, dtype=np.float64)
    period = np.asarray(period_ticks, dtype=np.float64)
    hz = np.asarray(tick_hz, dtype=np.float64)
    omega = np.asarray(omega_nominal_rad_s, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        theta = np.where(period > 0, TWO_PI * dt / period, omega * dt / hz)
    valid = (dt >= 0) & (theta >= 0) & (theta < TWO_PI)
    return np.where(valid, theta, np.nan)


#: The intrinsics a calibration's uncertainty is stated for, per transmitter, in this order:
#: the tilt of n1 and of n2 out of their fans' directions and the azimuth of n2 (rad, each
#: a turn of the unit normal along `intrinsic_directions`), then delta_d (mm). The azimuth
#: of n1 is the scan angle's origin (the strobe): no separate parameter.
INTRINSIC_NAMES = ("n1_tilt_rad", "n2_tilt_rad", "n2_azimuth_rad", "delta_d_mm")
_Z = np.array([0.0, 0.0, 1.0])


def fan_directions(normals: FloatArray) -> FloatArray:
    """``h_p = unit(n_p x z)``: where each fan points at the initial time, (..., 3)."""
    h = np.cross(normals, _Z)
    norm: FloatArray = h / np.linalg.norm(h, axis=-1, keepdims=True)
    return norm


def intrinsic_directions(normals: FloatArray) -> FloatArray:
    """The unit perturbations of `INTRINSIC_NAMES`' three angles, (K, 3, 3) for normals
    (K, 2, 3): n1's tilt ``h_1 x n_1``, n2's tilt ``h_2 x n_2`` and n2's azimuth ``h_2``
    (each perpendicular to its normal, so ``unit(n + a b) = n + a b`` to first order)."""
    h = fan_directions(normals)
    tilt = np.cross(h, normals)
    return np.stack([tilt[:, 0], tilt[:, 1], h[:, 1]], 1)


@dataclass(frozen=True)
class Transmitter:
    """One calibrated transmitter: intrinsics, extrinsics and nominal speed.

    ``normals_tx[p]`` is the unit normal of plane p+1 at the initial time and
    ``offsets_tx[p]`` its offset d_p, in the transmitter frame.
    ``extrinsic_covariance`` is the 6x6 covariance of the extrinsics when the
    calibration states it: rotation about the global x, y, z axes (rad,
    ``R <- exp([w]x) R``), then T (mm). ``intrinsic_covariance`` is the 4x4 one of
    the intrinsics (`INTRINSIC_NAMES`) when their calibration (the maker's
    certificate) states it (its correlation with the extrinsics, where a calibration
    made them correlated, is `TransmitterArray`'s: the joint covariance of a refinement,
    or the intrinsic response of a calibration that held them).
    """

    id: int
    n1: FloatArray
    n2: FloatArray
    delta_d_mm: float
    R_tx2glob: FloatArray
    T_tx2glob_mm: FloatArray
    speed_rpm: float | None = None
    extrinsic_covariance: FloatArray | None = None
    intrinsic_covariance: FloatArray | None = None
    normals_tx: FloatArray = field(init=False, repr=False)
    offsets_tx: FloatArray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "n1", unit_normal(self.n1))
        object.__setattr__(self, "n2", unit_normal(self.n2))
        object.__setattr__(self, "R_tx2glob", nearest_rotation(self.R_tx2glob))
        t = np.asarray(self.T_tx2glob_mm, dtype=np.float64)
        if t.shape != (3,) or not np.all(np.isfinite(t)):
            raise GeometryError(f"a translation needs 3 finite components, got {t!r}")
        object.__setattr__(self, "T_tx2glob_mm", t)
        if self.extrinsic_covariance is not None:
            covariance = covariance_matrix(self.extrinsic_covariance)
            object.__setattr__(self, "extrinsic_covariance", covariance)
        if self.intrinsic_covariance is not None:
            covariance = covariance_matrix(self.intrinsic_covariance, len(INTRINSIC_NAMES))
            object.__setattr__(self, "intrinsic_covariance", covariance)
        object.__setattr__(self, "normals_tx", np.stack([self.n1, self.n2]))
        object.__setattr__(
            self, "offsets_tx", np.array([0.0, self.n2[2] * float(self.delta_d_mm)])
        )

    @property
    def omega_nominal_rad_s(self) -> float:
        """Nominal spin rate in rad/s, NaN when no `speed_rpm` is configured."""
        return np.nan if self.speed_rpm is None else TWO_PI * self.speed_rpm / 60.0


@dataclass(frozen=True)
class PlaneSet:
    """Plane crossings in the global frame, the input of every pose solver.

    One row per crossing: ``normals[k] . x + offsets[k] = 0`` holds for the
    receiver ``receiver[k]`` (an index into the object's receiver list) at the
    crossing time ``time_s[k]`` (seconds, object's reference processor clock);
    ``transmitter[k]`` is the transmitter id and ``plane[k]`` 1 or 2.
    ``tangents[k]`` is ``d normals[k] / d theta`` (the plane's turn rate per
    radian of scan angle) and ``pivots[k]`` the
    transmitter origin in the global frame, so that a solver can turn angular
    noise ``sigma_theta_rad[k]`` into a distance: for a receiver at x,
    ``d residual / d theta = tangents[k] . (x - pivots[k])``.
    ``sigma_theta_rad[k]`` is the whole angular 1-sigma of the crossing; where
    part of it is shared with the other crossings of the same transmitter
    revolution, ``jitter`` says which part (None: every crossing's noise is its own).
    """

    normals: FloatArray
    offsets: FloatArray
    tangents: FloatArray
    pivots: FloatArray
    receiver: IntArray
    transmitter: IntArray
    plane: IntArray
    time_s: FloatArray
    sigma_theta_rad: FloatArray
    jitter: RevolutionJitter | None = None

    def __post_init__(self) -> None:
        """Every array in its documented dtype (float64, or int64 for the indices and ids),
        converted where a caller's differs: the compiled solver loops read these buffers
        as they are. The planes the service makes have them already (nothing is copied)."""
        for name, dtype in _PLANE_DTYPES:
            value = getattr(self, name)
            if not (isinstance(value, np.ndarray) and value.dtype == dtype):
                object.__setattr__(self, name, np.asarray(value, dtype=dtype))

    def __len__(self) -> int:
        return int(self.offsets.shape[0])

    def is_every_row(self, rows: IntArray) -> bool:
        """Whether ``rows`` (an estimate's ``plane_rows``) are all the rows, in order: the
        usual case, where their arrays serve as they are, with no copy."""
        n = rows.size
        return n == len(self) and bool((rows == np.arange(n)).all())

    def select(self, mask: NDArray[np.bool_] | IntArray) -> PlaneSet:
        """The rows selected by a boolean mask or an index array."""
        return PlaneSet(
            normals=self.normals[mask],
            offsets=self.offsets[mask],
            tangents=self.tangents[mask],
            pivots=self.pivots[mask],
            receiver=self.receiver[mask],
            transmitter=self.transmitter[mask],
            plane=self.plane[mask],
            time_s=self.time_s[mask],
            sigma_theta_rad=self.sigma_theta_rad[mask],
            jitter=None if self.jitter is None else self.jitter.select(mask),
        )

    def residuals(self, points_glob: FloatArray) -> FloatArray:
        """Signed point-to-plane distances (mm) of ``points_glob[receiver]``."""
        distances: FloatArray = (
            np.einsum("ij,ij->i", self.normals, points_glob[self.receiver]) + self.offsets
        )
        return distances


#: `PlaneSet`'s arrays and the dtype each holds.
_PLANE_DTYPES = (
    *((name, np.dtype(np.float64)) for name in (
        "normals", "offsets", "tangents", "pivots", "time_s", "sigma_theta_rad"
    )),
    *((name, np.dtype(np.int64)) for name in ("receiver", "transmitter", "plane")),
)


class TransmitterArray:
    """Transmitters stacked for vectorised plane construction, indexed by id.

    ``joint_covariance`` is ``(ids, matrix)``: the joint covariance of those
    transmitters' extrinsics (6n x 6n, six per transmitter in the order of ``ids``, each
    six as `Transmitter.extrinsic_covariance`), with the correlations between them that
    a calibration of them all gives; the others keep their own, independent of it. With
    ``joint_parameters = 10`` it holds their intrinsics too (a calibration that refined
    them): per transmitter the six, then `INTRINSIC_NAMES`.

    ``intrinsic_response`` is ``(ids, M)``: how a calibration that held those
    transmitters' intrinsics absorbed an error of them into their extrinsics, ``de = M
    di`` (6n x 4n, in the order of ``ids``). With the intrinsics' own covariance S (each
    transmitter's `Transmitter.intrinsic_covariance`) the calibration's covariance is
    then ``[[C_e + M S M^T, M S], [S M^T, S]]`` (a consider covariance): a certificate
    stated, changed or dropped later counts as it is now.
    """

    def __init__(
        self,
        transmitters: Sequence[Transmitter],
        joint_covariance: tuple[Sequence[int], ArrayLike] | None = None,
        joint_parameters: int = 6,
        intrinsic_response: tuple[Sequence[int], ArrayLike] | None = None,
    ) -> None:
        if joint_parameters not in (6, 6 + len(INTRINSIC_NAMES)):
            raise GeometryError(f"a joint covariance has 6 or 10 parameters a transmitter, "
                                f"not {joint_parameters}")
        if not transmitters:
            raise GeometryError("at least one transmitter is needed")
        ids = [t.id for t in transmitters]
        if len(set(ids)) != len(ids):
            raise GeometryError(f"duplicate transmitter ids in {ids}")
        self.transmitters = tuple(transmitters)
        self.ids = np.array(ids, dtype=np.int64)
        self._index = {tid: k for k, tid in enumerate(ids)}
        self.normals_tx = np.stack([t.normals_tx for t in transmitters])  # (K, 2, 3)
        self.offsets_tx = np.stack([t.offsets_tx for t in transmitters])  # (K, 2)
        self.R_tx2glob = np.stack([t.R_tx2glob for t in transmitters])  # (K, 3, 3)
        self.T_tx2glob_mm = np.stack([t.T_tx2glob_mm for t in transmitters])  # (K, 3)
        self.delta_d_mm = np.array([float(t.delta_d_mm) for t in transmitters])
        self.omega_nominal_rad_s = np.array([t.omega_nominal_rad_s for t in transmitters])
        #: (K, 3, 3) the perturbations of the intrinsics' angles (`intrinsic_directions`).
        self.intrinsic_directions_tx = intrinsic_directions(self.normals_tx)
        #: Calibration parameters per transmitter: its extrinsics (rotation about the global
        #: x, y, z in rad, then T in mm), and its intrinsics (`INTRINSIC_NAMES`) where any
        #: transmitter states their uncertainty.
        intrinsics = joint_parameters > 6 or any(
            t.intrinsic_covariance is not None for t in transmitters
        )
        self.calibration_parameters = 6 + (len(INTRINSIC_NAMES) if intrinsics else 0)
        #: (PK, PK) A with ``A A^T`` the calibration parameters' covariance, P of them per
        #: transmitter (zero where none is stated); None when none is (then no pose has a
        #: calibration uncertainty).
        self.calibration_factor: FloatArray | None = None
        #: (K,) whether each transmitter's uncertainty is stated (its own, or in the joint
        #: covariance): a zero block there is exact (a gauge's reference), elsewhere unknown.
        self.calibration_stated = np.array([
            t.extrinsic_covariance is not None or t.intrinsic_covariance is not None
            for t in transmitters
        ])  # fmt: skip
        if joint_covariance is not None or self.calibration_stated.any():
            covariance, jointly = self._calibration_covariance(joint_covariance, joint_parameters)
            self.calibration_stated[jointly] = True
            if intrinsic_response is not None and self.calibration_parameters > 6:
                self._consider(covariance, intrinsic_response)
            self.calibration_factor = _square_root(covariance)
        #: Row of every 8-bit id (the wire's), -1 if unknown; None if an id is not 8-bit.
        self._row_of_id: IntArray | None = None
        if all(0 <= tid < 256 for tid in ids):
            self._row_of_id = np.full(256, -1, dtype=np.int64)
            self._row_of_id[self.ids] = np.arange(len(ids))

    def __len__(self) -> int:
        return len(self.transmitters)

    def _calibration_covariance(
        self, joint: tuple[Sequence[int], ArrayLike] | None, joint_parameters: int
    ) -> tuple[FloatArray, IntArray]:
        """(PK, PK): each transmitter's own blocks, the joint one (its ``joint_parameters``
        per transmitter) over those it covers; with the rows of the transmitters the
        joint one covers."""
        P, K = self.calibration_parameters, len(self.transmitters)
        out = np.zeros((P * K, P * K))
        for k, t in enumerate(self.transmitters):
            if t.extrinsic_covariance is not None:
                out[P * k : P * k + 6, P * k : P * k + 6] = t.extrinsic_covariance
            if t.intrinsic_covariance is not None:
                out[P * k + 6 : P * k + P, P * k + 6 : P * k + P] = t.intrinsic_covariance
        if joint is None:
            return out, np.zeros(0, dtype=np.int64)
        ids, matrix = joint
        unknown = [i for i in ids if i not in self._index]
        if unknown or len(set(ids)) != len(ids):
            raise GeometryError(f"a joint covariance of ids {list(ids)}: unknown or repeated")
        covered = np.array([self._index[i] for i in ids], dtype=np.int64)
        rows = parameter_rows(covered, P, joint_parameters)
        out[np.ix_(rows, rows)] = covariance_matrix(matrix, rows.size)
        return out, covered

    def _consider(
        self, covariance: FloatArray, response: tuple[Sequence[int], ArrayLike]
    ) -> None:
        """Add to ``covariance`` (10K x 10K, in place) what the extrinsics absorbed of the
        intrinsics' errors: ``M S M^T`` to the extrinsics', ``M S`` between them."""
        ids, matrix = response
        covered = np.array([self.index_of(i) for i in ids])
        M = np.asarray(matrix, dtype=np.float64)
        n_int = len(INTRINSIC_NAMES)
        if M.shape != (6 * covered.size, n_int * covered.size) or not np.all(np.isfinite(M)):
            raise GeometryError(f"an intrinsic response needs {6 * covered.size} rows of "
                                f"{n_int * covered.size} finite numbers, got {M.shape}")
        P = self.calibration_parameters
        extrinsic = parameter_rows(covered, P, 6)
        intrinsic = parameter_rows(covered, P, n_int, first=6)
        S = covariance[np.ix_(intrinsic, intrinsic)]
        MS = M @ S
        covariance[np.ix_(extrinsic, extrinsic)] += MS @ M.T
        covariance[np.ix_(extrinsic, intrinsic)] += MS
        covariance[np.ix_(intrinsic, extrinsic)] += MS.T

    def index_of(self, transmitter_id: int) -> int:
        """Row of a transmitter id; raises KeyError for an unknown id."""
        return self._index[transmitter_id]

    def indices_of(self, transmitter_ids: ArrayLike) -> IntArray:
        """Rows of many transmitter ids; unknown ids give -1.

        Through the table of 8-bit ids when both the array's and the queried ids
        are 8-bit (every transmitter on the wire): a gather instead of one
        comparison per transmitter (this runs on every cycle).
        """
        ids = np.asarray(transmitter_ids, dtype=np.int64)
        table = self._row_of_id
        if table is not None and ids.size and ids.min() >= 0 and ids.max() < 256:
            rows: IntArray = table[ids]
            return rows
        out = np.full(ids.shape, -1, dtype=np.int64)
        for k, tid in enumerate(self.ids):
            out[ids == tid] = k
        return out

    def planes(
        self,
        tx_index: ArrayLike,
        plane_index: ArrayLike,
        theta: ArrayLike,
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Global planes of many crossings (seed paper Eqs. 1-5).

        ``tx_index`` are rows of this array, ``plane_index`` 0 (plane 1) or 1
        (plane 2), ``theta`` scan angles in radians. Returns ``(normals (N,3),
        offsets (N,), tangents (N,3), pivots (N,3))`` with ``normals . x +
        offsets = 0`` in the global frame, ``tangents = d normals / d theta``
        and ``pivots`` the transmitter origins.
        """
        k = np.asarray(tx_index, dtype=np.int64)
        p = np.asarray(plane_index, dtype=np.int64)
        t = np.asarray(theta, dtype=np.float64)
        n0, n1, n2 = self.normals_tx[k, p].T  # (N, 3) at the initial time
        c, s = np.cos(t), np.sin(t)
        # Rz(theta) n and its derivative, written into one buffer by the ufuncs (no stack:
        # this runs once per cycle on ~100 rows, where each numpy call's overhead counts).
        rot = np.empty((t.size, 2, 3))
        n_rot, dn_rot = rot[:, 0], rot[:, 1]
        np.subtract(c * n0, s * n1, out=n_rot[:, 0])
        np.add(s * n0, c * n1, out=n_rot[:, 1])
        n_rot[:, 2] = n2
        np.subtract(-s * n0, c * n1, out=dn_rot[:, 0])
        dn_rot[:, 1] = n_rot[:, 0]  # c n0 - s n1 again
        dn_rot[:, 2] = 0.0
        R = self.R_tx2glob[k]
        normals = np.einsum("nij,nj->ni", R, n_rot)
        tangents = np.einsum("nij,nj->ni", R, dn_rot)
        pivots = self.T_tx2glob_mm[k]
        offsets = self.offsets_tx[k, p] - np.einsum("ij,ij->i", normals, pivots)
        return normals, offsets, tangents, pivots
