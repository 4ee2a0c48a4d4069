"""An independent closed-form crossing generator, written from WSP/1 section 1 alone.

It does not use `wmps_acq.geometry`'s plane maths: for a receiver at x_t in the
transmitter frame it solves ``(Rz(theta) n_p) . x_t + d_p = 0`` for theta in closed
form and keeps the root on the fan side, ``(Rz(theta) h_p) . x_t > 0`` with
``h_p = unit(n_p x z)``. Only then are the PlaneSet rows built from those angles
through `TransmitterArray.planes` (the code under test), so a sign or frame error in
either side shows up as a non-zero residual at the true pose.

Writing ``n_p = (a, b, c)`` and ``x_t = (x, y, z)``:
``(Rz(theta) n_p) . x_t = cos(theta) (a x + b y) + sin(theta) (a y - b x) + c z``,
so ``A cos(theta) + B sin(theta) = -(c z + d_p)`` with ``A = a x + b y``,
``B = a y - b x``: ``theta = atan2(B, A) +- arccos(-(c z + d_p) / hypot(A, B))``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from wmps_acq.geometry import FloatArray, PlaneSet, TransmitterArray

TWO_PI = 2.0 * np.pi


def crossing_angle(n_p: FloatArray, d_p: float, x_t: FloatArray) -> float | None:
    """Scan angle (rad, [0, 2 pi)) at which plane (n_p, d_p) crosses x_t, None if never.

    None when the receiver lies inside the cone the plane never sweeps
    (``|c z + d| > hypot(A, B)``).
    """
    a, b, c = (float(v) for v in n_p)
    x, y, z = (float(v) for v in x_t)
    A, B, C = a * x + b * y, a * y - b * x, c * z + d_p
    rho = float(np.hypot(A, B))
    if rho == 0.0 or abs(C) > rho:
        return None
    phi = float(np.arctan2(B, A))
    half = float(np.arccos(-C / rho))
    h = np.array([b, -a, 0.0]) / float(np.hypot(a, b))  # unit(n_p x z)
    for theta in (phi + half, phi - half):
        c_t, s_t = np.cos(theta), np.sin(theta)
        h_rot = np.array([c_t * h[0] - s_t * h[1], s_t * h[0] + c_t * h[1], 0.0])
        if float(h_rot @ x_t) > 0.0:
            return float(np.mod(theta, TWO_PI))
    return None


def exact_angles(
    array: TransmitterArray,
    points_glob_mm: FloatArray,
    visibility: Sequence[tuple[int, int, int]],
) -> FloatArray:
    """The exact scan angle (rad) of each (receiver index, transmitter id, plane 1|2) triple.

    Raises ValueError when a requested plane never crosses its receiver.
    """
    thetas = []
    for receiver, tx_id, plane in visibility:
        tx = array.transmitters[array.index_of(tx_id)]
        x_t = tx.R_tx2glob.T @ (points_glob_mm[receiver] - tx.T_tx2glob_mm)
        n_p = tx.n1 if plane == 1 else tx.n2
        d_p = 0.0 if plane == 1 else float(tx.n2[2]) * tx.delta_d_mm
        theta = crossing_angle(n_p, d_p, x_t)
        if theta is None:
            raise ValueError(f"plane {plane} of transmitter {tx_id} never crosses {receiver}")
        thetas.append(theta)
    return np.array(thetas)


def exact_planes(
    array: TransmitterArray,
    points_glob_mm: FloatArray,
    visibility: Sequence[tuple[int, int, int]],
    *,
    sigma_theta_rad: float = 1e-5,
    time_s: float = 0.0,
    theta_noise_rad: FloatArray | None = None,
) -> PlaneSet:
    """PlaneSet rows for ``visibility`` = (receiver index, transmitter id, plane 1|2) triples.

    ``points_glob_mm`` are the receivers' true global positions. ``theta_noise_rad``
    (one per triple) is added to the exact angles, to simulate noise or an outlier.
    Raises ValueError when a requested plane never crosses its receiver.
    """
    theta_arr = exact_angles(array, points_glob_mm, visibility)
    tx_rows = [array.index_of(tx_id) for _, tx_id, _ in visibility]
    plane_idx = [plane - 1 for _, _, plane in visibility]
    if theta_noise_rad is not None:
        theta_arr = theta_arr + theta_noise_rad
    normals, offsets, tangents, pivots = array.planes(
        np.array(tx_rows), np.array(plane_idx), theta_arr
    )
    n = len(visibility)
    return PlaneSet(
        normals=normals,
        offsets=offsets,
        tangents=tangents,
        pivots=pivots,
        receiver=np.array([v[0] for v in visibility], dtype=np.int64),
        transmitter=np.array([v[1] for v in visibility], dtype=np.int64),
        plane=np.array([v[2] for v in visibility], dtype=np.int64),
        time_s=np.full(n, time_s),
        sigma_theta_rad=np.full(n, sigma_theta_rad),
    )


def full_visibility(n_receivers: int, tx_ids: Sequence[int]) -> list[tuple[int, int, int]]:
    """Every receiver seen by both planes of every listed transmitter."""
    return [(i, t, p) for i in range(n_receivers) for t in tx_ids for p in (1, 2)]


def noisy_planes(
    array: TransmitterArray,
    points_glob_mm: FloatArray,
    visibility: Sequence[tuple[int, int, int]],
    sigma_theta_rad: float,
    rng: np.random.Generator,
    noise_factor: float = 1.0,
) -> PlaneSet:
    """`exact_planes` with Gaussian scan-angle noise of ``noise_factor * sigma_theta_rad``."""
    noise = rng.normal(0.0, noise_factor * sigma_theta_rad, len(visibility))
    return exact_planes(
        array, points_glob_mm, visibility, sigma_theta_rad=sigma_theta_rad, theta_noise_rad=noise
    )
