"""Moving-target data for the tracking tests and bench/motion.py, from the emulator.

The seed paper's scenario (simulator/scenarios/liu2013.toml: its transmitters,
receivers, 2 arcsec noise) with the target's motion replaced by robot-like
back-and-forth moves. Crossings come from the emulator's own physics
(`simulator.observe`: exact crossing times of moving receivers, visibility,
noise), without the processor/network/assembler layers: cycles are grouped here
like the assembler does (one revolution of the slowest transmitter; every
other revolution by the cycle its strobe falls in), on true time. Ground truth
is the scene's analytic trajectory.
"""

from __future__ import annotations

import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

import simulator
from simulator.observe import observe
from simulator.scenario import Scenario
from simulator.scene import Scene
from wmps_acq.engine.cycle_planes import planes_from_cycle
from wmps_acq.geometry import FloatArray, IntArray, PlaneSet, Transmitter, TransmitterArray
from wmps_acq.solvers import Insufficient, PoseSolution, solve_pose
from wmps_acq.solvers.lm import Rows
from wmps_acq.solvers.model import information, rms_radius
from wmps_acq.tracking import Tracker, TrackerSettings, TrackResult

ARCSEC = np.pi / (180.0 * 3600.0)
SCENARIO_PATH = Path(simulator.__file__).parent / "scenarios" / "liu2013.toml"
#: Where the moves start: inside the paper's working volume, face to both transmitters.
START_MM = np.array([2700.0, 1900.0, -200.0])
START_OPK_DEG = np.array([90.0, 0.0, -77.5])
#: Move direction (unit) and the rotation axis in the object frame (its face normal).
MOVE_DIR = np.array([0.6, 0.64, 0.48])
ROLL_AXIS_OBJ = np.array([0.0, 0.0, 1.0])
#: Every move lasts this long: 1.2 m at 1000 mm/s peak (minimum jerk), 108 deg at 90 deg/s.
MOVE_S = 2.25
DWELL_S = 0.3
#: A visibility rule: (cycle time s, receiver, transmitter id, plane 1|2) -> kept?
Visibility = Callable[[FloatArray, IntArray, int, int], NDArray[np.bool_]]


@dataclass(frozen=True)
class CycleObs:
    """One cycle's sweeps, shaped like the assembler's CycleFrame (CycleObservations)."""

    receiver: IntArray
    transmitter: IntArray
    t_sync_s: FloatArray
    dt1_s: FloatArray
    dt2_s: FloatArray
    period_s: FloatArray
    valid1: NDArray[np.bool_]
    valid2: NDArray[np.bool_]
    weak: NDArray[np.bool_]
    outlier: NDArray[np.bool_]  # (N, 2) a reflection replaced the crossing (truth)
    period_change_rms: FloatArray  # (N,) the periods are exact here: 0


@dataclass(frozen=True)
class Run:
    """A simulated run: cycles in time order and the truth to judge poses by."""

    scene: Scene
    array: TransmitterArray
    receivers_obj_mm: FloatArray
    cycles: list[CycleObs]
    sigma_theta_rad: float

    def pose_at(self, t: float) -> tuple[FloatArray, FloatArray]:
        R, T = self.scene.trajectories[0].pose_at(t)
        return R[0], T[0]

    def planes(self, cycle: CycleObs) -> PlaneSet:
        return planes_from_cycle(cycle, self.array, self.sigma_theta_rad)[0]

    def speed_at(self, t: float) -> float:
        """True speed (mm/s) of the object origin at t."""
        dt = 1e-4
        ahead, behind = self.pose_at(t + dt)[1], self.pose_at(t - dt)[1]
        return float(np.linalg.norm(ahead - behind) / (2 * dt))

    def velocity_at(self, t: float) -> tuple[FloatArray, FloatArray]:
        """True velocity (mm/s) of the origin and angular rate (rad/s, global) at t."""
        dt = 1e-4
        (Ra, Ta), (Rb, Tb) = self.pose_at(t + dt), self.pose_at(t - dt)
        w = Rotation.from_matrix(Ra @ Rb.T).as_rotvec() / (2 * dt)
        return (Ta - Tb) / (2 * dt), w

    @staticmethod
    def outliers(cycle: CycleObs) -> NDArray[np.bool_]:
        """Per PlaneSet row of the cycle (planes_from_cycle's order): a reflection?"""
        valid = np.concatenate([cycle.valid1, cycle.valid2])
        out: NDArray[np.bool_] = np.concatenate([cycle.outlier[:, 0], cycle.outlier[:, 1]])[valid]
        return out


def moves(peak_speed_mm_s: float, n_moves: int = 2) -> dict[str, object]:
    """Waypoint motion: hold, then ``n_moves`` moves back and forth (speed 0: static).

    Peak speed ``v`` along `MOVE_DIR` and peak rate ``0.09 v`` deg/s about the
    face normal, both reached in the middle of each `MOVE_S` move.
    """
    r0 = Rotation.from_euler("xyz", START_OPK_DEG, degrees=True)
    if peak_speed_mm_s <= 0.0:
        return {"type": "static", "position_mm": START_MM.tolist(),
                "omega_phi_kappa_deg": START_OPK_DEG.tolist()}
    distance = MOVE_S * peak_speed_mm_s / 1.875
    angle = MOVE_S * 0.09 * peak_speed_mm_s / 1.875
    r1 = r0 * Rotation.from_rotvec(np.radians(angle) * ROLL_AXIS_OBJ)
    ends = [(START_MM, r0), (START_MM + distance * MOVE_DIR, r1)]
    waypoints = []
    for k in range(n_moves + 1):
        pos, rot = ends[k % 2]
        point: dict[str, object] = {
            "position_mm": pos.tolist(),
            "omega_phi_kappa_deg": rot.as_euler("xyz", degrees=True).tolist(),
            "dwell_s": DWELL_S,
        }
        if k:
            point["move_s"] = MOVE_S
        waypoints.append(point)
    return {"type": "waypoints", "max_speed_mm_s": 5000.0, "max_accel_mm_s2": 1e5,
            "max_rate_deg_s": 500.0, "max_angular_accel_deg_s2": 1e4, "waypoints": waypoints}


def scenario(
    motion: dict[str, object], duration_s: float, *, rate_jitter: float | None = None,
    **noise: float,
) -> Scenario:
    """The seed paper's scenario with the target's motion replaced, no obstacles.

    ``rate_jitter``: every transmitter's relative period jitter instead of the scenario's;
    ``noise`` overrides keys of its ``[noise]`` table (e.g. reflections).
    """
    data = tomllib.loads(SCENARIO_PATH.read_text(encoding="utf-8"))
    data["objects"][0]["motion"] = motion
    data["obstacles"] = []
    data["duration_s"] = duration_s
    data["noise"].update(noise)
    if rate_jitter is not None:
        for tx in data["transmitters"]:
            tx["rate_jitter"] = rate_jitter
    return Scenario.from_dict(data)


def simulate(
    sc: Scenario, seed: int = 0, visibility: Visibility | None = None
) -> Run:
    """Every cycle of ``sc`` (one object), optionally thinned by ``visibility``."""
    scene = Scene(sc)
    rng = np.random.default_rng(seed)
    rows = np.flatnonzero(scene.receivers.obj == 0)
    sweeps = []
    for tx in scene.transmitters:
        n = int(np.ceil((sc.duration_s - tx.phase_s) / tx.period_s)) - 1
        revs = np.arange(n)
        strobes = np.asarray(tx.phase_s + revs * tx.period_s, dtype=np.float64)
        periods = np.full(n, tx.period_s)
        obs = observe(scene, tx, revs, strobes, periods, rows, sc.noise, rng)
        sweeps.append((tx, obs))
    ref = max(scene.transmitters, key=lambda t: t.period_s)
    n_cycles = int((sc.duration_s - ref.phase_s) / ref.period_s) - 1
    cycles = []
    for k in range(n_cycles):
        start = ref.phase_s + k * ref.period_s
        parts = []
        for tx, obs in sweeps:
            t_rel = obs.t_strobe - start
            sel = np.flatnonzero((t_rel >= -1e-9) & (t_rel < ref.period_s - 1e-9))
            dt = obs.t_meas[sel] - obs.t_strobe[sel, None]
            seen = obs.seen[sel]
            receiver = np.searchsorted(rows, obs.rows[sel])
            if visibility is not None:
                for p in range(2):
                    seen[:, p] &= visibility(obs.t_strobe[sel], receiver, tx.id, p + 1)
            parts.append((receiver, np.full(sel.size, tx.id), obs.t_strobe[sel], dt, seen,
                          obs.weak[sel], np.full(sel.size, tx.period_s), obs.outlier[sel] & seen))
        cat = [np.concatenate(c) for c in zip(*parts, strict=True)]
        receiver, txid, t_sync, dt, seen, weak, period, outlier = cat
        cycles.append(CycleObs(
            receiver=receiver.astype(np.int64), transmitter=txid.astype(np.int64),
            t_sync_s=t_sync, dt1_s=np.nan_to_num(dt[:, 0]), dt2_s=np.nan_to_num(dt[:, 1]),
            period_s=period, valid1=seen[:, 0], valid2=seen[:, 1], weak=weak, outlier=outlier,
            period_change_rms=np.zeros(len(receiver)),
        ))
    array = TransmitterArray([
        Transmitter(id=t.id, n1=np.array(t.n1), n2=np.array(t.n2), delta_d_mm=t.delta_d_mm,
                    R_tx2glob=np.array(t.rotation), T_tx2glob_mm=np.array(t.translation_mm))
        for t in sc.transmitters
    ])
    return Run(scene, array, scene.receivers.pos_obj[rows], cycles,
               sc.noise.angle_sigma_arcsec * ARCSEC)


@dataclass(frozen=True)
class Record:
    """One cycle through the tracker, judged against the truth."""

    t: float  # mean crossing time of the cycle
    speed_mm_s: float
    planes: PlaneSet
    result: TrackResult
    bound: FloatArray  # static Cramer-Rao covariance of the cycle at the truth (6, 6)
    error: FloatArray | None  # published pose minus truth, contract order (6,)

    @property
    def nees(self) -> float:
        s = self.result.solution
        assert self.error is not None
        assert isinstance(s, PoseSolution)
        return float(self.error @ np.linalg.solve(s.covariance, self.error))


def track(
    run: Run, settings: TrackerSettings | None = None, *, robust: bool = False
) -> list[Record]:
    """Every cycle of ``run`` through a tracker (static solver: the default strategy)."""
    p = run.receivers_obj_mm
    tracker = Tracker(p, settings or TrackerSettings())

    def static_solve(planes: PlaneSet, prior: PoseSolution | None) -> PoseSolution | Insufficient:
        return solve_pose(planes, p, prior=prior, robust=robust)

    records = []
    for cycle in run.cycles:
        planes = run.planes(cycle)
        result = tracker.step(planes, static_solve)
        t = float(np.mean(planes.time_s))
        s = result.solution
        error = None
        if isinstance(s, PoseSolution):
            error = pose_error(run, s.R_obj2glob, s.T_obj2glob_mm, s.t_s)[2]
        records.append(Record(t, run.speed_at(t), planes, result, static_bound(run, planes, t),
                              error))
    return records


def rms_ratio(records: list[Record]) -> tuple[float, float]:
    """RMS position and rotation error of the published poses over the static bound's."""
    err = np.array([r.error for r in records if r.error is not None])
    bound = np.array([np.diag(r.bound) for r in records if r.error is not None])
    pos = np.sqrt(np.mean(np.sum(err[:, 3:] ** 2, axis=1)) / np.mean(np.sum(bound[:, 3:], axis=1)))
    rot = np.sqrt(np.mean(np.sum(err[:, :3] ** 2, axis=1)) / np.mean(np.sum(bound[:, :3], axis=1)))
    return float(pos), float(rot)


def static_bound(run: Run, planes: PlaneSet, t: float) -> FloatArray:
    """Cramer-Rao covariance (6x6, contract order) of a static pose from ``planes`` at truth."""
    R, T = run.pose_at(t)
    p = run.receivers_obj_mm
    rows = Rows(planes, p[planes.receiver])
    Jw, c, _, _ = rows.weighted_jacobian(R, T)
    radius = max(rms_radius(p[np.unique(planes.receiver)]), 1.0)
    return information(Jw, c - T, radius).covariance


def pose_error(run: Run, R: FloatArray, T: FloatArray, t: float) -> tuple[float, float, FloatArray]:
    """(|position error| mm, rotation error angle rad, 6-vector in contract order) at t."""
    R0, T0 = run.pose_at(t)
    w = Rotation.from_matrix(R @ R0.T).as_rotvec()
    dT = T - T0
    return float(np.linalg.norm(dT)), float(np.linalg.norm(w)), np.concatenate([w, dT])


def flicker(
    t_from: float, t_to: float, n_min: int = 3, n_max: int = 5, seed: int = 0
) -> Visibility:
    """Occlusion over [t_from, t_to): each cycle keeps a random 3..5 of its 24 planes.

    A cycle is one revolution of transmitter 1 (30 rev/s, phase 0, the
    reference); within it every (receiver, transmitter, plane) is kept or hidden
    as a whole, so a plane of the 35 rev/s transmitter seen twice in a cycle
    counts once. Outside the interval everything the emulator sees is kept.
    """
    identities = [(r, tx, p) for r in range(6) for tx in (1, 2) for p in (1, 2)]

    def keep(t: FloatArray, receiver: IntArray, tx: int, plane: int) -> NDArray[np.bool_]:
        out = (t < t_from) | (t >= t_to)
        for i in np.flatnonzero(~out):
            rng = np.random.default_rng([seed, int(np.floor(t[i] * 30.0 + 1e-6))])
            chosen = rng.choice(len(identities), int(rng.integers(n_min, n_max + 1)), False)
            out[i] = (int(receiver[i]), tx, plane) in {identities[k] for k in chosen}
        return out

    return keep
