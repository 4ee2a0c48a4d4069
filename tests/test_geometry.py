"""The transmitter model against hand-computed values from the spec and the seed paper."""

from __future__ import annotations

import numpy as np
import pytest

from wmps_acq.errors import GeometryError
from wmps_acq.geometry import (
    FloatArray,
    Transmitter,
    TransmitterArray,
    covariance_matrix,
    fan_directions,
    intrinsic_directions,
    nearest_rotation,
    rot_z,
    scan_angle,
    unit_normal,
)


def test_worked_example_scan_angles() -> None:
    # WSP/1 section 4: dt1 = 500 000, dt2 = 1 250 000, period = 2 000 000 -> 90 and 225 degrees.
    theta = scan_angle([500_000, 1_250_000], 2_000_000, 100_000_000)
    np.testing.assert_allclose(np.degrees(theta), [90.0, 225.0])


def test_unknown_period_uses_nominal_speed_and_invalid_is_nan() -> None:
    omega = 2 * np.pi * 1800 / 60  # 30 rev/s
    tick_hz = 100_000_000
    theta = scan_angle([tick_hz // 120, 2_000_000, -1], [0, 2_000_000, 2_000_000], tick_hz, omega)
    assert theta[0] == pytest.approx(np.pi / 2)  # a quarter of a 1/30 s revolution
    assert np.isnan(theta[1])  # dt == period: a full turn is invalid
    assert np.isnan(theta[2])
    assert np.isnan(scan_angle(10, 0, tick_hz))  # no period, no nominal speed


def test_normal_kept_oriented_and_axis_normal_rejected() -> None:
    n = unit_normal([0.0, -2.0, 0.0])
    np.testing.assert_allclose(n, [0.0, -1.0, 0.0])
    with pytest.raises(GeometryError, match="spin axis"):
        unit_normal([1e-4, 0.0, 1.0])


def test_printed_rotation_projected_and_typo_rejected() -> None:
    printed = [[-0.8020, 0.5973, -0.0093], [-0.5973, -0.8020, 0.0078], [-0.0029, 0.0118, 0.9999]]
    R = nearest_rotation(printed)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    assert np.max(np.abs(R - np.array(printed))) < 2e-4
    with pytest.raises(GeometryError, match="determinant"):
        nearest_rotation(-np.eye(3))
    with pytest.raises(GeometryError, match="deviates"):
        nearest_rotation(np.array([[1, 0.1, 0], [0, 1, 0], [0, 0, 1]]))


def test_huge_values_are_a_clear_error_or_a_normal_not_a_numpy_overflow() -> None:
    """A configuration's 1e308 (a typo, a fuzzer's value) overflowed the norm and R^T R:
    a RuntimeWarning on stderr beside the configuration error (pytest makes it fail)."""
    np.testing.assert_allclose(unit_normal([1e308, -1e308, 1e308]), np.array([1, -1, 1]) / 3**0.5)
    with pytest.raises(GeometryError, match="beyond 1"):
        nearest_rotation(np.diag([1e308, 1e308, 1.0]))
    with pytest.raises(GeometryError, match="beyond 1"):
        nearest_rotation([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 2.0]])


def test_planes_match_paper_equations_by_hand() -> None:
    R = rot_z(0.3) @ np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], dtype=float)
    T = np.array([100.0, -50.0, 20.0])
    tx = Transmitter(7, np.array([0.0, 0.6826, 0.7308]), np.array([-0.6476, 0.0053, -0.7620]),
                     2.1509, R, T)
    array = TransmitterArray([tx])
    theta = np.array([0.4, 1.7])
    normals, offsets, tangents, pivots = array.planes([0, 0], [0, 1], theta)
    for k, p in enumerate([0, 1]):
        n_t = rot_z(theta[k]) @ tx.normals_tx[p]
        d_t = 0.0 if p == 0 else tx.n2[2] * 2.1509
        # Eq. 5: [a b c d]_g = [a b c d]_t inv([[R, T], [0, 1]])
        homogeneous = np.append(n_t, d_t) @ np.linalg.inv(np.block([[R, T[:, None]], [0, 0, 0, 1]]))
        np.testing.assert_allclose(normals[k], homogeneous[:3], atol=1e-12)
        assert offsets[k] == pytest.approx(homogeneous[3], abs=1e-9)
        h = 1e-6
        n_h = R @ rot_z(theta[k] + h) @ tx.normals_tx[p]
        np.testing.assert_allclose(tangents[k], (n_h - normals[k]) / h, atol=1e-5)
    np.testing.assert_allclose(pivots, [T, T])
    # plane 2 meets the spin axis at z_t = -delta_d
    on_axis = R @ np.array([0.0, 0.0, -2.1509]) + T
    assert normals[1] @ on_axis + offsets[1] == pytest.approx(0.0, abs=1e-12)


def test_unknown_ids_map_to_minus_one() -> None:
    tx = Transmitter(3, np.array([0, 1.0, 1.0]), np.array([1.0, 0, -1.0]), 1.0, np.eye(3),
                     np.zeros(3))
    array = TransmitterArray([tx])
    np.testing.assert_array_equal(array.indices_of([3, 4]), [0, -1])


@pytest.mark.parametrize("array_ids", [(3, 0, 255), (3, 1000)])
def test_indices_of_by_table_and_by_comparison_agree(array_ids: tuple[int, ...]) -> None:
    """8-bit ids go through a lookup table; any other id (in the array or the query) by
    comparison. Both give the same rows, -1 for unknown ids, in the query's shape."""
    array = TransmitterArray([
        Transmitter(i, np.array([0, 1.0, 1.0]), np.array([1.0, 0, -1.0]), 1.0, np.eye(3),
                    np.zeros(3))
        for i in array_ids
    ])  # fmt: skip
    expected = {tid: k for k, tid in enumerate(array_ids)}
    for query in ([3, 4, 255, 0, 3], [3, -1, 1000], [[0, 3], [7, 255]], []):
        rows = array.indices_of(query)
        np.testing.assert_array_equal(
            rows, np.vectorize(lambda t: expected.get(t, -1), otypes=[np.int64])(query)
        )
        assert rows.dtype == np.int64
        assert rows.shape == np.shape(query)


def test_a_stated_covariance_is_checked_on_its_correlations() -> None:
    std = np.array([1e-5, 2e-5, 3e-5, 0.01, 0.02, 0.0])  # rad, rad, rad, mm, mm, exact
    correlation = np.eye(6)
    correlation[0, 3] = correlation[3, 0] = 0.999
    good = correlation * np.outer(std, std)
    np.testing.assert_array_equal(covariance_matrix(good), good)
    wrong = good.copy()
    wrong[0, 3] *= 1.0 + 1e-4  # the rotation-translation pair no longer symmetric
    with pytest.raises(GeometryError, match="symmetric"):
        covariance_matrix(wrong)
    beyond = good.copy()
    beyond[0, 3] = beyond[3, 0] = 1.01 * std[0] * std[3]  # a correlation above 1
    with pytest.raises(GeometryError, match="positive semi-definite"):
        covariance_matrix(beyond)
    exact = good.copy()
    exact[5, 4] = exact[4, 5] = 1e-9  # covariance with a parameter of variance 0
    with pytest.raises(GeometryError, match="variance 0"):
        covariance_matrix(exact)
    with pytest.raises(GeometryError, match="6 rows of 6"):
        covariance_matrix(np.eye(3))


def test_the_transmitters_factor_reproduces_their_joint_covariance() -> None:
    """With a reference transmitter exact (a zero block) and rad^2 beside mm^2: A A^T is
    the joint covariance to each element's own precision."""
    tx = [
        Transmitter(id=i, n1=np.array([0.0, 0.6826, 0.7308]),
                    n2=np.array([-0.6476, 0.0053, -0.762]), delta_d_mm=2.15,
                    R_tx2glob=np.eye(3), T_tx2glob_mm=np.full(3, 1000.0 * i))
        for i in (1, 2)
    ]  # fmt: skip
    B = np.random.default_rng(2).normal(size=(6, 6))
    scale = np.array([1e-5, 1e-5, 1e-5, 0.01, 0.01, 0.01])
    joint = np.zeros((12, 12))
    joint[6:, 6:] = (B @ B.T) * np.outer(scale, scale)
    factor = TransmitterArray(tx, ((1, 2), joint)).calibration_factor
    assert factor is not None
    np.testing.assert_allclose(factor @ factor.T, joint, rtol=1e-12, atol=0.0)
    # given in another order than the array's: placed at each transmitter's rows
    swapped = np.r_[6:12, 0:6]
    factor = TransmitterArray(tx, ((2, 1), joint[np.ix_(swapped, swapped)])).calibration_factor
    assert factor is not None
    np.testing.assert_allclose(factor @ factor.T, joint, rtol=1e-12, atol=0.0)
    assert TransmitterArray(tx).calibration_factor is None  # none stated


def test_a_stated_intrinsic_covariance_takes_its_place_beside_the_extrinsics() -> None:
    """Ten parameters per transmitter once any states its intrinsics' uncertainty: its six
    extrinsics, then the four intrinsics, each transmitter's own blocks on the diagonal
    and the joint extrinsic covariance at the extrinsic rows."""
    intrinsic = np.diag(np.array([1e-5, 2e-5, 3e-5, 0.01]) ** 2)

    def transmitter(tid: int, covariance: FloatArray | None = None) -> Transmitter:
        return Transmitter(
            id=tid, n1=np.array([0.0, 0.6826, 0.7308]), n2=np.array([-0.6476, 0.0053, -0.762]),
            delta_d_mm=2.15, R_tx2glob=np.eye(3), T_tx2glob_mm=np.full(3, 1000.0 * tid),
            intrinsic_covariance=covariance,
        )  # fmt: skip

    tx = [transmitter(1, intrinsic), transmitter(2)]
    joint = np.diag(np.tile([1e-10, 1e-10, 1e-10, 1e-4, 1e-4, 1e-4], 2))
    array = TransmitterArray(tx, ((1, 2), joint))
    assert array.calibration_parameters == 10
    assert array.calibration_factor is not None
    covariance = array.calibration_factor @ array.calibration_factor.T
    expected = np.zeros((20, 20))
    expected[6:10, 6:10] = intrinsic
    extrinsic = np.r_[0:6, 10:16]
    expected[np.ix_(extrinsic, extrinsic)] = joint
    np.testing.assert_allclose(covariance, expected, rtol=1e-12, atol=0.0)
    assert array.calibration_stated.tolist() == [True, True]
    assert TransmitterArray(tx[1:]).calibration_parameters == 6  # none states intrinsics
    with pytest.raises(GeometryError, match="4 rows of 4"):
        transmitter(1, np.eye(6))


def test_the_intrinsic_directions_turn_each_normal_within_its_own_constraints() -> None:
    """Unit, perpendicular to their normal (a first-order turn keeps it a unit vector);
    a tilt leaves the fan's direction ``n x z`` alone, the azimuth turns it."""
    normals = np.stack([np.array([[0.0, 0.6826, 0.7308], [-0.6476, 0.0053, -0.762]])])
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    b = intrinsic_directions(normals)[0]
    np.testing.assert_allclose(np.linalg.norm(b, axis=-1), 1.0, rtol=1e-12)
    for direction, plane in zip(b, (0, 1, 1), strict=True):
        assert abs(float(direction @ normals[0, plane])) < 1e-12
    h = fan_directions(normals[0])
    for direction, plane, turns in zip(b, (0, 1, 1), (False, False, True), strict=True):
        moved = fan_directions(normals[0, plane] + 1e-6 * direction)
        assert (float(np.linalg.norm(moved - h[plane])) > 1e-7) == turns
