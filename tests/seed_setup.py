"""The seed paper's set-up (liu2013-setup.toml) as geometry objects, for tests and benches.

Loaded with tomllib straight from the shared data file so that the tests run on
the paper's own numbers, not on a copy that could drift.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from wmps_acq.geometry import FloatArray, PlaneSet, Transmitter, TransmitterArray

#: The project's shared/ folder: beside the checkout (as CI lays it out), else the
#: workplace's own copy.
_CANDIDATES = (Path(__file__).resolve().parents[2] / "shared", Path("/work/shared"))
SHARED = next((p for p in _CANDIDATES if p.is_dir()), _CANDIDATES[-1])
SETUP_PATH = SHARED / "data" / "liu2013-setup.toml"

#: Where the target stands in the tests: ~4 m from both transmitters and in front of
#: both fans of both (checked by tests/test_solvers_patterns.py), global frame, mm.
TARGET_CENTRE_MM = np.array([3240.0, 2260.0, 0.0])


@dataclass(frozen=True)
class SeedSetup:
    """The paper's two transmitters and the six receivers of its target (object frame, mm)."""

    array: TransmitterArray
    receivers_obj_mm: FloatArray  # (6, 3)


def load_seed_setup(path: Path = SETUP_PATH) -> SeedSetup:
    """Read the paper's transmitters (printed rotations projected onto SO(3)) and receivers."""
    data = tomllib.loads(path.read_text(encoding="utf-8"))
    transmitters = [
        Transmitter(
            id=int(t["id"]),
            n1=np.asarray(t["n1"], dtype=np.float64),
            n2=np.asarray(t["n2"], dtype=np.float64),
            delta_d_mm=float(t["delta_d_mm"]),
            R_tx2glob=np.asarray(t["rotation"], dtype=np.float64),
            T_tx2glob_mm=np.asarray(t["translation_mm"], dtype=np.float64),
        )
        for t in data["transmitters"]
    ]
    receivers = np.array(
        [r["position_mm"] for r in data["objects"][0]["receivers"]], dtype=np.float64
    )
    return SeedSetup(TransmitterArray(transmitters), receivers)


def seed_pose() -> tuple[FloatArray, FloatArray]:
    """A realistic pose of the target: receivers' centroid at `TARGET_CENTRE_MM`.

    The plate's +z (its receivers' facing side) points within 15 and 35 degrees of
    the directions to transmitters 1 and 2. Returns ``(R_obj2glob, T_obj2glob_mm)``.
    """
    R = np.asarray(Rotation.from_euler("zyx", [190.0, -80.0, 5.0], degrees=True).as_matrix())
    T = TARGET_CENTRE_MM - R @ load_seed_setup().receivers_obj_mm.mean(axis=0)
    return R, T


def pose_errors(
    R_est: FloatArray, T_est: FloatArray, R_true: FloatArray, T_true: FloatArray
) -> tuple[float, float]:
    """(|T error| in mm, rotation error angle in degrees)."""
    angle = float(Rotation.from_matrix(R_est @ R_true.T).magnitude())
    return float(np.linalg.norm(T_est - T_true)), float(np.degrees(angle))


# Named visibility patterns (receiver index 0-5, transmitter id, plane 1|2) used by the
# solver tests and bench/accuracy.py. The paper's receivers 1, 3, 5 are indices 0, 2, 4.
PATTERNS: dict[str, list[tuple[int, int, int]]] = {
    # every receiver seen by both planes of both transmitters (24 planes)
    "all_by_both": [(i, t, p) for i in range(6) for t in (1, 2) for p in (1, 2)],
    # the paper's occlusion case: receivers 1, 3, 5 by transmitter 1, 2, 4, 6 by transmitter 2
    "paper_occlusion": [(i, 1 if i % 2 == 0 else 2, p) for i in range(6) for p in (1, 2)],
    # all six by transmitter 1 (or 2) only: Eq. 9 nearly singular
    "all_by_tx1": [(i, 1, p) for i in range(6) for p in (1, 2)],
    "all_by_tx2": [(i, 2, p) for i in range(6) for p in (1, 2)],
    # receivers 1, 3, 5 each by one transmitter (1 -> T1, 3 -> T2, 5 -> T1): 6 planes
    "three_by_one": [(0, 1, 1), (0, 1, 2), (2, 2, 1), (2, 2, 2), (4, 1, 1), (4, 1, 2)],
    # receivers 1-4 each by one transmitter, alternating: 8 planes
    "four_by_one": [(i, 1 + i % 2, p) for i in range(4) for p in (1, 2)],
    # single fans only: each receiver by plane 1 of one transmitter and plane 2 of the other
    "single_fans_crossed": [(i, t, 1 if (i + t) % 2 else 2) for i in range(6) for t in (1, 2)],
    # single fans only: plane 1 of both transmitters for receivers 1-3, plane 2 for 4-6
    "single_fans_split": [(i, t, 1 if i < 3 else 2) for i in range(6) for t in (1, 2)],
}


def fit_near_truth(
    planes: PlaneSet, rng: np.random.Generator
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """The hot path (`lm.refine`) and the scipy reference (`reference_fit`) from the same
    start a few mm and ~0.01 rad off the seed pose: ``(R, T, R_ref, T_ref)``; the fit
    must have converged."""
    from wmps_acq.solvers.lm import Rows, refine
    from wmps_acq.solvers.model import rms_radius
    from wmps_acq.solvers.reference import reference_fit

    receivers = load_seed_setup().receivers_obj_mm
    R_true, T_true = seed_pose()
    radius = rms_radius(receivers)
    R0 = Rotation.from_rotvec(rng.normal(0.0, 0.01, 3)).as_matrix() @ R_true
    T0 = T_true + rng.normal(0.0, 5.0, 3)
    p_rows = receivers[planes.receiver]
    fit = refine(Rows(planes, p_rows), R0[None], T0[None], radius_mm=radius)
    assert fit.converged[0]
    R_ref, T_ref = reference_fit(planes, p_rows, R0, T0, radius_mm=radius)
    return fit.R[0], fit.T[0], R_ref, T_ref
