"""The motion state of a tracked rigid body and its polynomial (constant-jerk) prediction.

State at an instant ``t_s`` (object's processor clock, s):

* ``R`` (object to global) and ``x_mm``, the global position of the object's
  *reference point* ``c_obj`` (the centroid of its receivers, object frame):
  ``P_glob = R (P_obj - c_obj) + x``. Tracking the centroid rather than the
  object origin keeps rotation and translation errors nearly uncorrelated
  whatever the origin (a car body's origin may lie metres from its receivers).
* ``deriv`` (K, 6): row k holds the (k+1)-th time derivative of the rotation
  vector (rad/s^(k+1), global axes) and of x (mm/s^(k+1)): angular rate and
  velocity, then angular and linear acceleration, then jerk (K = 3 by default).

Motion over ``tau`` seconds: ``R(tau) = Exp(phi(tau)) R`` and
``x(tau) = x + s(tau)`` with ``[phi, s] = sum_k deriv[k] tau^(k+1) / (k+1)!``
(the rotation vector integrated as if the rotation axis were fixed over the
step: exact to O(|omega x alpha| tau^3), ~1e-7 rad over one cycle).

Error state (6 (K + 1), this order): ``[dtheta, dx, d deriv[0], d deriv[1], ...]``
with ``R = Exp(dtheta) R_hat`` (a LEFT perturbation about global axes, as the
service contract's covariance) and plain differences for the rest. Process
noise is white noise on the (K+1)-th derivative with PSD ``q`` per axis
(mm^2 / s^(2K+1) and rad^2 / s^(2K+1)): the textbook discrete Q of a chain of
integrators. Why jerk (K = 3): a pose from one cycle's crossings is sensitive
to the acceleration (crossings lie up to ~25 ms either side of the instant, so
an acceleration error of 100 mm/s^2 shifts a receiver by up to 0.03 mm), and a
constant-acceleration model must either lag robot moves (whose jerk reaches
~1e4 mm/s^3) or let the acceleration wander; with jerk in the state the
acceleration follows smooth moves closely at a low bandwidth.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np

from wmps_acq.geometry import FloatArray
from wmps_acq.solvers.lm import exp_so3
from wmps_acq.tracking._motion_kernel import (
    pose_update_into,
    predict_into,
    process_noise_into,
    rotation_vector,
)

#: Slices of the error state: the pose (rotation, position), then every derivative.
THETA, X = slice(0, 3), slice(3, 6)
POSE = slice(0, 6)
#: ... and its first derivative: angular rate and velocity (`MotionState.deriv[0]`).
RATE = slice(6, 12)
#: Cyclic column permutations of a 3-vector: (a x b)_i = a_{i+1} b_{i+2} - a_{i+2} b_{i+1}.
_NEXT, _PREV = np.array([1, 2, 0]), np.array([2, 0, 1])
#: Default number of derivative levels: rate, acceleration, jerk.
ORDER = 3


def motion_slice(order: int) -> slice:
    """The derivative part of an error state of ``order`` levels."""
    return slice(6, 6 * (order + 1))


def cross(a: FloatArray, b: FloatArray) -> FloatArray:
    """Row-wise cross product of (..., 3) arrays (np.cross costs ~20x more on small arrays)."""
    out: FloatArray = a[..., _NEXT] * b[..., _PREV] - a[..., _PREV] * b[..., _NEXT]
    return out


def log_so3(R: FloatArray) -> FloatArray:
    """Rotation vector of a rotation matrix with angle below pi (3,)."""
    return np.array(rotation_vector(R))


@dataclass(frozen=True)
class MotionState:
    """Estimate of pose and motion at ``t_s`` with its error covariance."""

    t_s: float
    R: FloatArray  # (3, 3) object to global
    x_mm: FloatArray  # (3,) global position of the reference point
    deriv: FloatArray  # (K, 6) [rotation-vector, position] derivatives
    cov: FloatArray  # (6 (K + 1), 6 (K + 1))

    @cached_property
    def information(self) -> FloatArray:
        """``cov^-1``, computed once per state (the gate and the update both need it)."""
        return np.asarray(np.linalg.inv(self.cov), dtype=np.float64)

    @property
    def order(self) -> int:
        return int(self.deriv.shape[0])

    @property
    def omega(self) -> FloatArray:
        """Angular rate (rad/s, global axes)."""
        out: FloatArray = self.deriv[0, :3]
        return out

    @property
    def v(self) -> FloatArray:
        """Velocity of the reference point (mm/s)."""
        out: FloatArray = self.deriv[0, 3:]
        return out

    def boxplus(self, delta: FloatArray) -> MotionState:
        """The state moved by an error-state step ``delta``."""
        return replace(
            self,
            R=exp_so3(delta[None, THETA])[0] @ self.R,
            x_mm=self.x_mm + delta[X],
            deriv=self.deriv + delta[6:].reshape(self.deriv.shape),
        )

    def boxminus(self, other: MotionState) -> FloatArray:
        """Error-state vector from ``other`` to this state."""
        return np.concatenate([
            log_so3(self.R @ other.R.T),
            self.x_mm - other.x_mm,
            (self.deriv - other.deriv).ravel(),
        ])


def process_noise(dt: float, order: int, q_lin: float, q_rot: float) -> FloatArray:
    """Discrete process noise over ``dt`` s: white (order+1)-th derivative, PSD q per axis
    (compiled with the prediction that adds it, `_motion_kernel`)."""
    dim = 6 * (order + 1)
    out = np.empty((dim, dim))
    process_noise_into(dt, q_lin, q_rot, out)
    return out


def predict(state: MotionState, t_s: float, q_lin: float, q_rot: float) -> MotionState:
    """The state propagated to ``t_s`` (polynomial motion), covariance grown by Q.

    Levels move with the higher ones, ``d_k' = sum_{m >= k} d_m dt^(m-k) / (m-k)!``;
    the rotation error turns with the step and picks up its rate terms through the
    left Jacobian (`_motion_kernel.predict_into`, compiled: ~30 numpy calls on
    24 x 24 matrices otherwise).
    """
    R, x, deriv, cov = (
        np.empty((3, 3)), np.empty(3), np.empty_like(state.deriv), np.empty_like(state.cov)
    )
    predict_into(state.R, state.x_mm, state.deriv, state.cov, t_s - state.t_s, q_lin, q_rot,
                 R, x, deriv, cov)  # fmt: skip
    return MotionState(t_s=t_s, R=R, x_mm=x, deriv=deriv, cov=cov)


def pose_update(state: MotionState, R_m: FloatArray, T_m: FloatArray, cov_m: FloatArray,
                centre: FloatArray) -> MotionState:  # fmt: skip
    """``state`` updated with a measured pose: rotation ``R_m``, object origin ``T_m`` and
    their 6 x 6 covariance in the contract's parametrisation (`result.PoseSolution`);
    ``centre`` is the reference point in the object frame. A linear Kalman update of
    the pose block, the gain carrying it into the derivatives (compiled,
    `_motion_kernel.pose_update_into`)."""
    R, x, deriv, cov = (
        np.empty((3, 3)), np.empty(3), np.empty_like(state.deriv), np.empty_like(state.cov)
    )
    if not pose_update_into(state.R, state.x_mm, state.deriv, state.cov, R_m, T_m, cov_m,
                            centre, R, x, deriv, cov):  # fmt: skip
        raise np.linalg.LinAlgError("singular innovation covariance of a pose update")
    return MotionState(t_s=state.t_s, R=R, x_mm=x, deriv=deriv, cov=cov)
