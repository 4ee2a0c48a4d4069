"""The emulated processor clock keeps tick resolution at every offset a scenario accepts.

The clock's offset is invisible to the service except through absolute timestamps
(WSP/1 carries 64-bit ticks), so a scenario with a Unix-epoch-like offset (1.7e9 s at
100 MHz, 1.7e17 ticks) or one near the validator's limit of 2^62 ticks must give the
same delays, periods and tick steps as one at a small offset. A float64 sum of the
offset and the time quantised the readings to its ulp: 10 ns steps read 0 or 32 ticks
at 1.7e9 s, a 12.3 ms delay 1,230,016 ticks, and every step 0 at 2^62 ticks.
"""

from __future__ import annotations

import copy
import math
import tomllib
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from simulator import Emulator, Scenario
from simulator.processor import Clock
from simulator.scenario import MAX_OFFSET_TICKS, ProcessorSpec
from wmps_acq.protocol import Sweep, decode_frame

SEED_SCENARIO = Path(__file__).resolve().parents[1] / "simulator" / "scenarios" / "liu2013.toml"
TICK_HZ = 100_000_000
#: Small (the float sum is exact enough), a Unix-epoch timer, and just under the limit.
OFFSETS_S = [1234.5, 1.7e9, MAX_OFFSET_TICKS / TICK_HZ - 1e6]


def _exact_ticks(spec: ProcessorSpec, t: float) -> int:
    """floor(tick_hz ((1 + drift) t + offset)) in exact rational arithmetic, from the
    same float inputs the clock has (its offset in ticks is tick_hz * offset_s in float)."""
    offset = Fraction(spec.tick_hz * spec.clock_offset_s)
    return math.floor(Fraction(spec.ticks_per_s()) * Fraction(t) + offset)


@pytest.mark.parametrize("offset_s", OFFSETS_S)
def test_ticks_are_exact_to_one_tick_at_any_accepted_offset(offset_s: float) -> None:
    spec = ProcessorSpec(id=1, tick_hz=TICK_HZ, clock_offset_s=offset_s, clock_drift_ppm=-40.0)
    clock = Clock(spec)
    t = 10.0 + np.arange(200) * 1.37e-9  # 200 instants, about 0.137 ticks apart
    ticks = clock.ticks(t)
    exact = np.array([_exact_ticks(spec, float(v)) for v in t], dtype=np.int64)
    assert np.max(np.abs(ticks - exact)) <= 1
    # 12.3 ms (minus the 40 ppm of drift) is 1,229,950.8 ticks whatever the offset
    delay = int(clock.ticks(np.array([22.3123]))[0] - clock.ticks(np.array([22.3]))[0])
    assert abs(delay - 1_229_950.8) <= 1.0


def _sweeps(offset_s: float) -> list[Sweep]:
    data: dict[str, Any] = copy.deepcopy(tomllib.loads(SEED_SCENARIO.read_text()))
    data["obstacles"] = []
    for proc in data["processors"]:
        proc["clock_offset_s"] = offset_s
    emu = Emulator(Scenario.from_dict(data))
    frames = [f for d in emu.datagrams(1.0) for f in d.frames]
    return [m for m in map(decode_frame, frames) if isinstance(m, Sweep)]


def test_large_offsets_give_the_small_offsets_delays_and_periods() -> None:
    """The seed scenario's sweeps (same seed: same noise) at each offset: delays and
    periods agree to a tick, and t_sync differs by the offsets' difference to a tick."""
    runs = [_sweeps(off) for off in OFFSETS_S]
    base = runs[0]
    assert len(base) > 100
    for off, run in zip(OFFSETS_S[1:], runs[1:], strict=True):
        assert len(run) == len(base)
        shift = math.floor(TICK_HZ * off) - math.floor(TICK_HZ * OFFSETS_S[0])
        for a, b in zip(base, run, strict=True):
            assert (a.channel, a.transmitter_id, a.revolution) == (
                b.channel,
                b.transmitter_id,
                b.revolution,
            )
            assert abs((b.t_sync - a.t_sync) - shift) <= 1, off
            for field in ("dt1", "dt2", "period"):
                assert abs(getattr(b, field) - getattr(a, field)) <= 2, (off, field)
