"""A bar length off by a factor of ten: in centimetres (120 for a 1200 mm bar) it is
refused; a digit too many (12000) fits about as well as the right one (sigma0 1.1-1.4
in generated sessions: only the fans' 1-2 mm offset delta_d breaks the scale
invariance), so the report gives each transmitter's range, which the engineer knows."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tests.test_calibration_generator import BAR_MM, make_scene
from wmps_acq.calibration import calibrate, format_report
from wmps_acq.errors import CalibrationError


def test_a_bar_length_in_centimetres_is_refused() -> None:
    # the generated cell (transmitters ~4 m from the bar) came out at ~0.41 m: above the
    # 100 mm the check had, and written with sigma0 6 and most crossings rejected
    scene = make_scene(n_tx=3, n_positions=30, seed=3)
    problem = dataclasses.replace(scene.problem, bar_length_mm=BAR_MM / 10)
    with pytest.raises(CalibrationError, match="must be given in millimetres"):
        calibrate(problem)


def test_the_report_gives_each_transmitters_range_of_the_bar() -> None:
    scene = make_scene(n_tx=3, n_positions=30, seed=3)
    c = scene.problem.crossings
    true_range = [
        float(np.median(np.linalg.norm(scene.points_true[c.point[c.transmitter == k]]
                                       - scene.T_true[k], axis=1)))
        for k in range(3)
    ]  # fmt: skip
    right = calibrate(scene.problem).report
    tenfold = calibrate(dataclasses.replace(scene.problem, bar_length_mm=10 * BAR_MM)).report
    for k in range(3):
        assert right.transmitters[k].range_mm == pytest.approx(true_range[k], rel=1e-3)
        assert tenfold.transmitters[k].range_mm == pytest.approx(10 * true_range[k], rel=0.02)
    header, *rows = format_report(tenfold).splitlines()[1:5]
    assert "range[m]" in header
    assert float(rows[1].split()[3]) == pytest.approx(10 * true_range[1] / 1000, abs=0.01)
