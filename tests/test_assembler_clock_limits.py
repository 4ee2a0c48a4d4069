"""The latency difference a clock lock can resolve, and the locks the host clock decided,
as health reports them per processor pair.

Where the shared transmitters' strobe pattern repeats in under 0.2 s (40 and 50 rev/s:
every 0.1 s) candidates one repeat period apart fit every residue alike, only the host
clock tells them apart, and the lock is right only for a latency difference under half
that period. A lock that far off fits every residue, so health has to say which limit
applies (`latency_limit_s`) and how many locks were such guesses (`host_decided`). The
truth is the generator's: its rates give the repeat period, its latencies the difference.
"""

from __future__ import annotations

import json

import pytest

from tests.test_assembler_clock_outages import ProcClock, Strobes, _feed
from tests.test_assembler_clock_sync import OBJECT, two_processor_schedule
from tests.test_assembler_cycles import run
from wmps_acq.assembler import AssemblerConfig, FrameAssembler
from wmps_acq.assembler.clock_sync import ClockSync
from wmps_acq.engine.pose_engine import EngineStats
from wmps_acq.service.health import compose_health

#: (rates rev/s, the limit: half the joint repeat period, at most 0.1 s; host-decided locks)
CASES = [
    # 40 and 50 rev/s repeat every 0.1 s: the host clock decides, within 50 ms
    ({1: 40.0, 2: 50.0}, 0.05, 1),
    # 30 and 35 rev/s repeat every 0.2 s: the residues alone are unique within +-0.1 s
    ({1: 30.0, 2: 35.0}, 0.1, 0),
]


@pytest.mark.parametrize(("rates", "limit_s", "host_decided"), CASES)
def test_the_pair_state_carries_the_latency_limit_and_host_decided_locks(
    rates: dict[int, float], limit_s: float, host_decided: int
) -> None:
    """The aligner's state, which health reports, carries what the aligner knows about its
    lock (it was kept on the aligner only, so no operator could see it)."""
    strobes = Strobes(
        clocks={1: ProcClock(1234.5, 12e-6, 0.01), 2: ProcClock(10800.0, 50e-6, 0.03)},
        rates=rates,
        phases={tx: 0.0123 + 0.0071 * tx for tx in rates},
    )
    sync = ClockSync([(2, 1)])
    samples = _feed(sync, strobes, 3.0)
    # a latency difference of 20 ms, under either limit: the lock is on the true offset
    assert all(err < 1e-7 for t, usable, _, err in samples if usable and t > 1.0)
    state = sync.aligners[(2, 1)].state()
    assert state.usable
    assert state.latency_limit_s == pytest.approx(limit_s, rel=1e-4)
    assert state.host_decided == host_decided


@pytest.mark.parametrize(("rates", "limit_s", "host_decided"), CASES)
def test_health_reports_them_per_processor_pair(
    rates: dict[int, float], limit_s: float, host_decided: int
) -> None:
    """From sweeps through the assembler to the health payload's JSON."""
    sched = two_processor_schedule(rates=rates, extra_latency_s={2: 0.02})
    asm = FrameAssembler(AssemblerConfig(objects={"a": OBJECT}, deadline_s=0.1))
    run(asm, sched.arrivals(3.0))
    health = compose_health(
        run_id="run-under-test", uptime_s=3.0, transports=[], assembler=asm.stats,
        engine=EngineStats(), publisher=None, queue_drops={}, stage_errors={},
    )  # fmt: skip
    entry = json.loads(health.model_dump_json())["assembler"]["clock_sync"]["2->1"]
    assert entry["usable"] is True
    assert entry["latency_limit_s"] == pytest.approx(limit_s, rel=1e-4)
    assert entry["host_decided"] == host_decided
