"""The host-clock fit (`host_clock.HostClockFit`) against a synthetic processor clock.

The processor's timer runs ``ticks = floor(tick_hz ((1 + drift) t + offset))`` for true
time t; the host's monotonic clock reads ``t + host_offset``; each heartbeat arrives
after a random positive delay (exponential, mean 2 ms, and now and then a 50 ms
spike). The truth to compare with is the host time of the true instant a processor
time describes, computed from the clock's own definition.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from wmps_acq.assembler.host_clock import MIN_DRIFT_SPAN_S, MIN_SAMPLES, WINDOW, HostClockFit
from wmps_acq.service.payload_builder import t_unix

TICK_HZ = 100e6
DRIFT = 30e-6
OFFSET_S = 12_345.678  # the processor has been up for hours
HOST_OFFSET_S = 987.654


def _ticks(t: float, offset_s: float = OFFSET_S) -> int:
    return int(np.floor(TICK_HZ * ((1.0 + DRIFT) * t + offset_s)))


def _true_host_s(processor_s: float, offset_s: float = OFFSET_S) -> float:
    """Host time at which the processor's clock read ``processor_s``."""
    return (processor_s - offset_s) / (1.0 + DRIFT) + HOST_OFFSET_S


def _delays(rng: np.random.Generator, n: int) -> np.ndarray:
    delays = rng.exponential(2e-3, n)
    delays[rng.random(n) < 0.05] += 0.05
    return delays


def _feed(fit: HostClockFit, times: np.ndarray, rng: np.random.Generator, **clock: float) -> None:
    for t, delay in zip(times, _delays(rng, len(times)), strict=True):
        fit.observe(_ticks(float(t), **clock), TICK_HZ, t + HOST_OFFSET_S + delay, False)


def _max_error_s(fit: HostClockFit, t0: float, t1: float, offset_s: float = OFFSET_S) -> float:
    """Largest |mapping - truth| over processor times of true instants in [t0, t1]."""
    assert fit.mapping is not None
    a, b = fit.mapping
    processor_s = [_ticks(t, offset_s) / TICK_HZ for t in np.linspace(t0, t1, 200)]
    return max(abs(a + b * p - _true_host_s(p, offset_s)) for p in processor_s)


@pytest.mark.parametrize("seed", range(5))
def test_mapping_is_within_0_2_ms_over_the_window_despite_delays_and_spikes(seed: int) -> None:
    rng = np.random.default_rng(seed)
    fit = HostClockFit(1)
    times = 100.0 + np.arange(WINDOW + 50.0)  # heartbeats 1 s apart: the window is full
    _feed(fit, times, rng)
    # over the window and the second after it (the cycles until the next heartbeat)
    assert _max_error_s(fit, times[-WINDOW], times[-1] + 1.0) < 0.2e-3
    state = fit.state()
    assert state.samples == WINDOW
    assert state.span_s == pytest.approx((WINDOW - 1) * (1 + DRIFT), abs=1e-6)
    assert state.drift_ppm == pytest.approx(-30.0, abs=3.0)  # host s per processor s: 1/(1+d)
    assert 0.0 < state.delay_spread_s < 0.01  # the median delay is ~1.4 ms (+ spikes' share)


def test_a_least_squares_line_would_carry_the_mean_delay() -> None:
    """The lower envelope is what makes the mapping accurate: the same pairs fitted by
    least squares are off by about the mean delay (2 ms + the spikes' 2.5 ms)."""
    rng = np.random.default_rng(0)
    times = np.arange(float(WINDOW))
    ticks = [_ticks(t) for t in times]
    host = times + HOST_OFFSET_S + _delays(rng, len(times))
    fit = HostClockFit(1)
    for n, h in zip(ticks, host, strict=True):
        fit.observe(n, TICK_HZ, h, False)
    p = np.array(ticks) / TICK_HZ
    _, a = np.polyfit(p - p[0], host, 1)
    assert abs(a - _true_host_s(p[0])) > 2e-3
    assert _max_error_s(fit, 0.0, times[-1]) < 0.2e-3


def test_before_the_drift_span_the_mapping_is_offset_only_from_the_fastest_heartbeat() -> None:
    fit = HostClockFit(1)
    host = [HOST_OFFSET_S + t + d for t, d in [(0.0, 3e-3), (1.0, 1e-3), (2.0, 5e-3)]]
    for t, h in zip([0.0, 1.0, 2.0], host, strict=True):
        fit.observe(_ticks(t), TICK_HZ, h, False)
        assert fit.mapping is None  # fewer than MIN_SAMPLES
    fit.observe(_ticks(3.0), TICK_HZ, HOST_OFFSET_S + 3.0 + 2e-3, False)
    assert MIN_SAMPLES == 4
    assert fit.mapping is not None
    a, b = fit.mapping
    assert b == 1.0
    # host - processor of the 1 ms pair (its own processor seconds)
    p1 = _ticks(1.0) / TICK_HZ
    assert a == pytest.approx(host[1] - p1, abs=1e-9)
    assert fit.state().drift_ppm == 0.0
    assert fit.state().span_s < MIN_DRIFT_SPAN_S


def test_a_restart_starts_the_fit_over_on_the_new_clock() -> None:
    rng = np.random.default_rng(1)
    fit = HostClockFit(1)
    _feed(fit, np.arange(50.0), rng)
    assert fit.state().usable
    # the processor restarts at t = 60: its timer counts from 0 again
    restart_offset = -60.0 * (1.0 + DRIFT)
    after = 60.0 + np.arange(float(WINDOW))
    _feed(fit, after[:1], rng, offset_s=restart_offset)
    assert not fit.state().usable
    assert fit.state().samples == 1
    assert fit.state().resets == 1
    _feed(fit, after[1:], rng, offset_s=restart_offset)
    assert _max_error_s(fit, after[0], after[-1], restart_offset) < 0.2e-3


def test_an_unlocked_heartbeat_resets_the_fit_and_is_not_used() -> None:
    rng = np.random.default_rng(2)
    fit = HostClockFit(1)
    _feed(fit, np.arange(20.0), rng)
    assert fit.state().usable
    fit.observe(_ticks(20.0), TICK_HZ, HOST_OFFSET_S + 20.0, True)
    assert not fit.state().usable
    state = fit.state()
    assert (state.samples, state.resets, state.usable) == (0, 1, False)
    # locked again, with the clock stepped by 3 ms: the fit follows the new clock only
    relocked = 21.0 + np.arange(float(WINDOW))
    _feed(fit, relocked, rng, offset_s=OFFSET_S + 3e-3)
    assert _max_error_s(fit, relocked[0], relocked[-1], OFFSET_S + 3e-3) < 0.2e-3


def test_a_tick_hz_change_resets_the_fit() -> None:
    fit = HostClockFit(1)
    for t in range(5):
        fit.observe(_ticks(t), TICK_HZ, HOST_OFFSET_S + t, False)
    assert fit.state().usable
    fit.observe(_ticks(5.0) // 2, TICK_HZ / 2, HOST_OFFSET_S + 5.0, False)
    assert not fit.state().usable
    assert fit.state().resets == 1
    assert fit.state().samples == 1


def test_a_duplicated_heartbeat_is_ignored_and_memory_is_bounded() -> None:
    fit = HostClockFit(1)
    for t in range(3 * WINDOW):
        fit.observe(_ticks(t), TICK_HZ, HOST_OFFSET_S + t + 1e-3, False)
        fit.observe(_ticks(t), TICK_HZ, HOST_OFFSET_S + t + 2e-3, False)  # the same again
    state = fit.state()
    assert state.samples == WINDOW
    assert state.resets == 0
    assert state.delay_spread_s == pytest.approx(0.0, abs=1e-9)  # the copies were not kept


def test_t_unix_is_the_wall_time_of_the_mapped_monotonic_instant() -> None:
    """A processor time mapped to the monotonic clock's now is the wall clock's now."""
    t = 5000.0
    b = 1.0 + 30e-6
    before = time.time()
    stamp = t_unix(t, (time.monotonic() - b * t, b))
    after = time.time()
    assert stamp is not None
    assert before - 1e-3 < stamp < after + 1e-3
    assert t_unix(t, None) is None
