"""The emulated signal processor: message schedule, counters, clock, noise and faults."""

from __future__ import annotations

import binascii
import copy
import itertools
import struct
import tomllib
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from simulator import Emulator, Scenario
from wmps_acq.protocol import Heartbeat, Hello, Sweep

SEED_SCENARIO = Path(__file__).resolve().parents[1] / "simulator" / "scenarios" / "liu2013.toml"
BASE: dict[str, Any] = tomllib.loads(SEED_SCENARIO.read_text())


def _parse(frame: bytes) -> tuple[int, int, bytes]:
    """(type, seq, payload) of one frame, checking sync, version, length and CRC."""
    sync, version, msg_type, length, seq = struct.unpack_from("<2sBBHH", frame)
    assert sync == b"\xa5\x5a"
    assert version == 1
    assert len(frame) == 10 + length
    assert int.from_bytes(frame[-2:], "little") == binascii.crc_hqx(frame[2:-2], 0xFFFF)
    return msg_type, seq, frame[8:-2]


def _scenario(**changes: Any) -> Scenario:
    data = copy.deepcopy(BASE)
    data["obstacles"] = []
    for key, value in changes.items():
        section, _, field = key.partition("__")
        if field:  # section__field: set in the section, or in every entry of a list
            entries = data[section] if isinstance(data[section], list) else [data[section]]
            for entry in entries:
                entry[field] = value
        else:
            data[section] = value
    return Scenario.from_dict(data)


def _messages(emu: Emulator, seconds: float) -> list[tuple[float, int, int, Any]]:
    out = []
    for t, frames in emu.events(seconds):
        for frame in frames:
            msg_type, seq, payload = _parse(frame)
            classes: dict[int, type[Hello] | type[Sweep] | type[Heartbeat]] = {
                0x01: Hello,
                0x10: Sweep,
                0x20: Heartbeat,
            }
            cls = classes[msg_type]
            out.append((t, msg_type, seq, cls(*cls.LAYOUT.unpack(payload))))
    return out


def test_schedule_counters_periods_and_clock() -> None:
    sc = _scenario(
        processors=[
            {
                "id": 9,
                "tick_hz": 50_000_000,
                "clock_offset_s": 3.0,
                "clock_drift_ppm": 40.0,
                "boot_s": 0.3,
                "revolution_start": 2**32 - 3,
            }
        ],
        objects__receivers=[
            {"processor": 9, "channel": c, "position_mm": r["position_mm"]}
            for c, r in zip(range(10, 16), BASE["objects"][0]["receivers"], strict=True)
        ],
    )
    emu = Emulator(sc)
    msgs = _messages(emu, 21.0)
    seqs = [seq for _, _, seq, _ in msgs]
    assert seqs == list(range(len(msgs)))
    latency = sc.network.latency_s
    hellos = [t - latency for t, kind, _, _ in msgs if kind == 0x01]
    beats = [(t - latency, m) for t, kind, _, m in msgs if kind == 0x20]
    np.testing.assert_allclose(hellos, [0.3, 10.3, 20.3], atol=1e-9)
    np.testing.assert_allclose([t for t, _ in beats], 0.3 + np.arange(1, 21), atol=1e-9)
    assert msgs[0][3] == Hello(9, 0x0100, 50_000_000, 6, 0)  # channels: the 6 wired
    data = copy.deepcopy(BASE)
    data["processors"][0]["channels"] = 32
    hello = next(iter(Emulator(Scenario.from_dict(data)).events(0.1)))[1][0]
    assert Hello(*Hello.LAYOUT.unpack(_parse(hello)[2])).channels == 32
    for t, beat in beats:  # heartbeat ticks follow the processor clock
        assert abs(beat.ticks - 50e6 * ((1 + 40e-6) * t + 3.0)) <= 1
    sweeps = [m for _, kind, _, m in msgs if kind == 0x10]
    assert {s.channel for s in sweeps} == set(range(10, 16))
    for tx_id, rate in ((1, 30.0), (2, 35.0)):
        mine = [s for s in sweeps if s.transmitter_id == tx_id and s.channel == 10]
        revs = [s.revolution for s in mine]
        assert revs[:4] == [2**32 - 3, 2**32 - 2, 2**32 - 1, 0]  # counter wraps
        assert all((b - a) % 2**32 == 1 for a, b in itertools.pairwise(revs))
        assert mine[0].period == 0
        for prev, cur in itertools.pairwise(mine):
            assert cur.period == cur.t_sync - prev.t_sync
        # the processor counts its clock's ticks: (1 + drift) * tick_hz / rate per revolution
        periods = np.array([s.period for s in mine[1:]])
        assert abs(periods.mean() - 50e6 * (1 + 40e-6) / rate) < 3.0


def test_hello_and_heartbeat_cadence_holds_across_chunk_boundaries() -> None:
    """Every HELLO and HEARTBEAT of each start-up, once, also where one falls on a
    boundary of the emulator's chunks of simulated time (here 2.5, 3.0 and 3.5 s)."""
    boot, restart, end = 0.05, 2.3, 3.96
    sc = _scenario(
        processors=[
            {
                "id": 1,
                "boot_s": boot,
                "restarts_s": [restart],
                "hello_interval_s": 0.2,
                "heartbeat_interval_s": 0.1,
            }
        ]
    )
    msgs = _messages(Emulator(sc), end)
    latency = sc.network.latency_s
    for kind, interval, first in ((0x01, 0.2, 0), (0x20, 0.1, 1)):
        expected = [
            up + k * interval
            for up, down in ((boot, restart), (restart, end))
            for k in range(first, 100)
            if up + k * interval < down - 1e-6
        ]
        sent = [t - latency for t, msg_type, _, _ in msgs if msg_type == kind]
        assert len(sent) == len(expected)
        np.testing.assert_allclose(sent, expected, atol=1e-9)


def test_same_seed_same_bytes_other_seed_other_noise() -> None:
    sc = _scenario()
    a = [f for _, fs in Emulator(sc, seed=5).events(1.0) for f in fs]
    b = [f for _, fs in Emulator(sc, seed=5).events(1.0) for f in fs]
    c = [f for _, fs in Emulator(sc, seed=6).events(1.0) for f in fs]
    assert a == b
    assert a != c  # other noise and jitter (the number of frames may differ too)
    emu = Emulator(sc, seed=5)  # a second run of the same Emulator starts again
    first = [f for _, fs in emu.events(1.0) for f in fs]
    assert first == [f for _, fs in emu.events(1.0) for f in fs] == a


def test_angle_noise_has_the_stated_sigma() -> None:
    sc = _scenario(noise={"angle_sigma_arcsec": 5.0})
    emu = Emulator(sc, keep_sweep_truth=True)
    sweeps = [m for _, kind, _, m in _messages(emu, 6.0) if kind == 0x10 and m.period]
    truth = emu.truth.sweeps()
    assert truth is not None
    index = emu.truth.sweep_index(truth)
    errors = np.array(
        [
            2 * np.pi * s.dt1 / s.period
            - truth.theta[index[(s.processor_id, s.channel, s.transmitter_id, s.t_sync)], 0]
            for s in sweeps
        ]
    )
    sigma_arcsec = float(np.std(errors)) * 180 / np.pi * 3600
    # 5 arcsec plus a little from the 2 ppm period jitter and the tick quantisation
    assert 4.7 < sigma_arcsec < 5.6
    assert abs(float(np.mean(errors)) * 206265) < 0.5


def test_reflections_weak_flags_and_processor_drops() -> None:
    sc = _scenario(
        noise={
            "outlier_probability": 0.05,
            "outlier_min_deg": 0.5,
            "outlier_max_deg": 2.0,
            "weak_probability": 0.1,
        },
        processors__drop_probability=0.02,
    )
    emu = Emulator(sc, keep_sweep_truth=True)
    msgs = _messages(emu, 5.5)
    sweeps = [m for _, kind, _, m in msgs if kind == 0x10]
    truth = emu.truth.sweeps()
    assert truth is not None
    total = len(truth.rev)
    assert 0.035 < truth.outlier.mean() < 0.065
    weak = np.array([s.weak for s in sweeps])
    assert 0.07 < weak.mean() < 0.13
    assert np.mean([s.quality for s in sweeps if s.weak]) < np.mean(
        [s.quality for s in sweeps if not s.weak]
    )
    dropped = total - len(sweeps)
    assert dropped == emu.stats.sweeps_dropped_in_processor
    assert 0.01 * total < dropped < 0.03 * total
    beats = [m for _, kind, _, m in msgs if kind == 0x20]
    assert beats[-1].dropped <= dropped
    assert any(b.status & 0x02 for b in beats)


def test_network_loss_duplication_reordering() -> None:
    sc = _scenario(
        network={
            "drop_probability": 0.02,
            "duplicate_probability": 0.02,
            "reorder_probability": 0.02,
            "max_frames_per_datagram": 4,
        }
    )
    emu = Emulator(sc)
    datagrams = list(emu.datagrams(5.0))
    assert all(1 <= len(d.frames) <= 4 for d in datagrams)
    times = [d.host_time_s for d in datagrams]
    assert times == sorted(times)
    seqs = [_parse(f)[1] for d in datagrams for f in d.frames]
    counts = Counter(seqs)
    stats = emu.stats
    assert sum(c - 1 for c in counts.values()) == stats.frames_duplicated > 0
    assert stats.frames_sent - len(counts) == stats.frames_lost_network > 0
    late = sum(1 for a, b in itertools.pairwise(seqs) if b < a)
    assert 0 < late <= stats.frames_reordered + stats.frames_duplicated


def test_restart_and_clock_unlocked() -> None:
    sc = _scenario(
        processors=[
            {
                "id": 1,
                "clock_offset_s": 500.0,
                "restarts_s": [2.51],
                "clock_unlocked_s": [[1.0, 2.0]],
                "revolution_start": 100,
            }
        ],
        noise={},
        transmitters__rate_jitter=0.0,
    )
    emu = Emulator(sc, keep_sweep_truth=True)
    msgs = _messages(emu, 4.6)
    latency = sc.network.latency_s
    hellos = [(t - latency, seq) for t, kind, seq, _ in msgs if kind == 0x01]
    np.testing.assert_allclose([t for t, _ in hellos], [0.0, 2.51], atol=1e-9)
    assert [seq for _, seq in hellos] == [0, 0]
    beats = [(t - latency, m) for t, kind, _, m in msgs if kind == 0x20]
    np.testing.assert_allclose([t for t, _ in beats], [1.0, 2.0, 3.51, 4.51], atol=1e-9)
    # the window ends at 2.0 s, but revolutions strobed just before it are sent up to
    # one period later: the heartbeat at 2.0 s still reports the clock unlocked
    assert [bool(m.clock_unlocked) for _, m in beats] == [True, True, False, False]
    assert abs(beats[2][1].ticks - 1e8 * 1.0) <= 1  # the new clock counts from the restart
    after = [(t, seq, m) for t, kind, seq, m in msgs if t - latency > 2.51 - 1e-9]
    assert isinstance(after[0][2], Hello)
    assert [seq for _, seq, _ in after] == list(range(len(after)))  # numbering starts again
    first = [m for _, _, m in after if isinstance(m, Sweep) and m.channel == 1]
    for tx_id in (1, 2):
        mine = [m for m in first if m.transmitter_id == tx_id]
        assert mine[0].period == 0
        assert mine[0].revolution == 100
        assert mine[1].revolution == 101
    truth = emu.truth.sweeps()
    assert truth is not None
    # no sweep of a revolution that straddles the restart (it is lost with the reboot)
    strobes = np.unique(truth.t_strobe[truth.transmitter == 1])
    straddling = strobes[(strobes < 2.51) & (strobes + 1 / 30 > 2.51)]
    assert len(straddling) == 1
    lost_sync = int(emu.truth.clock(1, 0.0).ticks(straddling)[0])
    assert not [m for _, kind, _, m in msgs if kind == 0x10 and m.t_sync == lost_sync]
    clock_after = emu.truth.clock(1, 3.0)
    assert clock_after is not emu.truth.clock(1, 0.0)
    assert emu.truth.true_time(1, clock_after.seconds(3.0)) == pytest.approx(3.0, abs=1e-8)
    # 501.5 s: the first clock at t = 1.5 s, and the new one (from 0 at 2.51 s) at t = 504.01 s
    with pytest.raises(ValueError, match="give near_s"):
        emu.truth.true_time(1, emu.truth.clock(1).seconds(1.5))
    t = emu.truth.true_time(1, emu.truth.clock(1).seconds(1.5), near_s=2.0)
    assert t == pytest.approx(1.5, abs=1e-8)
    with pytest.raises(ValueError, match="never read"):
        emu.truth.true_time(1, -1.0)  # no clock ever reads a negative time
    sweeps = [(t, m) for t, kind, _, m in msgs if kind == 0x10 and m.period and m.dt1_valid]
    index = emu.truth.sweep_index(truth)
    errors: dict[str, list[float]] = {"locked": [], "unlocked": []}
    for _, s in sweeps:
        m = index[(s.processor_id, s.channel, s.transmitter_id, s.t_sync)]
        key = "unlocked" if 1.0 <= truth.t_strobe[m] < 2.0 else "locked"
        errors[key].append(2 * np.pi * s.dt1 / s.period - truth.theta[m, 0])
    assert np.std(errors["locked"]) < 3e-6  # tick quantisation only
    assert np.std(errors["unlocked"]) > 1e-4  # 2 us of timestamp noise at ~200 rad/s
