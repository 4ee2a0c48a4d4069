"""Static poses under transmitter period jitter: the shared revolution noise weighed as
correlated (the service) against the same crossings weighed as independent.

A scan angle divides by the previous revolution's period, so a jittering spin
puts one relative error on every crossing of a revolution (docs/solvers.md,
shared revolution noise). For still objects, the emulator's output is decoded
and assembled as the service does; every cycle's planes are solved by the
static solver twice, with the planes' revolution labels (`PlaneSet.jitter`) and
without them (the same marginal sigmas, independent); the poses of the complete
cycles are judged
against the truth: NEES (6 expected when the covariance is honest) and the RMS
position error. The tracked service's own poses are counted by source: a
"track" pose of a still body is one the stillness test took for moving.

Run: .venv/bin/python bench/jitter.py [--seconds 3] [--ppm 0 2 5 10]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
from load import cell  # bench/load.py: the small load's cell
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # the tests' harness

from simulator.emulator import Emulator
from simulator.scenario import Scenario
from tests.service_harness import SCENARIOS, offline_pipeline
from wmps_acq.demo.run import demo_config
from wmps_acq.engine.cycle_planes import planes_from_cycle
from wmps_acq.solvers import PoseSolution, solve_pose


def seed_target() -> dict[str, Any]:
    """The seed paper's scenario with its target held still at the first location."""
    data = tomllib.loads((SCENARIOS / "liu2013.toml").read_text(encoding="utf-8"))
    first = data["objects"][0]["motion"]["waypoints"][0]
    data["objects"][0]["motion"] = {
        "type": "static", "position_mm": first["position_mm"],
        "omega_phi_kappa_deg": first["omega_phi_kappa_deg"],
    }  # fmt: skip
    data["obstacles"] = []
    return data


def with_jitter(data: dict[str, Any], jitter: float, seconds: float) -> Scenario:
    out = dict(data, duration_s=seconds)
    out["transmitters"] = [dict(t, rate_jitter=jitter) for t in data["transmitters"]]
    return Scenario.from_dict(out)


def judge(sc: Scenario) -> dict[str, float]:
    """NEES and RMS error of the static poses of still objects, both weighings, and the
    tracked service's poses by source."""
    emulator = Emulator(sc)
    pipeline, cycles, _ = offline_pipeline(
        demo_config(sc, ("127.0.0.1", 1883), 5005), list(emulator.datagrams(sc.duration_s))
    )
    engine = pipeline.engine
    nees: dict[str, list[float]] = {"correlated": [], "independent": []}
    err: dict[str, list[float]] = {"correlated": [], "independent": []}
    for cycle in cycles:
        if cycle.kind != "object" or not cycle.complete:  # the run's last, partial cycles
            continue  # have a few planes, a pose ten times as uncertain: not comparable
        planes, _ = planes_from_cycle(
            cycle, engine.transmitters, engine.sigma_theta_rad, engine.period_jitter
        )
        receivers = engine.objects[cycle.object].receivers_obj_mm
        for model, rows in (("correlated", planes),
                            ("independent", dataclasses.replace(planes, jitter=None))):
            sol = solve_pose(rows, receivers, robust=True)
            if not isinstance(sol, PoseSolution):
                continue
            clock = emulator.truth.clock(cycle.reference_processor)
            R, T = emulator.truth.pose_at(cycle.object, clock.true_time(sol.t_s))
            w = Rotation.from_matrix(sol.R_obj2glob @ R.T).as_rotvec()
            x = np.concatenate([w, sol.T_obj2glob_mm - T])
            nees[model].append(float(x @ np.linalg.solve(sol.covariance, x)))
            err[model].append(float(np.linalg.norm(x[3:])))
    published = pipeline.solve(cycles).poses
    return {
        "poses": len(nees["correlated"]),
        **{f"nees_{m}": float(np.mean(v)) for m, v in nees.items()},
        **{f"rms_um_{m}": 1e3 * float(np.sqrt(np.mean(np.square(v)))) for m, v in err.items()},
        "track_poses": sum(p.source == "track" for p in published),
        "published": len(published),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=3.0)
    parser.add_argument("--ppm", type=float, nargs="+", default=[0.0, 2.0, 5.0, 10.0])
    args = parser.parse_args()
    scenes = {
        "seed target (2 transmitters, 6 receivers)": seed_target(),
        "small load (8 transmitters, 8 x 8 receivers)": cell(8, 8).model_dump(mode="json"),
    }
    head = (f"{'jitter ppm':>10} {'poses':>6} | {'NEES corr':>9} {'NEES indep':>10} | "
            f"{'RMS um corr':>11} {'RMS um indep':>12} | track poses of still bodies")
    for title, data in scenes.items():
        print(f"\n{title}, {args.seconds:g} s; NEES: 6 expected")
        print(head)
        for ppm in args.ppm:
            r = judge(with_jitter(data, ppm * 1e-6, args.seconds))
            print(f"{ppm:10g} {r['poses']:6.0f} | {r['nees_correlated']:9.2f} "
                  f"{r['nees_independent']:10.2f} | {r['rms_um_correlated']:11.1f} "
                  f"{r['rms_um_independent']:12.1f} | {r['track_poses']:.0f} of "
                  f"{r['published']:.0f}")


if __name__ == "__main__":
    main()
