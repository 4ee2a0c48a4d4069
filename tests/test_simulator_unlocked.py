"""Clock-unlocked windows: HEARTBEAT bit 0 covers every sweep with untrusted timestamps.

WSP/1: bit 0 means "its timestamps cannot be trusted: sweeps from it are not
used until a heartbeat clears the bit". A revolution's sweeps go out when the
revolution ends, one period after its strobe, so the emulated processor must
not clear the bit while a revolution it timestamped inside the window is still
to be sent. The truth here is independent of how the emulator does it: the
same seed run without the window (each processor has its own noise stream), so
a SWEEP whose dt1, dt2 or flags differ from that run carries perturbed
timestamps.
"""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path
from typing import Any

import pytest

from simulator import Emulator, Scenario
from wmps_acq.protocol import Heartbeat, Hello, Sweep, decode_frame

SEED_SCENARIO = Path(__file__).resolve().parents[1] / "simulator" / "scenarios" / "liu2013.toml"
BASE: dict[str, Any] = tomllib.loads(SEED_SCENARIO.read_text())
#: Tolerance on emission times recovered from host times (latency subtracted).
EPS_S = 1e-9

SweepKey = tuple[int, int, int, int, int]  # processor, channel, transmitter, revolution, t_sync


def _scenario(processor: dict[str, Any]) -> Scenario:
    data = copy.deepcopy(BASE)
    data["processors"][0].update(processor)
    return Scenario.from_dict(data)


def _emitted(sc: Scenario, seconds: float) -> list[tuple[float, Heartbeat | Hello | Sweep]]:
    """(emission time, message) of every frame, in emission order (the network is clean)."""
    net = sc.network
    assert net.drop_probability == net.duplicate_probability == net.reorder_probability == 0.0
    out: list[tuple[float, Heartbeat | Hello | Sweep]] = []
    for d in Emulator(sc).datagrams(seconds):
        for frame in d.frames:
            msg = decode_frame(frame)
            assert isinstance(msg, Heartbeat | Hello | Sweep), msg
            out.append((d.host_time_s - net.latency_s, msg))
    return out


def _key(s: Sweep) -> SweepKey:
    return (s.processor_id, s.channel, s.transmitter_id, s.revolution, s.t_sync)


def _fields(s: Sweep) -> tuple[int, int, int]:
    return (s.dt1, s.dt2, s.flags)


# Every window starts at a heartbeat: one that starts between two heartbeats exposes
# the revolutions strobed before the next one whatever the emulator does, as the
# bit can only be reported in a heartbeat (spec: one a second).
CASES: dict[str, tuple[dict[str, Any], float]] = {
    # the window ends exactly at a heartbeat (as in the audit's probe, [1.5, 3.0))
    "ends-at-heartbeat": ({"clock_unlocked_s": [[2.0, 3.0]]}, 4.5),
    # ends 10 ms before a heartbeat; revolutions strobed in [2.967, 2.99) go out after it
    "ends-before-heartbeat": ({"clock_unlocked_s": [[2.0, 2.99]]}, 4.5),
    # a heartbeat every 10 ms: each one in the revolution after the window's end counts
    "dense-heartbeats": ({"clock_unlocked_s": [[1.5, 2.99]], "heartbeat_interval_s": 0.01}, 3.3),
    # touching and overlapping windows: one unlocked span, no gap at 2.0 or 2.4
    "touching-windows": (
        {
            "clock_unlocked_s": [[1.0, 2.0], [2.0, 2.5], [2.4, 2.995]],
            "heartbeat_interval_s": 0.01,
        },
        3.3,
    ),
    # a restart inside the window: the new clock is unlocked too, until the window ends
    "restart-inside": (
        {"clock_unlocked_s": [[1.5, 2.99]], "restarts_s": [2.2], "heartbeat_interval_s": 0.01},
        3.3,
    ),
    # a restart just after the window: revolutions straddling it are lost, so the new
    # start-up has nothing untrusted to send and its heartbeats are clear at once
    "restart-after": (
        {"clock_unlocked_s": [[1.5, 2.99]], "restarts_s": [2.995], "heartbeat_interval_s": 0.01},
        3.3,
    ),
}


@pytest.mark.parametrize("case", list(CASES))
def test_no_untrusted_sweep_after_a_clear_heartbeat(case: str) -> None:
    processor, seconds = CASES[case]
    unlocked_sc = _scenario(processor)
    locked_sc = _scenario({**processor, "clock_unlocked_s": []})
    windows = unlocked_sc.processors[0].clock_unlocked_s
    starts = [unlocked_sc.processors[0].boot_s, *unlocked_sc.processors[0].restarts_s]
    longest_period = max(1.0 / tx.rev_per_s for tx in unlocked_sc.transmitters)

    truth: dict[SweepKey, tuple[int, int, int]] = {}
    for _, msg in _emitted(locked_sc, seconds):
        if isinstance(msg, Sweep):
            assert _key(msg) not in truth
            truth[_key(msg)] = _fields(msg)

    emitted = _emitted(unlocked_sc, seconds)
    sweeps = [m for _, m in emitted if isinstance(m, Sweep)]
    assert sorted(_key(m) for m in sweeps) == sorted(truth)  # the same sweeps, maybe perturbed
    perturbed = {_key(m) for m in sweeps if _fields(m) != truth[_key(m)]}
    assert len(perturbed) > 100  # the window did perturb timestamps

    # (1) after a heartbeat with bit 0 clear, until the next heartbeat sets it again,
    # no SWEEP carries a perturbed timestamp
    trusted = True  # before the first heartbeat: no window has begun yet
    untrusted_after_clear = []
    for t, msg in emitted:
        if isinstance(msg, Heartbeat):
            trusted = not msg.clock_unlocked
        elif isinstance(msg, Sweep) and trusted and _key(msg) in perturbed:
            untrusted_after_clear.append((round(t, 4), msg.transmitter_id, msg.dt1, msg.dt2))
    assert untrusted_after_clear == []

    # heartbeat times exactly: every heartbeat_interval_s from the start-up
    interval = unlocked_sc.processors[0].heartbeat_interval_s

    def on_grid(t: float) -> float:
        up = max(s for s in starts if s <= t + EPS_S)
        return up + round((t - up) / interval) * interval

    beats = [(on_grid(t), m) for t, m in emitted if isinstance(m, Heartbeat)]
    assert beats
    # (2) bit 0 set in every heartbeat inside a window [t0, t1)
    inside = [(t, m) for t, m in beats if any(a <= t < b for a, b in windows)]
    assert inside
    assert [t for t, m in inside if not m.clock_unlocked] == []

    # (3) and not held longer than needed: clear once a window's last revolution
    # (strobe before t1, sent one period later) is out, or once a restart after the
    # window has discarded what was pending
    def may_hold(t: float) -> bool:
        up = max(s for s in starts if s <= t + EPS_S)
        return any(a <= t < b + 1.01 * longest_period and b > up for a, b in windows)

    assert [t for t, m in beats if m.clock_unlocked and not may_hold(t)] == []
    assert any(not m.clock_unlocked for t, m in beats if t > windows[-1][1])
