"""The published uncertainty against the emulator's truth, end to end, statistically.

Each pose is checked one at a time elsewhere (within a few of its stated sigmas); here
the whole stream is: the service's decoding, assembly and pose engine (defaults:
tracking, robust mode, the shipped noise model) fed the emulator's datagrams of a
shipped scenario, every published pose's error against the truth at its instant
weighed by its own covariance. Honest covariances give NEES values distributed as
chi2(6): mean 6, and 0.1 % beyond its 99.9 % quantile. An understated covariance (a
noise term left out, confidence piled up by a track) moves the mean or the tail; an
overstated one (a refusal's inflation applied everywhere) the mean. Points carry 1-sigmas
only: each axis's error over its 1-sigma has an RMS of 1.

Measured on the full scenarios (cell-occlusion 30 s, moving-robot 40 s): NEES means
5.0-6.2 per object, at most 0.17 % beyond the quantile; the probes' z RMS 0.96-1.03.
The seed paper's scenario (liu2013: its locations each seen clear, then behind the
board) gave 5.5-7.0 per phase over its ten locations.
The bounds below leave room for the shorter runs and for successive track poses being
correlated (fewer independent draws than poses).
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np
import numpy.typing as npt
import pytest
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from simulator.emulator import Emulator
from simulator.scenario import Scenario
from tests.service_harness import SCENARIOS, offline_config, offline_pipeline
from wmps_acq.assembler import CycleFrame
from wmps_acq.payloads import PointPayload, PosePayload

PLAYED_S = 12.0
#: Beyond chi2(6)'s 99.9 % quantile: 0.1 % expected.
NEES_TAIL = float(chi2.ppf(0.999, 6))


def _played(
    name: str,
) -> tuple[Scenario, Emulator, list[CycleFrame], list[PosePayload], list[PointPayload]]:
    """``PLAYED_S`` of a shipped scenario through the service's pipeline (its true
    calibration, the default settings): the objects' cycles, the poses and the points."""
    scenario = Scenario.load(SCENARIOS / f"{name}.toml")
    emulator = Emulator(scenario)
    datagrams = list(emulator.datagrams(PLAYED_S))
    pipeline, cycles, _ = offline_pipeline(offline_config(scenario), datagrams)
    published = pipeline.solve(cycles)
    objects = [c for c in cycles if c.kind == "object"]
    return scenario, emulator, objects, published.poses, published.points


@pytest.mark.parametrize("name", ["liu2013", "cell-occlusion", "moving-robot"])
def test_published_covariances_are_honest_over_a_whole_stream(name: str) -> None:
    scenario, emulator, cycles, poses, points = _played(name)
    truth = emulator.truth
    reference = {c.object: c.reference_processor for c in cycles}
    processor_of = {o.name: o.receivers[0].processor for o in scenario.objects}
    nees: dict[str, list[float]] = defaultdict(list)
    for pose in poses:
        t = truth.true_time(reference[pose.object], pose.t, near_s=PLAYED_S / 2)
        R, T = truth.pose_at(pose.object, t)
        error = np.concatenate([
            Rotation.from_matrix(np.array(pose.rotation) @ np.asarray(R).T).as_rotvec(),
            np.array(pose.position_mm) - np.asarray(T),
        ])  # fmt: skip
        assert pose.covariance is not None
        nees[pose.object].append(float(error @ np.linalg.solve(pose.covariance, error)))
    z: dict[str, list[npt.NDArray[np.float64]]] = defaultdict(list)
    for point in points:
        t = truth.true_time(processor_of[point.name], point.t, near_s=PLAYED_S / 2)
        error = np.array(point.position_mm) - truth.receivers_glob_mm(point.name, t)[0]
        z[point.name].append(error / np.array(point.std_mm))
    closed: dict[str, int] = defaultdict(int)
    for c in cycles:
        closed[c.object] += 1
    assert nees.keys() == closed.keys()
    for obj, values in nees.items():
        e = np.array(values)
        assert len(e) >= 0.97 * closed[obj], (obj, len(e), closed[obj])
        assert 4.5 < e.mean() < 7.5, (obj, e.mean())
        assert np.mean(e > NEES_TAIL) < 0.01, (obj, np.mean(e > NEES_TAIL))
    for name_of_point, errors in z.items():
        zz = np.array(errors)
        assert len(zz) >= 100, name_of_point
        rms = np.sqrt((zz**2).mean(axis=0))
        assert np.all(np.abs(rms - 1.0) < 0.2), (name_of_point, rms)
        assert np.mean(np.abs(zz) > 3.29) < 0.01, name_of_point
    assert (name == "cell-occlusion") == bool(z)  # the cell's probes were checked
