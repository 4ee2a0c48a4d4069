"""The seed paper's experiment, end to end: emulate, decode, build planes, solve.

Shared by tests/test_simulator_seed_paper.py (the acceptance assertions) and
bench/seed_experiment.py (which prints the table of docs/scenarios.md). It
uses the measurement core (`wmps_acq.geometry`, `wmps_acq.solvers`) on the
emulator's wire output: only the generator had to be independent of them.

At each of the ten locations of simulator/scenarios/liu2013.toml the target
is first seen by both transmitters (reference: the conventional method),
then the board leaves each receiver to one transmitter (the three-point
method on receivers 1, 3, 5 with the last conventional pose as its prior, and
the six-point method on all six). A cycle is one revolution of transmitter 1
and the revolution of transmitter 2 whose strobe is nearest to it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from simulator import Emulator, Scenario
from wmps_acq.geometry import FloatArray, PlaneSet, Transmitter, TransmitterArray, scan_angle
from wmps_acq.protocol import Sweep
from wmps_acq.solvers import PoseSolution, solve_pose

SCENARIO = Path(__file__).resolve().parents[1] / "simulator" / "scenarios" / "liu2013.toml"
LOCATIONS = 10
#: Location k is held over [5k, 5k + 2) s, the board stands over [5k + 1, 5k + 2) s.
CLEAR_S, BOARD_S = (0.1, 1.0), (1.1, 2.0)
THREE_POINT_RECEIVERS = (0, 2, 4)  # the paper's receivers 1, 3, 5


@dataclass(frozen=True)
class Deviation:
    """How far one method's mean pose at one location is from a reference pose."""

    position_mm: float  # |T - T_ref| of the object origin
    angles_deg: FloatArray  # |d omega|, |d phi|, |d kappa| (service-contract angles)

    @property
    def max_angle_deg(self) -> float:
        return float(np.max(self.angles_deg))


@dataclass(frozen=True)
class LocationResult:
    location: int
    cycles: dict[str, int]  # solved cycles per method
    vs_conventional: dict[str, Deviation]  # three_point, six_point
    vs_truth: dict[str, Deviation]  # conventional, three_point, six_point
    cycle_rms_mm: dict[str, float]  # rms over single cycles of |T - T_conventional mean|


def _array(scenario: Scenario) -> TransmitterArray:
    return TransmitterArray(
        [
            Transmitter(
                id=t.id,
                n1=np.array(t.n1),
                n2=np.array(t.n2),
                delta_d_mm=t.delta_d_mm,
                R_tx2glob=np.array(t.rotation),
                T_tx2glob_mm=np.array(t.translation_mm),
                speed_rpm=t.rev_per_s * 60.0,
            )
            for t in scenario.transmitters
        ]
    )


def _deviation(R: FloatArray, T: FloatArray, R_ref: FloatArray, T_ref: FloatArray) -> Deviation:
    opk = Rotation.from_matrix(R).as_euler("xyz", degrees=True)
    opk_ref = Rotation.from_matrix(R_ref).as_euler("xyz", degrees=True)
    d = (opk - opk_ref + 180.0) % 360.0 - 180.0
    return Deviation(float(np.linalg.norm(T - T_ref)), np.abs(d))


def _mean_pose(solutions: list[PoseSolution]) -> tuple[FloatArray, FloatArray]:
    rotations = Rotation.from_matrix(np.array([s.R_obj2glob for s in solutions]))
    R: FloatArray = rotations.mean().as_matrix()
    T: FloatArray = np.mean([s.T_obj2glob_mm for s in solutions], axis=0)
    return R, T


class SeedExperiment:
    """Runs the emulation once and solves every cycle of every location."""

    def __init__(self, seed: int = 2013, angle_sigma_arcsec: float | None = None) -> None:
        scenario = Scenario.load(SCENARIO)
        if angle_sigma_arcsec is not None:
            data = scenario.model_dump()
            data["noise"]["angle_sigma_arcsec"] = angle_sigma_arcsec
            scenario = Scenario.from_dict(data)
        self.scenario = scenario
        self.sigma_rad = np.radians(scenario.noise.angle_sigma_arcsec / 3600.0)
        self.emulator = Emulator(scenario, seed=seed)
        self.array = _array(scenario)
        self.receivers_obj_mm = self.emulator.truth.receivers_obj_mm("target")
        self._decode()

    def _decode(self) -> None:
        """Every SWEEP as arrays, with the true time of its strobe (from the truth clock)."""
        sweeps = [
            Sweep(*Sweep.LAYOUT.unpack(frame[8:38]))
            for _, frames in self.emulator.events()
            for frame in frames
            if frame[3] == Sweep.TYPE
        ]
        clock = self.emulator.truth.clock(1)
        tick_hz = clock.tick_hz
        self.tx = np.array([s.transmitter_id for s in sweeps])
        self.receiver = np.array([s.channel - 1 for s in sweeps])
        self.t_strobe = np.array([clock.true_time(s.t_sync / tick_hz) for s in sweeps])
        self.rev_key = np.array([s.t_sync for s in sweeps])
        tx_index = self.array.indices_of(self.tx)
        omega = self.array.omega_nominal_rad_s[tx_index]
        self.theta = np.stack(
            [
                scan_angle(
                    np.array([s.dt1 for s in sweeps]), [s.period for s in sweeps], tick_hz, omega
                ),
                scan_angle(
                    np.array([s.dt2 for s in sweeps]), [s.period for s in sweeps], tick_hz, omega
                ),
            ],
            axis=1,
        )
        valid = np.array([[s.dt1_valid, s.dt2_valid] for s in sweeps])
        self.theta[~valid] = np.nan

    def _cycles(self, start: float, end: float) -> list[PlaneSet]:
        """One PlaneSet per transmitter-1 revolution lying wholly in [start, end)."""
        period = {t.id: 1.0 / t.rev_per_s for t in self.scenario.transmitters}
        inside = (self.t_strobe >= start) & (self.t_strobe + period[int(self.tx[0])] <= end)
        out = []
        t1 = np.unique(self.t_strobe[inside & (self.tx == 1)])
        t2 = np.unique(
            self.t_strobe[(self.t_strobe >= start - 0.05) & (self.t_strobe < end) & (self.tx == 2)]
        )
        for ts in t1:
            rows = np.flatnonzero((self.tx == 1) & (self.t_strobe == ts))
            if len(t2):
                nearest = t2[np.argmin(np.abs(t2 - ts))]
                rows = np.concatenate(
                    [rows, np.flatnonzero((self.tx == 2) & (self.t_strobe == nearest))]
                )
            out.append(self._planes(rows))
        return out

    def _planes(self, rows: np.ndarray) -> PlaneSet:
        sweep_row, plane = np.nonzero(np.isfinite(self.theta[rows]))
        sel = rows[sweep_row]
        k = self.array.indices_of(self.tx[sel])
        theta = self.theta[sel, plane]
        normals, offsets, tangents, pivots = self.array.planes(k, plane, theta)
        return PlaneSet(
            normals=normals,
            offsets=offsets,
            tangents=tangents,
            pivots=pivots,
            receiver=self.receiver[sel].astype(np.int64),
            transmitter=self.tx[sel].astype(np.int64),  # ids, as PlaneSet holds them
            plane=plane.astype(np.int64) + 1,  # planes 1 and 2
            time_s=self.t_strobe[sel] + theta / (2 * np.pi) / 30.0,
            sigma_theta_rad=np.full(len(sel), self.sigma_rad),
        )

    def _solve(
        self, cycles: list[PlaneSet], method: str, prior: PoseSolution | None = None
    ) -> list[PoseSolution]:
        out = []
        for planes in cycles:
            if method == "three_point":
                planes = planes.select(np.isin(planes.receiver, THREE_POINT_RECEIVERS))
            solution = solve_pose(planes, self.receivers_obj_mm, method=method, prior=prior)
            if isinstance(solution, PoseSolution):
                out.append(solution)
        return out

    def location(self, k: int) -> LocationResult:
        t0 = 5.0 * k
        clear = self._cycles(t0 + CLEAR_S[0], t0 + CLEAR_S[1])
        board = self._cycles(t0 + BOARD_S[0], t0 + BOARD_S[1])
        solved = {"conventional": self._solve(clear, "conventional")}
        prior = solved["conventional"][-1]
        solved["three_point"] = self._solve(board, "three_point", prior)
        solved["six_point"] = self._solve(board, "six_point")
        means = {m: _mean_pose(s) for m, s in solved.items() if s}
        R_true, T_true = self.emulator.truth.pose_at("target", t0 + 1.0)
        R_c, T_c = means["conventional"]
        rms = {
            m: float(np.sqrt(np.mean([np.sum((x.T_obj2glob_mm - T_c) ** 2) for x in s])))
            for m, s in solved.items()
            if s
        }
        return LocationResult(
            location=k + 1,
            cycles={m: len(s) for m, s in solved.items()},
            vs_conventional={
                m: _deviation(*means[m], R_c, T_c)
                for m in ("three_point", "six_point")
                if m in means
            },
            vs_truth={m: _deviation(*means[m], R_true, T_true) for m in means},
            cycle_rms_mm=rms,
        )

    def run(self) -> list[LocationResult]:
        return [self.location(k) for k in range(LOCATIONS)]


def markdown_table(results: list[LocationResult]) -> str:
    """The docs/scenarios.md table: deviations of the window means, per location."""
    lines = [
        "| location | three-point vs conv. (mm / deg) | six-point vs conv. (mm / deg) "
        "| conventional vs truth (mm / deg) |",
        "|---:|---:|---:|---:|",
    ]
    for r in results:
        three, six = r.vs_conventional["three_point"], r.vs_conventional["six_point"]
        conv = r.vs_truth["conventional"]
        lines.append(
            f"| {r.location} | {three.position_mm:.3f} / {three.max_angle_deg:.4f} "
            f"| {six.position_mm:.3f} / {six.max_angle_deg:.4f} "
            f"| {conv.position_mm:.3f} / {conv.max_angle_deg:.4f} |"
        )
    worst = {
        m: (
            max(r.vs_conventional[m].position_mm for r in results),
            max(r.vs_conventional[m].max_angle_deg for r in results),
        )
        for m in ("three_point", "six_point")
    }
    lines.append(
        f"| **max** | **{worst['three_point'][0]:.3f} / {worst['three_point'][1]:.4f}** "
        f"| **{worst['six_point'][0]:.3f} / {worst['six_point'][1]:.4f}** | |"
    )
    rms = {m: np.mean([r.cycle_rms_mm[m] for r in results]) for m in results[0].cycle_rms_mm}
    lines.append(
        f"\nSingle cycles, rms distance from the conventional mean (mm, mean over locations): "
        f"conventional {rms['conventional']:.3f}, three-point {rms['three_point']:.3f}, "
        f"six-point {rms['six_point']:.3f}."
    )
    return "\n".join(lines)


if __name__ == "__main__":
    import sys

    sigma = float(sys.argv[1]) if len(sys.argv) > 1 else None
    print(markdown_table(SeedExperiment(angle_sigma_arcsec=sigma).run()))
