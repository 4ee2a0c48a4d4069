"""A CRC-valid SWEEP with a wild t_sync or period changes no good pose, restarts nothing.

WSP/1's CRC catches what the link corrupts, not what a processor gets wrong: a
strobe timestamp far ahead of or behind the processor's newest (a firmware
glitch, a counter read mid-update) must cost the sweep that carries it and
nothing else. Before, the one sweep made the processor look restarted (its ticks
"jumped back" at the next good strobe): its timing, clock fits and cycle grid
started over and 2-5 good poses were lost. Truth here is the same emulated run
without the wild sweep: the poses must be identical. A wild period (2**32 - 1
ticks) moved the measured period to 0.26 s (of 0.033 s) and put a plane at a
wrong angle into its cycle: 29 poses came from the track instead, 0.13 mm off.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import pytest

from simulator.emulator import Datagram, Emulator
from simulator.scenario import Scenario
from tests.service_harness import SCENARIOS, offline_pipeline
from wmps_acq.assembler.periods import DOUBTED, NEW, OLD, RESTARTED, RevolutionTracker
from wmps_acq.demo.run import demo_config
from wmps_acq.protocol import Sweep, decode_frame, encode_message

TICK_HZ = 100_000_000
PERIOD = TICK_HZ // 50  # 50 rev/s

#: The wild sweep, made from a copy of a good one, and the counter that drops it: a strobe
#: far ahead falls outside every cycle window, one far back is doubted (a restart or not),
#: a period unlike the measured one is implausible.
WILD: dict[str, tuple[Callable[[Sweep], Sweep], str]] = {
    "far ahead": (
        lambda s: replace(s, revolution=s.revolution + 1000, t_sync=s.t_sync + (1 << 50)),
        "out_of_window",
    ),
    "at the end of the range": (
        lambda s: replace(s, revolution=s.revolution + 1000, t_sync=(1 << 64) - 1),
        "out_of_window",
    ),
    "zero": (lambda s: replace(s, revolution=s.revolution + 1000, t_sync=0), "doubted_strobes"),
    "a second back": (
        lambda s: replace(s, revolution=s.revolution + 1, t_sync=s.t_sync - TICK_HZ),
        "doubted_strobes",
    ),
    "a second ahead": (
        lambda s: replace(s, revolution=s.revolution + 1, t_sync=s.t_sync + TICK_HZ),
        "out_of_window",
    ),
    "its period the largest": (lambda s: replace(s, period=0xFFFF_FFFF), "implausible_periods"),
    "its period the largest, the next revolution": (
        lambda s: replace(s, period=0xFFFF_FFFF, revolution=s.revolution + 1, t_sync=s.t_sync + 1),
        "implausible_periods",
    ),
    "its period doubled (a missed strobe)": (
        lambda s: replace(s, period=2 * s.period), "implausible_periods"
    ),
}
_DROPPED_BY = ("doubted_strobes", "out_of_window", "implausible_periods")


def _with_wild_sweep(
    datagrams: list[Datagram], wild_of: Callable[[Sweep], Sweep]
) -> list[Datagram]:
    """``datagrams`` with one forged SWEEP appended to the first datagram after 1.5 s that
    starts with a sweep: ``wild_of`` that sweep."""
    i = next(
        i for i, d in enumerate(datagrams)
        if d.host_time_s > 1.5 and isinstance(decode_frame(d.frames[0]), Sweep)
    )  # fmt: skip
    d = datagrams[i]
    sweep = decode_frame(d.frames[0])
    assert isinstance(sweep, Sweep)
    seq = int.from_bytes(d.frames[-1][6:8], "little")  # its own seq again: no gap to count
    wild = wild_of(sweep)
    forged = Datagram(d.host_time_s, d.processor_id, [*d.frames, encode_message(wild, seq)])
    return [*datagrams[:i], forged, *datagrams[i + 1 :]]


@pytest.mark.parametrize("case", list(WILD))
def test_one_wild_strobe_costs_its_sweep_and_nothing_else(case: str) -> None:
    scenario = Scenario.load(SCENARIOS / "liu2013.toml")
    config = demo_config(scenario, ("127.0.0.1", 1883), 5005)
    datagrams = list(Emulator(scenario).datagrams(3.0))
    clean_pipeline, clean_cycles, _ = offline_pipeline(config, datagrams)
    wild_of, dropped_by = WILD[case]
    pipeline, cycles, _ = offline_pipeline(config, _with_wild_sweep(datagrams, wild_of))
    clean = clean_pipeline.solve(clean_cycles).poses
    dirty = pipeline.solve(cycles).poses
    assert len(clean) > 80
    assert [p.model_dump() for p in dirty] == [p.model_dump() for p in clean]
    stats = pipeline.assembler.stats
    assert (stats.processor_restarts, stats.grid_resets) == (0, 0)
    assert stats.sweeps_in == clean_pipeline.assembler.stats.sweeps_in + 1
    # the wild sweep, counted where it was dropped (and nowhere else)
    counted = {c: getattr(stats, c) for c in _DROPPED_BY}
    assert counted == {c: int(c == dropped_by) for c in _DROPPED_BY}
    # the measured periods as without it (a plausible period field counts once more)
    assert stats.tx_period_s == pytest.approx(clean_pipeline.assembler.stats.tx_period_s, rel=1e-6)


def _revolution_rewritten(
    datagrams: list[Datagram], rewrite: Callable[[Sweep], Sweep | None]
) -> list[Datagram]:
    """``datagrams`` with every SWEEP of one revolution (of the first sweep after 1.5 s:
    its transmitter, its revolution number, all channels) rewritten, or left out (None)."""
    first = next(
        m for d in datagrams if d.host_time_s > 1.5
        for m in map(decode_frame, d.frames) if isinstance(m, Sweep)
    )  # fmt: skip
    out = []
    for d in datagrams:
        frames = []
        for frame in d.frames:
            m = decode_frame(frame)
            if isinstance(m, Sweep) and (m.transmitter_id, m.revolution) == (
                first.transmitter_id, first.revolution
            ):  # fmt: skip
                wild = rewrite(m)
                if wild is None:
                    continue
                frame = encode_message(wild, int.from_bytes(frame[6:8], "little"))
            frames.append(frame)
        out.append(Datagram(d.host_time_s, d.processor_id, frames))
    return out


@pytest.mark.parametrize(
    "wild",
    [
        pytest.param(lambda s: replace(s, t_sync=s.t_sync + TICK_HZ), id="a second ahead"),
        pytest.param(lambda s: replace(s, t_sync=s.t_sync - TICK_HZ), id="a second back"),
        pytest.param(lambda s: replace(s, period=0xFFFF_FFFF), id="its period the largest"),
    ],
)
def test_a_wild_revolution_costs_what_losing_it_costs(wild: Callable[[Sweep], Sweep]) -> None:
    """A processor that stamps one strobe wrong gets it wrong in every channel's sweep:
    the poses are those of the run in which that revolution never arrived."""
    scenario = Scenario.load(SCENARIOS / "liu2013.toml")
    config = demo_config(scenario, ("127.0.0.1", 1883), 5005)
    datagrams = list(Emulator(scenario).datagrams(3.0))
    lost = _revolution_rewritten(datagrams, lambda s: None)
    pipeline, cycles, _ = offline_pipeline(config, _revolution_rewritten(datagrams, wild))
    truth_pipeline, truth_cycles, _ = offline_pipeline(config, lost)
    dirty = pipeline.solve(cycles).poses
    truth = truth_pipeline.solve(truth_cycles).poses
    assert len(truth) > 80
    assert [p.model_dump() for p in dirty] == [p.model_dump() for p in truth]
    assert pipeline.assembler.stats.processor_restarts == 0


def test_a_lone_strobe_far_back_is_doubted_then_forgotten() -> None:
    trk = RevolutionTracker()
    for k in range(1, 20):
        assert trk.observe(k, k * PERIOD, PERIOD) == NEW
    assert trk.observe(20, 3 * PERIOD, PERIOD) == DOUBTED
    assert trk.observe(20, 20 * PERIOD, PERIOD) == NEW  # the good one goes on
    assert trk.observe(21, 21 * PERIOD, PERIOD) == NEW
    assert trk.last_ticks == 21 * PERIOD


def test_the_newest_strobe_under_another_revolution_number_is_old() -> None:
    """A sweep of the newest strobe whose revolution counter was misread (one ahead) is
    no new revolution: at the same ticks, it is the newest's (OLD), and the real next
    revolution is still new when it comes."""
    trk = RevolutionTracker()
    for k in range(1, 20):
        trk.observe(k, k * PERIOD, PERIOD)
    assert trk.observe(20, 19 * PERIOD, PERIOD) == OLD
    assert (trk.last_revolution, trk.last_ticks) == (19, 19 * PERIOD)
    assert trk.observe(20, 20 * PERIOD, PERIOD) == NEW


def test_a_lone_strobe_far_ahead_is_given_up_for_the_one_before_it() -> None:
    trk = RevolutionTracker()
    for k in range(1, 20):
        trk.observe(k, k * PERIOD, 0)  # the period measured from the strobes
    assert trk.observe(1019, 1 << 50, 0) == NEW  # cannot be told yet
    assert trk.observe(20, 20 * PERIOD, 0) == NEW  # goes on from revolution 19
    assert (trk.last_revolution, trk.last_ticks, trk.period_ticks) == (20, 20 * PERIOD, PERIOD)
    assert trk.observe(20, 20 * PERIOD, 0) == OLD


def test_ticks_that_jump_back_and_go_on_are_a_restart() -> None:
    trk = RevolutionTracker()
    for k in range(1, 20):
        trk.observe(k, 10 * TICK_HZ + k * PERIOD, PERIOD)
    assert trk.observe(1, PERIOD, PERIOD) == DOUBTED  # restarted near 0: not yet known
    assert trk.observe(1, PERIOD, PERIOD) == DOUBTED  # another channel, same strobe
    assert trk.observe(2, 2 * PERIOD, PERIOD) == RESTARTED
    assert trk.observe(3, 3 * PERIOD, PERIOD) == NEW
    assert trk.last_ticks == 3 * PERIOD


def test_a_period_no_transmitter_spins_at_moves_nothing_until_it_persists() -> None:
    trk = RevolutionTracker()
    for k in range(1, 20):
        trk.observe(k, k * PERIOD, PERIOD)
    assert not trk.plausible(2 * PERIOD)  # a missed strobe's
    trk.observe(20, 20 * PERIOD, 2 * PERIOD)
    assert trk.period_ticks == PERIOD  # not moved
    assert trk.plausible(PERIOD * 1.005)
    slower = round(PERIOD * 1.1)  # the transmitter's new speed: three in a row
    for k in range(21, 24):
        trk.observe(k, 20 * PERIOD + (k - 20) * slower, slower)
    assert trk.period_ticks == slower
    assert trk.plausible(slower)


def test_a_strobe_far_ahead_during_the_warm_up_is_given_up_with_it() -> None:
    """The wild strobe in the object's first sweeps, before any reference is chosen: it
    is taken as the newest, so no transmitter seems recent and the warm-up could never
    end. After `resync_after` sweeps spanning ten warm-ups it starts over without it
    (`grid_resets`), and the run loses only those cycles (5 of 86 here); without that
    give-up it would have published nothing."""
    scenario = Scenario.load(SCENARIOS / "liu2013.toml")
    config = demo_config(scenario, ("127.0.0.1", 1883), 5005)
    datagrams = list(Emulator(scenario).datagrams(3.0))
    clean_pipeline, clean_cycles, _ = offline_pipeline(config, datagrams)
    i = next(i for i, d in enumerate(datagrams) if isinstance(decode_frame(d.frames[0]), Sweep))
    d = datagrams[i]
    sweep = decode_frame(d.frames[0])
    assert isinstance(sweep, Sweep)
    wild = replace(sweep, revolution=sweep.revolution + 1000, t_sync=sweep.t_sync + (1 << 40))
    seq = int.from_bytes(d.frames[-1][6:8], "little")
    forged = Datagram(d.host_time_s, d.processor_id, [*d.frames, encode_message(wild, seq)])
    pipeline, cycles, _ = offline_pipeline(config, [*datagrams[:i], forged, *datagrams[i + 1 :]])
    assert len(clean_cycles) > 80
    assert len(clean_cycles) - 10 <= len(cycles) < len(clean_cycles)
    assert pipeline.assembler.stats.grid_resets == 1
    # after the warm-up's restart the poses are the clean run's (numbered on from it)
    clean = {p.t: p.position_mm for p in clean_pipeline.solve(clean_cycles).poses}
    later = pipeline.solve(cycles).poses[-40:]
    assert [p.position_mm for p in later] == [
        pytest.approx(clean[p.t], abs=1e-6) for p in later  # the track's own rounding
    ]
