"""The tracker's motion model and measurement model against independent truth.

Prediction against closed-form polynomial motion, the error-state transition
and the residual Jacobian against finite differences of the exact models, the
process noise against the textbook white-noise-acceleration values, SO(3)
helpers against scipy.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tests.seed_setup import TARGET_CENTRE_MM, load_seed_setup
from wmps_acq.geometry import FloatArray, PlaneSet
from wmps_acq.revolution_noise import RevolutionJitter
from wmps_acq.solvers.model import contract_covariance
from wmps_acq.solvers.reference import dense_covariance
from wmps_acq.tracking.state import (
    POSE,
    MotionState,
    log_so3,
    pose_update,
    predict,
    process_noise,
)
from wmps_acq.tracking.update import innovation_chi2, innovation_nis, linearise, solve

RNG = np.random.default_rng(7)


def _state(order: int = 3, t: float = 0.0) -> MotionState:
    levels = [
        [0.4, -0.3, 0.9, 400.0, -250.0, 120.0],  # rad/s, mm/s
        [2.0, 1.0, -1.5, 1500.0, 800.0, -600.0],
        [10.0, -5.0, 3.0, 8000.0, -4000.0, 2000.0],
    ]
    deriv = np.array(levels[:order])
    R = Rotation.from_euler("xyz", [90.0, 5.0, -77.5], degrees=True).as_matrix()
    dim = 6 * (order + 1)
    A = RNG.standard_normal((dim, dim)) * 1e-3
    return MotionState(t, R, TARGET_CENTRE_MM.copy(), deriv, A @ A.T + np.eye(dim) * 1e-6)


def test_log_so3_matches_scipy() -> None:
    phi = RNG.standard_normal((50, 3)) * np.array([[1e-6], [0.3]] * 25)
    for w in phi:
        np.testing.assert_allclose(log_so3(Rotation.from_rotvec(w).as_matrix()), w, atol=1e-10)


def test_linearised_rows_are_the_receivers_moved_to_their_crossing_times() -> None:
    """Each row's receiver at its own crossing time, from the closed-form motion of `state`
    (rotation vector and position as polynomials of tau, scipy for the exponential), and
    the residual, lever and sigma of the static model there."""
    st = _state()
    planes, centred = _planes(st)
    lin = linearise(st, planes, centred)
    for k in range(len(planes)):
        tau = planes.time_s[k] - st.t_s
        terms = (st.deriv[m] * tau ** (m + 1) / math.factorial(m + 1) for m in range(3))
        step = sum(terms, np.zeros(6))
        arm = Rotation.from_rotvec(step[:3]).as_matrix() @ st.R @ centred[k]
        q = arm + st.x_mm + step[3:]
        np.testing.assert_allclose(lin.q[k], q, rtol=0, atol=1e-9)
        lever = planes.tangents[k] @ (q - planes.pivots[k])
        np.testing.assert_allclose(lin.r[k], planes.normals[k] @ q + planes.offsets[k], atol=1e-9)
        np.testing.assert_allclose(lin.lever[k], lever, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(lin.s[k], planes.sigma_theta_rad[k] * abs(lever), rtol=1e-12)


def test_prediction_follows_polynomial_motion_exactly_for_a_fixed_axis() -> None:
    # Rotation about one fixed axis with polynomial angle: the model is exact there.
    st = _state()
    axis = np.array([0.0, 0.6, 0.8])
    st.deriv[:, :3] = np.outer([0.7, -1.2, 4.0], axis)
    dt = 0.031
    p = predict(st, dt, 0.0, 0.0)
    angle = 0.7 * dt - 1.2 * dt**2 / 2 + 4.0 * dt**3 / 6
    np.testing.assert_allclose(p.R, Rotation.from_rotvec(angle * axis).as_matrix() @ st.R,
                               atol=1e-14)
    v, a, j = st.deriv[0, 3:], st.deriv[1, 3:], st.deriv[2, 3:]
    np.testing.assert_allclose(p.x_mm, st.x_mm + v * dt + a * dt**2 / 2 + j * dt**3 / 6,
                               atol=1e-12)
    np.testing.assert_allclose(p.deriv[0, 3:], v + a * dt + j * dt**2 / 2, atol=1e-12)
    np.testing.assert_allclose(p.deriv[1, 3:], a + j * dt, atol=1e-12)
    np.testing.assert_allclose(p.deriv[2], st.deriv[2], atol=0.0)


def _transition_numeric(st: MotionState, dt: float, h: float = 1e-6) -> FloatArray:
    base = predict(st, dt, 0.0, 0.0)
    dim = st.cov.shape[0]
    F = np.zeros((dim, dim))
    for k in range(dim):
        d = np.zeros(dim)
        d[k] = h
        plus = predict(st.boxplus(d), dt, 0.0, 0.0).boxminus(base)
        minus = predict(st.boxplus(-d), dt, 0.0, 0.0).boxminus(base)
        F[:, k] = (plus - minus) / (2 * h)
    return F


@pytest.mark.parametrize("order", [1, 2, 3])
def test_covariance_propagates_through_the_numeric_transition(order: int) -> None:
    st = _state(order)
    dt = 0.033
    F = _transition_numeric(st, dt)
    expected = F @ st.cov @ F.T
    got = predict(st, dt, 0.0, 0.0).cov
    scale = float(np.max(np.abs(expected)))
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-6 * scale)


def test_process_noise_is_the_textbook_one() -> None:
    dt, q = 0.04, 3.0
    # constant velocity (white acceleration): [[dt^3/3, dt^2/2], [dt^2/2, dt]] q per axis
    Q = process_noise(dt, 1, q_lin=q, q_rot=2 * q)
    np.testing.assert_allclose(Q[3, 3], q * dt**3 / 3)
    np.testing.assert_allclose(Q[3, 9], q * dt**2 / 2)
    np.testing.assert_allclose(Q[9, 9], q * dt)
    np.testing.assert_allclose(Q[0, 0], 2 * q * dt**3 / 3)
    assert Q[3, 4] == 0.0
    assert Q[0, 3] == 0.0
    # constant acceleration (white jerk): position variance q dt^5 / 20
    np.testing.assert_allclose(process_noise(dt, 2, q, q)[3, 3], q * dt**5 / 20)


@pytest.mark.parametrize("order", [1, 3])
def test_pose_update_is_the_kalman_update_of_the_pose_block(order: int) -> None:
    """A measured pose (origin and rotation, covariance in the contract's parametrisation)
    updates the state as the textbook linear Kalman update with H = [I_6 0] on the
    reference point's pose, written out here with numpy and scipy."""
    st = _state(order)
    centre = np.array([40.0, -25.0, 60.0])  # the reference point, object frame
    R_m = Rotation.from_rotvec([1e-3, -2e-3, 5e-4]).as_matrix() @ st.R
    T_m = st.x_mm - R_m @ centre + np.array([0.1, -0.05, 0.2])
    A = RNG.standard_normal((6, 6))
    cov_m = A @ A.T * 1e-4 + np.eye(6) * 1e-6
    post = pose_update(st, R_m, T_m, cov_m, centre)
    arm = R_m @ centre
    innovation = np.concatenate([
        Rotation.from_matrix(R_m @ st.R.T).as_rotvec(), arm + T_m - st.x_mm
    ])
    P = st.cov
    S = P[POSE, POSE] + contract_covariance(cov_m, -arm)
    gain = P[:, POSE] @ np.linalg.inv(S)
    delta = gain @ innovation
    np.testing.assert_allclose(post.cov, P - gain @ P[POSE, :], rtol=0, atol=1e-12)
    np.testing.assert_allclose(post.cov, post.cov.T, rtol=0, atol=0)
    np.testing.assert_allclose(
        post.R, Rotation.from_rotvec(delta[:3]).as_matrix() @ st.R, rtol=0, atol=1e-12
    )
    np.testing.assert_allclose(post.x_mm, st.x_mm + delta[3:6], rtol=0, atol=1e-10)
    np.testing.assert_allclose(post.deriv, st.deriv + delta[6:].reshape(order, 6), rtol=1e-12)
    assert post.t_s == st.t_s


def _planes(st: MotionState) -> tuple[PlaneSet, FloatArray]:
    """24 crossings of the seed target spread over 50 ms around the state's instant."""
    setup = load_seed_setup()
    p = setup.receivers_obj_mm
    rows = [(r, tx, pl) for r in range(6) for tx in (0, 1) for pl in (0, 1)]
    receiver = np.array([r for r, _, _ in rows])
    theta = RNG.uniform(0.0, 2 * np.pi, len(rows))
    n, d, tangents, pivots = setup.array.planes(
        np.array([t for _, t, _ in rows]), np.array([q for _, _, q in rows]), theta
    )
    planes = PlaneSet(
        normals=n, offsets=d, tangents=tangents, pivots=pivots, receiver=receiver,
        transmitter=np.array([t + 1 for _, t, _ in rows]),
        plane=np.array([q + 1 for *_, q in rows]),
        time_s=st.t_s + RNG.uniform(-0.025, 0.025, len(rows)),
        sigma_theta_rad=np.full(len(rows), 1e-5),
    )
    return planes, p[receiver] - p.mean(axis=0)


def test_jacobian_matches_finite_differences_of_the_residuals() -> None:
    st = _state()
    planes, centred = _planes(st)
    lin = linearise(st, planes, centred)
    h = 1e-6
    for k in range(st.cov.shape[0]):
        d = np.zeros(st.cov.shape[0])
        d[k] = h * (1e3 if k >= 6 else 1.0)  # derivatives: larger steps, same precision
        plus = linearise(st.boxplus(d), planes, centred).r
        minus = linearise(st.boxplus(-d), planes, centred).r
        numeric = (plus - minus) / (2 * d[k])
        scale = max(float(np.max(np.abs(numeric))), 1e-9)
        # J_l is taken to first order in the rotation over the cycle (|phi| < 0.05 rad)
        np.testing.assert_allclose(lin.J[:, k], numeric, atol=2e-3 * scale)


def test_update_recovers_a_moving_pose_from_exact_crossings() -> None:
    """Crossings generated at their own times from a known motion: the fit returns it."""
    truth = _state()
    planes, centred = _planes(truth)
    q = linearise(truth, planes, centred).q  # where each receiver was at its crossing
    # move every plane onto its receiver (offsets), so the truth fits exactly
    planes = PlaneSet(
        normals=planes.normals, offsets=-np.einsum("ij,ij->i", planes.normals, q),
        tangents=planes.tangents, pivots=planes.pivots, receiver=planes.receiver,
        transmitter=planes.transmitter, plane=planes.plane, time_s=planes.time_s,
        sigma_theta_rad=planes.sigma_theta_rad,
    )
    start = truth.boxplus(np.concatenate([np.full(3, 1e-4), np.full(3, 0.2), np.zeros(18)]))
    info = np.asarray(np.linalg.inv(truth.cov), dtype=np.float64)
    info[:6, :] = info[:, :6] = 0.0  # no pose prior: the crossings must find it
    est = solve(planes, centred, start, truth, info, radius_mm=250.0)
    assert est is not None
    err = est.state.boxminus(truth)
    assert np.max(np.abs(err[:3])) < 1e-9
    assert np.max(np.abs(err[3:6])) < 1e-6
    assert est.chi2 < 1e-12
    assert np.all(innovation_chi2(est.lin, est.state.cov) < 1e-12)


def test_joint_innovation_test_uses_the_revolutions_shared_noise() -> None:
    """`innovation_nis` of some rows is ``r^T (J P J^T + C)^-1 r`` with C the rows' dense
    covariance (own noise, plus each revolution's shared part fully correlated), for all
    rows and for a subset that splits revolutions; per-row chi2 keeps the marginal sigma."""
    st = _state()
    planes, centred = _planes(st)
    theta = RNG.uniform(0.5, 6.0, len(planes))
    shared = 3e-5 * theta
    revolution = (planes.transmitter - 1).astype(np.int64)
    planes = dataclasses.replace(
        planes,
        sigma_theta_rad=np.hypot(1e-5, shared),
        jitter=RevolutionJitter(revolution, shared, np.full(len(planes), 1e-5)),
    )
    lin = dataclasses.replace(linearise(st, planes, centred), r=RNG.normal(0.0, 0.05, len(planes)))
    assert planes.jitter is not None
    C = dense_covariance(planes.jitter, lin.lever, lin.s)
    for rows in (np.ones(len(planes), dtype=bool), RNG.random(len(planes)) < 0.6):
        J, r = lin.J[rows], lin.r[rows]
        S = J @ st.cov @ J.T + C[np.ix_(rows, rows)]
        np.testing.assert_allclose(innovation_nis(lin, st, rows), r @ np.linalg.solve(S, r),
                                   rtol=1e-8)
    np.testing.assert_allclose(
        innovation_chi2(lin, st.cov), lin.r**2 / (((lin.J @ st.cov) * lin.J).sum(1) + lin.s**2)
    )
