"""From the two fans' scan angles at one receiver to the ray it lies on (transmitter frame).

A receiver crossed by both planes of one transmitter lies on the line where the
two rotated planes meet: ``m_1 . x = 0`` and ``m_2 . x + d_2 = 0`` with
``m_p = Rz(theta_p) n_p`` (WSP/1 section 1). Plane 1 passes through the
transmitter origin, plane 2 through ``(0, 0, -delta_d)``, so the line misses
the origin by about delta_d (a few mm): it is a *ray* with an origin, handled
exactly here. Its direction is a bearing, the transmitter behaving as an
omnidirectional camera; the sign is fixed by the fan side (the fan of plane 1
emits toward ``Rz(theta_1) h_1``, ``h_1 = unit(n_1 x z)``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from wmps_acq.geometry import FloatArray, fan_directions

#: Planes closer to parallel than this (sin of their angle) give no usable line.
MIN_PLANE_ANGLE_SIN = 1e-3


@dataclass(frozen=True)
class Rays:
    """Rays in a transmitter frame: ``origins[i] + s * directions[i]``, s > 0 (mm).

    ``origins`` is the point of the line nearest the transmitter origin,
    ``directions`` unit vectors pointing from the transmitter toward the receiver.
    Rows whose planes were (near) parallel are NaN.
    """

    origins: FloatArray
    directions: FloatArray


def rotated(vectors: FloatArray, theta: FloatArray) -> FloatArray:
    """``Rz(theta[i]) @ vectors[i]`` for (N, 3) vectors and (N,) angles in rad."""
    c, s = np.cos(theta), np.sin(theta)
    x, y, z = vectors[:, 0], vectors[:, 1], vectors[:, 2]
    return np.stack([c * x - s * y, s * x + c * y, z], -1)


def bearing_rays(
    n1: FloatArray, n2: FloatArray, d2: FloatArray, theta1: FloatArray, theta2: FloatArray
) -> Rays:
    """The rays of receivers crossed by both planes.

    ``n1, n2`` are (N, 3) unit initial normals (one row per receiver, so that
    several transmitters can be mixed), ``d2`` the (N,) plane-2 offsets
    ``n_2z * delta_d`` (mm) and ``theta1, theta2`` the scan angles (rad).
    """
    m1 = rotated(n1, theta1)
    m2 = rotated(n2, theta2)
    u = np.cross(m1, m2)
    sin_angle = np.linalg.norm(u, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        u = u / sin_angle[:, None]
        side = np.einsum("ij,ij->i", u, rotated(fan_directions(n1), theta1))
        u = np.where((side < 0.0)[:, None], -u, u)
        # Nearest point of the line to the origin: a m1 + b m2 with m1.p = 0, m2.p = -d2.
        c = np.einsum("ij,ij->i", m1, m2)
        b = -d2 / (1.0 - c * c)
        origins = (-c * b)[:, None] * m1 + b[:, None] * m2
    bad = ~(sin_angle > MIN_PLANE_ANGLE_SIN)
    u[bad] = np.nan
    origins[bad] = np.nan
    return Rays(origins, u)
