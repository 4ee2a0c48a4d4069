"""three_point (the seed paper's Eqs. 6-7 by LM from the previous pose) with few planes.

With two planes on each of its three receivers, Eq. 7 is 6 plane equations and 3
distances for 9 unknowns: several exact roots, and LM from a prior the body has moved
away from ends at any of them. The method now publishes the root the prior picks (the
nearest, by all_planes' `ROOT_MARGIN` rule over every root that fits) or refuses; and
it refuses a pose that fails the chi2 gate or whose covariance is no determined pose's.
Judged against the truth (noise-free crossings, or the emulator's trajectory).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from tests.exact_crossings import exact_planes, full_visibility
from tests.seed_setup import PATTERNS, load_seed_setup, seed_pose
from tests.tracking_scenes import (
    MOVE_DIR,
    START_MM,
    START_OPK_DEG,
    Run,
    pose_error,
    scenario,
    simulate,
)
from wmps_acq.engine.pose_engine import ObjectModel, PoseEngine
from wmps_acq.geometry import FloatArray, IntArray
from wmps_acq.solvers import Insufficient, PoseSolution, solve_pose

SETUP = load_seed_setup()
R_TRUE, T_TRUE = seed_pose()
POINTS = SETUP.receivers_obj_mm @ R_TRUE.T + T_TRUE
#: 99.99 % of chi2(6): a published pose's NEES against the truth beyond it is wrong.
NEES_GATE = float(chi2.isf(1e-4, 6))


def _prior(rng: np.random.Generator, deg: float, mm: float) -> PoseSolution:
    """A previous pose ``deg`` and ``mm`` from the truth, in random directions."""
    full = solve_pose(exact_planes(SETUP.array, POINTS, full_visibility(6, [1, 2])),
                      SETUP.receivers_obj_mm)
    assert isinstance(full, PoseSolution)
    u, v = rng.normal(size=3), rng.normal(size=3)
    turn = Rotation.from_rotvec(np.radians(deg) * u / np.linalg.norm(u)).as_matrix()
    return dataclasses.replace(
        full, R_obj2glob=turn @ R_TRUE, T_obj2glob_mm=T_TRUE + mm * v / np.linalg.norm(v)
    )


def _error(sol: PoseSolution) -> tuple[float, float]:
    """(|position error| mm, rotation error rad) against the seed pose."""
    w = Rotation.from_matrix(sol.R_obj2glob @ R_TRUE.T).as_rotvec()
    return float(np.linalg.norm(sol.T_obj2glob_mm - T_TRUE)), float(np.linalg.norm(w))


def test_three_point_publishes_the_root_its_prior_picks_or_refuses() -> None:
    """Receivers 1, 3, 5 seen by transmitters 1, 2, 1 (6 planes, noise-free): a second
    exact root lies 48 mm / 21 deg away. From priors 5 deg / 50 mm off, LM ended there
    in 35 % of solves, published with a 1-sigma of tenths of a mm; from 1 deg / 10 mm it
    never did. Now the near priors still give the true pose, and the far ones, which are
    as far from either root, give "cannot decide between roots"."""
    planes = exact_planes(SETUP.array, POINTS, PATTERNS["three_by_one"])
    rng = np.random.default_rng(3)
    published = {1.0: 0, 5.0: 0}
    for deg, mm, n in ((1.0, 10.0, 6), (5.0, 50.0, 10)):
        for _ in range(n):
            sol = solve_pose(planes, SETUP.receivers_obj_mm, method="three_point",
                             prior=_prior(rng, deg, mm))
            if isinstance(sol, Insufficient):
                assert "cannot decide between roots" in sol.reason, sol.reason
                continue
            assert sol.method == "three_point"
            dT, dR = _error(sol)
            assert dT < 1e-6, (deg, mm, dT)
            assert dR < 1e-8, (deg, mm, np.degrees(dR))
            published[deg] += 1
    assert published[1.0] == 6  # every near prior decides
    assert published[5.0] < 10  # and some far ones cannot


#: After the hidden move: receivers 1, 3, 5 each by both fans of transmitters 1, 2, 1.
PAPER_135 = {(0, 1), (2, 2), (4, 1)}
HIDDEN = (0.5, 1.2)


def _hidden_move(dist_mm: float, turn_deg: float) -> Run:
    """Still and fully seen, hidden for 0.7 s (within the engine's 1 s prior age) while it
    moves ``dist_mm`` and turns ``turn_deg``, then still again, seen as PAPER_135."""
    r0 = Rotation.from_euler("xyz", START_OPK_DEG, degrees=True)
    r1 = r0 * Rotation.from_rotvec(np.radians(turn_deg) * np.array([0.0, 0.0, 1.0]))
    motion = {
        "type": "waypoints", "max_speed_mm_s": 5000.0, "max_accel_mm_s2": 1e6,
        "max_rate_deg_s": 2000.0, "max_angular_accel_deg_s2": 1e6, "waypoints": [
            {"position_mm": START_MM.tolist(), "omega_phi_kappa_deg": START_OPK_DEG.tolist(),
             "dwell_s": 0.5},
            {"position_mm": (START_MM + dist_mm * MOVE_DIR).tolist(),
             "omega_phi_kappa_deg": r1.as_euler("xyz", degrees=True).tolist(),
             "dwell_s": 1.5, "move_s": 0.7},
        ],
    }  # fmt: skip

    def seen(t: FloatArray, receiver: IntArray, tx: int, plane: int) -> NDArray[np.bool_]:
        hidden = (t >= HIDDEN[0]) & (t < HIDDEN[1])
        pattern = np.array([(int(r), tx) in PAPER_135 for r in receiver], dtype=bool)
        out: NDArray[np.bool_] = ~hidden & ((t < HIDDEN[1]) | pattern)
        return out

    return simulate(scenario(motion, 2.2), seed=0, visibility=seen)


@pytest.mark.parametrize(("dist_mm", "turn_deg"), [(0.0, 0.0), (30.0, 3.0), (300.0, 30.0)])
def test_a_stale_prior_publishes_no_wrong_root(dist_mm: float, turn_deg: float) -> None:
    """``method = "three_point"``, no tracker: after the hidden move LM from the stale
    prior ended at a wrong root, published it at a tight covariance, and that pose was
    the next cycle's prior: 300 mm / 30 deg: every cycle 60 mm / 17 deg off at a stated
    0.28 mm (NEES 3e5); 30 mm / 3 deg: 27 of 28 beyond chi2(6). Still throughout: poses
    stated to 1350 mm. Now each published pose agrees with the truth, to a stated 1-sigma
    that is a pose's; the rest are refused, saying why (after the moves every cycle: the
    stale prior is as far from two roots, then too old)."""
    run = _hidden_move(dist_mm, turn_deg)
    target = ObjectModel("target", run.receivers_obj_mm, tuple(f"1:{c}" for c in range(1, 7)))
    engine = PoseEngine(run.array, [target], method="three_point",
                        sigma_theta_rad=run.sigma_theta_rad, tracking=None)
    after, published = 0, 0
    for k, cycle in enumerate(run.cycles):
        sol = engine.solve_object("target", k, cycle).solution
        if float(np.mean(cycle.t_sync_s)) < HIDDEN[1] + 0.01:
            continue
        after += 1
        if isinstance(sol, Insufficient):
            assert sol.method == "three_point"
            assert sol.reason
            continue
        assert isinstance(sol, PoseSolution)
        _, _, err = pose_error(run, sol.R_obj2glob, sol.T_obj2glob_mm, sol.t_s)
        nees = float(err @ np.linalg.solve(sol.covariance, err))
        assert nees <= NEES_GATE, (k, nees, err)
        assert sol.std_position_mm.max() < 100.0, (k, sol.std_position_mm)
        assert sol.std_rotation_deg.max() < 10.0, (k, sol.std_rotation_deg)
        published += 1
    assert after >= 25
    if dist_mm == 0.0:  # a still body: the previous pose decides about every other cycle
        assert published >= 10
