"""Still-window detection and averaging of a scale-bar session, on synthetic angle streams
with known dwell times."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

from wmps_acq.calibration.session import (
    ARCSEC,
    AngleSamples,
    StillOptions,
    average,
    despike,
    drop_creeping,
    fit_noise,
    mean_sigma,
    measured_period_jitter,
    still_windows,
)

REV_S = 1.0 / 20.0  # 20 revolutions per second
DWELLS = [(0.0, 1.0), (2.0, 3.0), (4.5, 5.2)]


def streams(
    seed: int = 0, base: float = 1.0, creep_rad_s: float = 0.0, jitter: float = 0.0
) -> AngleSamples:
    """Two receivers x one transmitter x two planes; the angles hold still in DWELLS and
    move at 0.02 rad/s (~1 mm per revolution at 4 m) in between. ``jitter`` is the
    relative period jitter: revolution k scales every angle by 1 + d_k - d_(k-1)."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, 5.2, REV_S)
    d = rng.normal(size=t.size + 1) * jitter
    scale = 1.0 + d[1:] - d[:-1]
    still_time = sum(np.clip(t - start, 0.0, end - start) for start, end in DWELLS)
    angle = 0.02 * (t - still_time)  # rad, advancing only outside the dwells
    for start, end in DWELLS:
        inside = (t >= start) & (t < end)
        angle[inside] += creep_rad_s * (t[inside] - start)
    rows = []
    for receiver in range(2):
        for plane in range(2):
            theta = np.mod((base + 0.5 * plane + receiver + angle) * scale
                           + rng.normal(size=t.size) * 2 * ARCSEC, 2 * np.pi)
            rows.append((t + 0.003 * receiver, np.full(t.size, receiver), np.zeros(t.size),
                         np.full(t.size, plane), theta))
    cols = [np.concatenate(c) for c in zip(*rows, strict=True)]
    return AngleSamples(cols[0], cols[1].astype(np.int64), cols[2].astype(np.int64),
                        cols[3].astype(np.int64), cols[4])


def test_windows_are_the_dwells_trimmed() -> None:
    options = StillOptions()
    windows = still_windows(streams(), options)
    assert len(windows) == len(DWELLS)
    for (lo, hi), (start, end) in zip(windows, DWELLS, strict=True):
        assert start <= lo < start + options.lag_s + options.guard_s + REV_S
        assert end - options.lag_s - options.guard_s - REV_S < hi <= end


def test_angles_near_two_pi_average_across_the_wrap() -> None:
    samples = streams(base=2 * np.pi - 1e-5 - 1.0)  # receiver 1 plane 0 sits on the wrap
    windows = still_windows(samples, StillOptions())
    assert len(windows) == len(DWELLS)
    avg = average(samples, windows)
    wrapped = (avg.receiver == 1) & (avg.plane == 0) & (avg.window == 0)
    assert avg.theta[wrapped][0] == pytest.approx(2 * np.pi - 1e-5, abs=3 * ARCSEC)
    assert np.all(avg.scatter_rad < 4 * ARCSEC)


def test_averages_count_every_sample_and_pool_the_noise() -> None:
    samples = streams(seed=3)
    windows = still_windows(samples, StillOptions())
    avg = average(samples, windows)
    assert len(avg.theta) == 3 * 2 * 2  # windows x receivers x planes
    inside = sum(int(np.count_nonzero((samples.time_s >= lo) & (samples.time_s <= hi)))
                 for lo, hi in windows)
    assert avg.count.sum() == inside
    fitted = fit_noise(avg, StillOptions(sigma_single_rad=1.0))
    assert fitted.sigma_single_rad == pytest.approx(2 * ARCSEC, rel=0.2)
    assert fitted.period_jitter < 1e-6


def test_no_still_stream_leaves_the_noise_as_configured_without_warnings() -> None:
    """No still window at all (bar receivers not in the recording): numpy's median of an
    empty array warned on stderr ('Mean of empty slice') before the command's message."""
    samples = streams(seed=3)
    avg = average(samples, [])
    options = StillOptions(sigma_single_rad=1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert fit_noise(avg, options) == options


def test_period_jitter_is_fitted_and_averages_down_as_one_over_n() -> None:
    jitter = 5e-6  # 5 ppm: 2.9 arcsec of single-crossing noise at 2 rad, more than the floor
    samples = streams(seed=4, jitter=jitter)
    options = StillOptions()
    avg = average(samples, still_windows(samples, options))
    fitted = fit_noise(avg, options)
    assert fitted.period_jitter == pytest.approx(jitter, rel=0.3)
    assert fitted.sigma_single_rad == pytest.approx(2 * ARCSEC, rel=0.3)
    # The mean of a window errs by theta (d_n - d_0) / n, not theta * jitter / sqrt(n).
    n = np.array([16])
    expected = np.hypot(2 * ARCSEC / 4.0, np.sqrt(2.0) * jitter * 2.0 / 16)
    assert mean_sigma(np.array([2.0]), n, dataclasses.replace(
        fitted, sigma_single_rad=2 * ARCSEC, period_jitter=jitter))[0] == pytest.approx(expected)


def test_a_creeping_bar_is_not_still() -> None:
    # 2e-4 rad/s (0.8 mm/s at 4 m): 4 arcsec per 0.1 s lag passes the lag test, but
    # drifts by ~35 arcsec over a dwell and the dwells are dropped; still ones are kept.
    options = StillOptions()
    creeping = streams(creep_rad_s=2e-4)
    windows = still_windows(creeping, options)
    assert len(windows) == len(DWELLS)
    kept, dropped = drop_creeping(average(creeping, windows), options)
    assert dropped == len(DWELLS)
    assert len(kept.theta) == 0
    steady = streams()
    kept, dropped = drop_creeping(average(steady, still_windows(steady, options)), options)
    assert dropped == 0
    assert len(kept.theta) == 3 * 2 * 2
    assert np.all(np.abs(kept.drift_rad) < 5 * ARCSEC)


def test_isolated_reflections_are_removed_not_taken_for_motion() -> None:
    clean = streams(seed=6)
    options = StillOptions()
    # Every 7th sample strictly inside a dwell (neighbours still, and never two in a row).
    t = clean.time_s
    inside = np.zeros(len(t), dtype=bool)
    for start, end in DWELLS:
        inside |= (t > start + 2 * REV_S) & (t < end - 2 * REV_S)
    hit = np.flatnonzero(inside)[::7]
    theta = clean.theta.copy()
    theta[hit] += np.radians(0.5)  # a reflection: half a degree off
    kept, removed = despike(dataclasses.replace(clean, theta=theta), options)
    assert removed == hit.size
    np.testing.assert_array_equal(np.sort(kept.theta), np.sort(np.delete(theta, hit)))
    assert len(still_windows(kept, options)) == len(DWELLS)
    # Motion is no spike: the clean streams keep every sample.
    assert despike(clean, options)[1] == 0


def test_no_samples_no_windows() -> None:
    empty = AngleSamples(np.zeros(0), *(np.zeros(0, dtype=np.int64),) * 3, np.zeros(0))
    assert still_windows(empty, StillOptions()) == []
    assert len(average(empty, []).theta) == 0


def test_the_period_jitter_is_measured_from_the_reported_periods() -> None:
    """Sweep rows of two receivers and two transmitters (3 and 8 ppm) whose periods jitter
    revolution by revolution: the most jittery transmitter's 8 ppm comes back within
    10 %, a missed strobe's doubled period and unknown (0) periods changing nothing."""
    rng = np.random.default_rng(3)
    rows = []
    for tx, jitter in ((1, 3e-6), (2, 8e-6)):
        periods = 1e6 * (1.0 + jitter * rng.normal(size=2000))
        periods[100] *= 2.0  # a missed strobe
        periods[200:210] = 0.0  # period unknown
        for k, period in enumerate(periods):
            for channel in (1, 2):  # one revolution, both receivers: the same period
                rows.append((k / 20.0 + 0.001 * tx, 1, channel, tx, 1000, 2000, period, 3))
    measured = measured_period_jitter(np.array(rows, dtype=np.float64))
    assert abs(measured - 8e-6) < 0.8e-6


def test_jittered_streams_keep_their_dwells_with_the_jitter_known() -> None:
    """At 8 ppm (theta 1-3.5 rad) a fixed 15 arcsec takes the jitter for motion; thresholds
    raised by the known jitter find the dwells and remove no sample as a spike."""
    samples = streams(seed=4, base=2.5, jitter=8e-6)
    fixed = StillOptions()
    assert len(still_windows(samples, fixed)) != len(DWELLS)
    known = dataclasses.replace(fixed, period_jitter=8e-6)
    assert len(still_windows(samples, known)) == len(DWELLS)
    assert despike(samples, known)[1] == 0
