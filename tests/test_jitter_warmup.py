"""The period jitter the planes weigh with while the assembler's measurement is young.

With ``[solver] period_jitter_ppm = "auto"`` each crossing's revolution noise comes
from the transmitter's jitter as `RevolutionTracker` measures it (``change_rms``).
A transmitter's first revolutions give only a few period changes: the value the
planes take must not understate the jitter then (it was 0 before the 30th change,
so the first second of poses of a jittering transmitter was overconfident: pose
NEES 79 at 10 ppm). Independent truths: the jitter the strobes are drawn with, and
the emulator's ground-truth pose of a still target.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from simulator.emulator import Emulator
from tests.service_harness import offline_poses
from tests.tracking_scenes import moves, scenario
from wmps_acq.assembler.periods import (
    JITTER_MIN_SAMPLES,
    UNMEASURED_CHANGE_RMS,
    RevolutionTracker,
)
from wmps_acq.demo.run import demo_config
from wmps_acq.geometry import FloatArray

#: Fine ticks (1 ns on 20 ms periods): their rounding (0.014 ppm) is no jitter here.
TICK_HZ = 1e9
PERIOD_TICKS = TICK_HZ / 50.0


def _revolutions(
    trackers: list[RevolutionTracker],
    jitter: float,
    n: int,
    rng: np.random.Generator,
    start: int = 0,
    period_ticks: float = PERIOD_TICKS,
) -> FloatArray:
    """``n`` revolutions of one white-jittering transmitter per tracker (its own draws),
    reported with their periods; ``change_rms`` of every tracker after each: (n, M)."""
    m = len(trackers)
    periods = np.rint(period_ticks * (1.0 + jitter * rng.standard_normal((n, m)))).astype(np.int64)
    out = np.empty((n, m))
    for j, trk in enumerate(trackers):
        t = max(trk.last_ticks, 0)
        for k in range(n):
            t += int(periods[k, j])
            reported = t - trk.last_ticks if trk.last_ticks >= 0 else 0
            trk.observe(start + k + 1, t, float(reported))
            out[k, j] = trk.change_rms
    return out


def test_the_jitter_weighed_with_is_never_understated_while_the_estimate_is_young() -> None:
    """300 transmitters jittering by 5 ppm, from their first strobe: at every revolution the
    variance of the period change the planes take is on average at least the true one
    (``2 sigma^2``; it is the posterior mean of the young estimate), and before a few
    changes it is the stated ceiling; in the steady state it is the measurement itself."""
    rng = np.random.default_rng(7)
    sigma = 5e-6
    true_var = 2.0 * sigma**2  # of P_k / P_(k-1) - 1, white jitter
    trackers = [RevolutionTracker() for _ in range(300)]
    rms = _revolutions(trackers, sigma, 3 * JITTER_MIN_SAMPLES, rng)
    samples = np.arange(rms.shape[0]) - 1  # period changes seen after each revolution
    ceiling = samples < 7
    assert np.all(rms[ceiling] == UNMEASURED_CHANGE_RMS)
    weighed = np.mean(rms[~ceiling] ** 2, axis=1) / true_var
    # 300 draws: the mean square of >= 7 changes is known to ~6 % (1 sigma) at 7 changes
    assert weighed.min() > 0.9, weighed
    assert weighed[: JITTER_MIN_SAMPLES - 7].mean() > 1.1  # young: above the true one
    # the steady state (the ~200-revolution exponential mean): what is measured, within 1 %
    steady = _revolutions(trackers[:3], sigma, 1500, rng, start=rms.shape[0])[-1]
    for trk, value in zip(trackers[:3], steady, strict=True):
        assert trk.jitter_ppm is not None
        measured = np.sqrt(2.0) * trk.jitter_ppm * 1e-6
        assert measured <= value <= 1.01 * measured
        assert abs(measured / (np.sqrt(2.0) * sigma) - 1.0) < 0.2


def test_a_restart_or_a_speed_change_keeps_the_measured_jitter() -> None:
    """The jitter is the transmitter's, relative to its period: a processor restart
    (`forget`) or a new spin rate does not send the planes back to the ceiling."""
    rng = np.random.default_rng(3)
    trk = RevolutionTracker()
    before = _revolutions([trk], 5e-6, 100, rng)[-1, 0]
    assert before < 2e-5
    trk.forget()
    after_restart = _revolutions([trk], 5e-6, 3, rng, start=100)[:, 0]
    assert np.all(after_restart < 2e-5)
    faster = _revolutions([trk], 5e-6, 20, rng, start=103, period_ticks=0.8 * PERIOD_TICKS)
    assert np.all(faster[:, 0] < 2e-5)


def test_the_first_second_of_poses_is_as_honest_as_the_rest() -> None:
    """The seed setup's still target, its transmitters jittering by 10 ppm, through the
    service's decoding, assembler and tracker with the jitter measured (``"auto"``): the
    poses of the first second, while the jitter has been seen over only a few dozen
    revolutions, have a NEES of ~6 (chi-square, 6 dof) too (it was 79, 81 % of them
    beyond chi-square's 99.9 % quantile), and the still body is still to the tracker."""
    sc = scenario(moves(0.0), 1.2, rate_jitter=1e-5)
    emulator = Emulator(sc)
    config = demo_config(sc, ("127.0.0.1", 1883), 5005)
    config = config.model_copy(
        update={"solver": config.solver.model_copy(update={"period_jitter_ppm": "auto"})}
    )
    poses, _ = offline_poses(config, list(emulator.datagrams(sc.duration_s)))
    clock = emulator.truth.clock(sc.processors[0].id)
    early = [p for p in poses if clock.true_time(p.t) < 1.0]
    nees = []
    for pose in early:
        R_true, T_true = emulator.truth.pose_at("target", clock.true_time(pose.t))
        w = Rotation.from_matrix(np.array(pose.rotation) @ R_true.T).as_rotvec()
        x = np.concatenate([w, np.array(pose.position_mm) - T_true])
        assert pose.covariance is not None
        nees.append(float(x @ np.linalg.solve(np.array(pose.covariance), x)))
    assert np.mean(nees) < 8.5  # ~25 poses of chi2(6): 6 +- 0.7 (1 sigma), correlated
    assert np.mean(np.array(nees) > chi2.ppf(0.999, 6)) <= 0.05
    # and so the body is still to the tracker from the start: every cycle gives its pose
    # (overconfident ones were taken for a move: 16 poses, 10 of them from the track)
    assert len(early) >= 25
    assert all(p.source == "cycle" for p in early)
