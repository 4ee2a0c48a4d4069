"""An exact scale-bar session generator for the calibration tests, and its own checks.

Independent of the code under test: crossing angles come from the closed form
of WSP/1 section 1. With ``x_t = (r cos phi, r sin phi, z)`` and
``(n_x, n_y) = rho (cos beta, sin beta)``, plane p contains x_t when
``cos(phi - theta - beta) = -(n_z z + d) / (r rho)``; of the two roots the fan
side ``(Rz(theta) h) . x_t > 0`` (``h = unit(n x z)``) keeps
``theta = phi - beta + arccos(...)``. The transmitters stand ~4 m around a
3 m x 3 m x 2 m volume like the seed paper's set-up, their intrinsics are the
paper's (Liu et al. 2013, Sec. 4.1) and two variants of them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from drivers.recording import RecordingWriter
from simulator.emulator import Emulator
from simulator.scenario import Scenario
from wmps_acq.calibration.model import CalibrationProblem, ControlPoints, Crossings, Intrinsics
from wmps_acq.geometry import FloatArray, IntArray, Transmitter, TransmitterArray

ARCSEC = np.pi / 180.0 / 3600.0
N1 = [[0.0, 0.6826, 0.7308], [0.0, 0.7423, 0.6701], [0.0, 0.7100, 0.7042], [0.0, 0.6950, 0.7190]]
N2 = [
    [-0.6476, 0.0053, -0.7620],
    [-0.7068, 0.0003, -0.7074],
    [-0.6800, 0.0100, -0.7331],
    [-0.7000, -0.0050, -0.7141],
]
DELTA_D = [2.1509, 1.1920, 1.6000, 1.8000]
#: Working volume centre and half sizes (mm), and the bar length (mm).
CENTRE = np.array([0.0, 0.0, 1000.0])
HALF = np.array([1500.0, 1500.0, 1000.0])
BAR_MM = 1200.0
#: A fan reaches receivers within this elevation of the transmitter's horizon (rad).
MAX_ELEVATION = np.radians(45.0)


def seed_intrinsics(n_tx: int) -> Intrinsics:
    """Intrinsics of transmitters 1..n_tx (the paper's two, then the variants)."""
    return Intrinsics.from_values(list(range(1, n_tx + 1)), [np.array(v) for v in N1[:n_tx]],
                                  [np.array(v) for v in N2[:n_tx]], DELTA_D[:n_tx])


def exact_thetas(normal: FloatArray, d: float, x_t: FloatArray) -> FloatArray:
    """Scan angles (rad, [0, 2 pi)) at which the plane (normal, d) crosses points x_t (N, 3).

    NaN where the plane never reaches a point (|kappa| > 1: too steep above or below).
    """
    r = np.hypot(x_t[:, 0], x_t[:, 1])
    phi = np.arctan2(x_t[:, 1], x_t[:, 0])
    rho = np.hypot(normal[0], normal[1])
    beta = np.arctan2(normal[1], normal[0])
    kappa = -(normal[2] * x_t[:, 2] + d) / (r * rho)
    with np.errstate(invalid="ignore"):  # out of reach: NaN, as documented
        theta: FloatArray = np.mod(phi - beta + np.arccos(kappa), 2 * np.pi)
    return theta


@dataclass(frozen=True)
class Scene:
    """A generated session: the problem and the truth in the global frame."""

    problem: CalibrationProblem
    R_true: FloatArray
    T_true: FloatArray
    points_true: FloatArray

    def truth_in_gauge(self) -> tuple[FloatArray, FloatArray]:
        """True extrinsics in the gauge frame (the reference frame without control points)."""
        if self.problem.control is not None:
            return self.R_true, self.T_true
        ref = self.problem.reference
        R0, T0 = self.R_true[ref], self.T_true[ref]
        return R0.T @ self.R_true, (self.T_true - T0) @ R0


def true_transmitters(n_tx: int, rng: np.random.Generator) -> tuple[FloatArray, FloatArray]:
    """Transmitters on a ~4 m circle around the volume, axes tilted by up to 2 degrees; two
    stand 90 degrees apart as seen from the volume centre (as in the seed paper), not
    opposite (their baseline would cross the volume, where two bearings are collinear)."""
    R, T = [], []
    step = np.pi / 2 if n_tx == 2 else 2 * np.pi / n_tx
    for k in range(n_tx):
        azimuth = step * k + 0.3
        tilt = Rotation.from_rotvec(np.radians(2.0) * rng.uniform(-1, 1, 3) * [1, 1, 0])
        yaw = Rotation.from_euler("z", rng.uniform(0, 2 * np.pi))
        R.append((tilt * yaw).as_matrix())
        offset = [4000 * np.cos(azimuth), 4000 * np.sin(azimuth), rng.uniform(-500, 500)]
        T.append(CENTRE + np.array(offset))
    return np.array(R), np.array(T)


def observe(
    intrinsics: Intrinsics, R: FloatArray, T: FloatArray, points: FloatArray
) -> tuple[IntArray, IntArray, IntArray, FloatArray]:
    """Noise-free crossings of every point by every transmitter whose fan reaches it.

    Returns ``(point, transmitter, plane, theta)`` arrays."""
    rows: list[tuple[np.ndarray[Any, Any], ...]] = []
    for k in range(len(intrinsics)):
        x_t = (points - T[k]) @ R[k]
        elevation = np.arctan2(x_t[:, 2], np.hypot(x_t[:, 0], x_t[:, 1]))
        seen = np.flatnonzero(np.abs(elevation) < MAX_ELEVATION)
        for p in range(2):
            theta = exact_thetas(intrinsics.normals[k, p], intrinsics.offsets[k, p], x_t[seen])
            ok = np.isfinite(theta)
            rows.append((seen[ok], np.full(ok.sum(), k), np.full(ok.sum(), p), theta[ok]))
    point, tx, plane, theta = (np.concatenate(col) for col in zip(*rows, strict=True))
    return point.astype(np.int64), tx.astype(np.int64), plane.astype(np.int64), theta


def make_scene(
    n_tx: int = 3,
    n_positions: int = 60,
    noise_arcsec: float = 2.0,
    seed: int = 1,
    *,
    rotate_bar: bool = True,
    horizontal_bar: bool = False,
    blind: int | None = None,
    n_control: int = 0,
    bar_sigma_mm: float = 0.005,
    centre_half: FloatArray = HALF - BAR_MM / 2,
) -> Scene:
    """A bar moved through the volume (and optional static control receivers), observed.

    ``horizontal_bar`` keeps the bar level (turned about z only), ``blind`` names a
    transmitter row that never sees anything, ``centre_half`` the half sizes of the box
    the bar centres fill (mm). Control receivers average 100 revolutions, so their
    angles are 10 times less noisy.
    """
    rng = np.random.default_rng(seed)
    intrinsics = seed_intrinsics(n_tx)
    R, T = true_transmitters(n_tx, rng)
    centres = CENTRE + rng.uniform(-1, 1, (n_positions, 3)) * centre_half
    if rotate_bar:
        direction = rng.normal(size=(n_positions, 3))
    else:
        direction = np.tile([1.0, 0.3, 0.2], (n_positions, 1))
    if horizontal_bar:
        direction[:, 2] = 0.0
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    ends = np.stack([centres - BAR_MM / 2 * direction, centres + BAR_MM / 2 * direction], 1)
    control_xyz = CENTRE + rng.uniform(-1, 1, (n_control, 3)) * HALF
    points = np.concatenate([ends.reshape(-1, 3), control_xyz])
    point, tx, plane, theta = observe(intrinsics, R, T, points)
    keep = tx != blind
    point, tx, plane, theta = point[keep], tx[keep], plane[keep], theta[keep]
    sigma = np.where(point >= 2 * n_positions, 0.1, 1.0) * noise_arcsec * ARCSEC
    theta = np.mod(theta + rng.normal(size=theta.shape) * sigma, 2 * np.pi)
    control = None
    if n_control:
        control = ControlPoints(
            np.arange(2 * n_positions, len(points)), control_xyz, np.full(n_control, 0.005)
        )
    problem = CalibrationProblem(
        intrinsics=intrinsics,
        crossings=Crossings(point, tx, plane, theta, np.maximum(sigma, 1e-3 * ARCSEC)),
        n_points=len(points),
        bar_a=np.arange(0, 2 * n_positions, 2),
        bar_b=np.arange(1, 2 * n_positions, 2),
        bar_length_mm=BAR_MM,
        bar_sigma_mm=bar_sigma_mm,
        reference=0,
        control=control,
    )
    return Scene(problem, R, T, points)


def measure(
    intrinsics: Intrinsics, R_true: FloatArray, T_true: FloatArray, R: FloatArray,
    T: FloatArray, targets_glob: FloatArray,
) -> FloatArray:
    """Locate receivers at ``targets_glob`` (noise-free crossings by the true transmitters
    R_true, T_true) with transmitters (R, T) by least-squares plane intersection, with the
    service's plane model (`TransmitterArray.planes`)."""
    point, tx, plane, theta = observe(intrinsics, R_true, T_true, targets_glob)
    array = TransmitterArray([
        Transmitter(int(intrinsics.ids[k]), intrinsics.normals[k, 0], intrinsics.normals[k, 1],
                    float(intrinsics.delta_d_mm[k]), R[k], T[k]) for k in range(len(intrinsics))
    ])
    n, d, _, _ = array.planes(tx, plane, theta)
    A = np.zeros((len(targets_glob), 3, 3))
    b = np.zeros((len(targets_glob), 3))
    np.add.at(A, point, np.einsum("ni,nj->nij", n, n))
    np.add.at(b, point, -d[:, None] * n)
    return np.asarray(np.linalg.solve(A, b[..., None])[..., 0], dtype=np.float64)


def volume_rms_mm(
    intrinsics: Intrinsics, R_glob: FloatArray, T_glob: FloatArray, R_gauge: FloatArray,
    T_gauge: FloatArray, R_est: FloatArray, T_est: FloatArray,
) -> float:
    """RMS distance between points measured with estimated extrinsics and with the true
    ones, both in the gauge frame, over a 5 x 5 x 4 grid filling the working volume.
    (R_glob, T_glob) is the truth that generates the angles, (R_gauge, T_gauge) the same
    truth in the gauge frame."""
    axes = [np.linspace(-1, 1, 5), np.linspace(-1, 1, 5), np.linspace(-1, 1, 4)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3) * HALF + CENTRE
    diff = (measure(intrinsics, R_glob, T_glob, R_est, T_est, grid)
            - measure(intrinsics, R_glob, T_glob, R_gauge, T_gauge, grid))
    return float(np.sqrt(np.mean(np.sum(diff**2, axis=1))))


def test_generated_angles_put_points_on_the_model_planes_and_fan_side() -> None:
    scene = make_scene(n_tx=2, n_positions=10, noise_arcsec=0.0)
    intr, c = scene.problem.intrinsics, scene.problem.crossings
    array = TransmitterArray(
        [
            Transmitter(
                int(intr.ids[k]),
                intr.normals[k, 0],
                intr.normals[k, 1],
                float(intr.delta_d_mm[k]),
                scene.R_true[k],
                scene.T_true[k],
            )
            for k in range(2)
        ]
    )
    n, d, _, pivots = array.planes(c.transmitter, c.plane, c.theta)
    residual = np.einsum("ij,ij->i", n, scene.points_true[c.point]) + d
    np.testing.assert_allclose(residual, 0.0, atol=1e-8)
    # Fan side (WSP/1 section 1): the rotated fan direction points at the receiver.
    normals = intr.normals[c.transmitter, c.plane]
    h = np.cross(normals, [0.0, 0.0, 1.0])
    c_, s_ = np.cos(c.theta), np.sin(c.theta)
    h_rot = np.stack([c_ * h[:, 0] - s_ * h[:, 1], s_ * h[:, 0] + c_ * h[:, 1], h[:, 2]], -1)
    x_t = np.einsum("nji,nj->ni", scene.R_true[c.transmitter], scene.points_true[c.point] - pivots)
    assert np.all(np.einsum("ij,ij->i", h_rot, x_t) > 0)
    assert len(c) == 2 * 2 * 20  # every end seen by both fans of both transmitters


def test_seed_paper_fans_start_on_x_and_y() -> None:
    # WSP/1 section 1: for the paper's transmitters fan 1 starts on +x, fan 2 on +y.
    n1, n2 = np.array(N1[0]), np.array(N2[0]) / np.linalg.norm(N2[0])
    on_x = exact_thetas(n1 / np.linalg.norm(n1), 0.0, np.array([[1000.0, 0.0, 0.0]]))
    on_y = exact_thetas(n2, 0.0, np.array([[0.0, 1000.0, 0.0]]))
    assert min(on_x[0], 2 * np.pi - on_x[0]) < 1e-9
    assert min(on_y[0], 2 * np.pi - on_y[0]) < 1e-2


def bar_scenario(
    n_tx: int,
    n_positions: int,
    seed: int = 1,
    *,
    noise_arcsec: float = 2.0,
    rotate_bar: bool = True,
    dwell_s: float = 0.6,
    control_xyz_mm: FloatArray | None = None,
    outlier_probability: float = 0.0,
    rate_jitter: float = 0.0,
) -> tuple[Scenario, FloatArray, FloatArray]:
    """An emulator scenario of a scale-bar session (receivers 1:1 and 1:2, BAR_MM apart).

    Transmitters as `true_transmitters`, spinning at 12, 14, ... rev/s (slow, so that
    emulation stays quick; a 0.6 s dwell still gives ~7 revolutions). The bar moves fast
    between dwells (a test does not wait for a careful operator). ``control_xyz_mm``
    adds static receivers 1:11, 1:12, ... at those global points; ``outlier_probability``
    is the emulator's chance of a reflection (0.2 to 3 degrees off), ``rate_jitter`` the
    transmitters' relative revolution-to-revolution period jitter. Returns the scenario
    and the true extrinsics (R, T) in the global frame.
    """
    R, T = true_transmitters(n_tx, np.random.default_rng(seed))
    transmitters = [
        {"id": k + 1, "n1": N1[k], "n2": N2[k], "delta_d_mm": DELTA_D[k],
         "rotation": R[k].tolist(), "translation_mm": T[k].tolist(),
         "rev_per_s": 12.0 + 2 * k, "phase_s": 0.003 * k, "fan_opening_deg": 100.0,
         "rate_jitter": rate_jitter}
        for k in range(n_tx)
    ]
    lo, hi = CENTRE - HALF + BAR_MM / 2, CENTRE + HALF - BAR_MM / 2
    motion = {"type": "scale_bar", "volume_min_mm": lo.tolist(), "volume_max_mm": hi.tolist(),
              "count": n_positions, "dwell_s": dwell_s, "seed": seed, "max_speed_mm_s": 8000.0,
              "max_accel_mm_s2": 50000.0, "max_rate_deg_s": 1500.0,
              "max_angular_accel_deg_s2": 12000.0}
    if not rotate_bar:  # the same orientation at every position: waypoints, not scale_bar
        rng = np.random.default_rng(seed)
        points = lo + rng.random((n_positions, 3)) * (hi - lo)
        motion = {key: motion[key] for key in ("max_speed_mm_s", "max_accel_mm_s2")}
        motion |= {"type": "waypoints", "waypoints": [
            {"position_mm": p.tolist(), "omega_phi_kappa_deg": [10.0, 20.0, 30.0],
             "dwell_s": dwell_s} for p in points]}
    bar = {"name": "bar", "cone_half_angle_deg": 180.0, "motion": motion, "receivers": [
        {"processor": 1, "channel": 1, "position_mm": [-BAR_MM / 2, 0.0, 0.0]},
        {"processor": 1, "channel": 2, "position_mm": [BAR_MM / 2, 0.0, 0.0]},
    ]}
    controls = [
        {"name": f"control{i}", "cone_half_angle_deg": 180.0,
         "motion": {"type": "static", "position_mm": p.tolist()},
         "receivers": [{"processor": 1, "channel": 11 + i, "position_mm": [0.0, 0.0, 0.0]}]}
        for i, p in enumerate(np.zeros((0, 3)) if control_xyz_mm is None else control_xyz_mm)
    ]
    scenario = Scenario.from_dict({
        "format": "wmps-sim/1", "name": "scale-bar", "seed": seed, "duration_s": 1.0,
        "noise": {"angle_sigma_arcsec": noise_arcsec,
                  "outlier_probability": outlier_probability},
        "transmitters": transmitters, "processors": [{"id": 1}], "objects": [bar, *controls],
    })
    last_dwell = Emulator(scenario).truth.static_windows("bar")[-1][0]
    scenario = scenario.model_copy(update={"duration_s": last_dwell + dwell_s})
    return scenario, R, T


def record(scenario: Scenario, path: Path) -> None:
    """Emulate a scenario into a recording file, every frame with its host time."""
    with RecordingWriter(path, {"scenario": scenario.name}) as writer:
        for datagram in Emulator(scenario).datagrams():
            for frame in datagram.frames:
                writer.write(datagram.host_time_s, f"udp:{datagram.processor_id}", frame)
