"""Still windows when one stream is not seen for a while: a receiver the bar's own body
hides from one transmitter at some poses (the calibration audit's four-transmitter cell
lost 3 of 40 dwells, a session of 11 positions 3 of them and with them the calibration:
the stream's last angle before its gap was compared with its first after it, and the
bar's move in between cut the whole gap, dwell included)."""

from __future__ import annotations

import pytest

import tests.test_calibration_session as generator
from tests.test_calibration_session import DWELLS, REV_S, streams
from wmps_acq.calibration.session import StillOptions, still_windows


def _assert_dwells(
    windows: list[tuple[float, float]], options: StillOptions, rev_s: float = REV_S
) -> None:
    """One window per dwell of DWELLS, inside it and trimmed by at most lag + guard + a
    revolution at either end (the truth: the generator's dwell times)."""
    assert len(windows) == len(DWELLS)
    for (lo, hi), (start, end) in zip(windows, DWELLS, strict=True):
        assert start <= lo < start + options.lag_s + options.guard_s + rev_s
        assert end - options.lag_s - options.guard_s - rev_s < hi <= end


def test_a_stream_hidden_over_a_dwell_and_its_moves_keeps_the_dwell() -> None:
    samples = streams()
    # receiver 1, plane 0 unseen from the move before the second dwell (2.0-3.0 s) to the
    # one after it: its angles before and after differ by both moves
    hidden = (samples.receiver == 1) & (samples.plane == 0)
    hidden &= (samples.time_s > 1.5) & (samples.time_s < 3.6)
    options = StillOptions()
    _assert_dwells(still_windows(samples.select(~hidden), options), options)


def test_a_move_no_stream_saw_still_separates_the_dwells() -> None:
    # every stream silent over the whole move between the first two dwells (a damaged
    # stretch of the recording): the bar moved unseen, the two dwells stay apart
    samples = streams()
    options = StillOptions()
    silent = (samples.time_s > 1.0 + options.guard_s) & (samples.time_s < 2.0 - REV_S)
    windows = still_windows(samples.select(~silent), options)
    _assert_dwells(windows, options)


def test_a_slow_transmitter_s_streams_still_show_the_moves(monkeypatch: pytest.MonkeyPatch) -> None:
    # 5 rev/s: a stream's sample a lag (0.1 s) later is the next revolution, 0.2 s on, its
    # normal step and no gap; taken for one (a fixed two lags), the move after the first
    # dwell went unseen and its window ran 0.18 s into it
    monkeypatch.setattr(generator, "REV_S", 0.2)
    options = StillOptions()
    _assert_dwells(still_windows(streams(), options), options, rev_s=0.2)
