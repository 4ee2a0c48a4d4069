"""Per-stage CPU cost of the service's hot path, deterministically (no sockets, no broker).

The emulator's datagrams for a load of `bench/load.py` are decoded exactly as
the UDP driver does (`QueuedTransport`'s batch path, one drain per millisecond
of host time), fed to a `Pipeline`, and every closed cycle is solved and its
pose serialised; each stage is timed with ``time.process_time`` around the same
calls the service makes. Printed: CPU per sweep (decode, assemble), per cycle
(planes, solve: the pose engine incl. tracking and the static solver; ipc: the
cycle pickled to the solver worker and loaded there, and the worker's reply with
its pose pickled back and loaded, one batch per cycle, both sides of the process
boundary), per pose (payload: ``PosePayload.from_rotation``, publish:
``to_json``), the first (cold-start) cycles apart from the rest, and the CPU
share of one core this would take in real time; MQTT is not in it (it needs a
broker: ``bench/load.py`` measures the live service). ``--repeat`` re-runs the
whole measurement (the machine is shared: report ranges, not one number).

Run: .venv/bin/python bench/stages.py [--load small|large] [--seconds 2] [--repeat 3]
"""

from __future__ import annotations

import argparse
import gc
import pickle
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from multiprocessing.reduction import ForkingPickler
from typing import TypeVar

import numpy as np
from host_speed import describe as host_speed
from load import cell  # bench/load.py: the same loads

from drivers.base import Arrival
from drivers.udp import UdpTransport
from simulator.emulator import Emulator
from simulator.scenario import Scenario
from wmps_acq.assembler import CycleFrame
from wmps_acq.demo.run import demo_config
from wmps_acq.engine.cycle_planes import planes_from_cycle
from wmps_acq.payloads import PosePayload
from wmps_acq.service.pipeline import Pipeline
from wmps_acq.service.solving import Encoded, SolvedBatch

T = TypeVar("T")
#: Host-time window of datagrams decoded together (the reader drains what queued meanwhile).
DRAIN_WINDOW_S = 1e-3
LOADS = {"small": (8, 8), "large": (16, 16)}


@dataclass
class Stages:
    """CPU seconds per stage and the counts they are divided by."""

    cpu: dict[str, float] = field(default_factory=dict)
    sweeps: int = 0
    cycles: list[tuple[str, float]] = field(default_factory=list)  # (object, solve cpu)
    poses: int = 0

    def timed(self, stage: str, call: Callable[[], T]) -> T:
        t0 = time.process_time()
        out = call()
        self.cpu[stage] = self.cpu.get(stage, 0.0) + time.process_time() - t0
        return out


def received_datagrams(scenario: Scenario, seconds: float) -> list[tuple[float, str, bytes]]:
    """The emulator's datagrams over ``seconds`` as the UDP driver receives them: (host
    time, source address, bytes)."""
    return [
        (d.host_time_s, f"10.0.0.{d.processor_id}:5005", b"".join(d.frames))
        for d in Emulator(scenario).datagrams(seconds)
    ]


def decoded_batches(raw: list[tuple[float, str, bytes]]) -> list[list[Arrival]]:
    """The datagrams ``(host time, source, bytes)`` decoded as the UDP driver does, in the
    batches of its 1 ms drains."""
    transport = UdpTransport("127.0.0.1:0")
    out: list[list[Arrival]] = []
    i = 0
    while i < len(raw):
        j = i
        while j < len(raw) and raw[j][0] - raw[i][0] < DRAIN_WINDOW_S:
            j += 1
        items: list[tuple[float, str, bytes | None]] = list(raw[i:j])
        transport._decode_datagrams(items)
        batch = list(transport._ready)
        transport._ready.clear()
        out.append(batch)
        i = j
    return out


def measure(scenario: Scenario, seconds: float) -> Stages:
    st = Stages()
    raw = received_datagrams(scenario, seconds)
    # The emulator's objects must not be scanned by the collections the stages trigger
    # (the service has no such heap); what the stages keep alive themselves still is.
    gc.collect()
    gc.freeze()
    batches = st.timed("decode", lambda: decoded_batches(raw))
    pipeline = Pipeline(
        demo_config(scenario, ("127.0.0.1", 1883), 5005), "bench", live_host_times=False
    )
    cycles: list[CycleFrame] = []
    t0 = time.process_time()
    for batch in batches:
        for arrival in batch:
            cycles += pipeline.ingest(arrival)
    cycles += pipeline.flush()
    st.cpu["assemble"] = time.process_time() - t0
    st.sweeps = pipeline.sweeps
    engine, builder = pipeline.engine, pipeline.builder
    for cycle in cycles:
        if cycle.kind != "object":
            continue
        st.timed("planes", lambda c=cycle: planes_from_cycle(  # type: ignore[misc]
            c, engine.transmitters, engine.sigma_theta_rad, engine.period_jitter
        ))
        t1 = time.process_time()
        result = engine.solve_object(cycle.object, cycle.index, cycle)
        st.cycles.append((cycle.object, time.process_time() - t1))
        pose = st.timed("payload", lambda r=result: builder.pose(r))  # type: ignore[misc]
        encoded: list[Encoded] = []
        if isinstance(pose, PosePayload):
            st.poses += 1
            payload = st.timed("publish", pose.to_json)
            encoded.append(Encoded("pose", pose.object, cycle.index, pose.seq, payload, 0.0))
        reply = SolvedBatch(encoded, engine.stats, 0.0)
        st.timed("ipc", lambda c=cycle, b=reply: (  # type: ignore[misc]
            pickle.loads(ForkingPickler.dumps([c])), pickle.loads(ForkingPickler.dumps(b))
        ))
    # solve_object computes the planes itself: report the solve net of them
    st.cpu["solve"] = sum(c for _, c in st.cycles) - st.cpu.get("planes", 0.0)
    return st


def report(st: Stages, seconds: float) -> None:
    n_cyc = len(st.cycles)
    first: dict[str, float] = {}
    rest: list[float] = []
    for name, cpu in st.cycles:
        if name in first:
            rest.append(cpu)
        else:
            first[name] = cpu
    per = {
        "decode": (st.cpu["decode"], st.sweeps, "sweep"),
        "assemble": (st.cpu["assemble"], st.sweeps, "sweep"),
        "planes": (st.cpu.get("planes", 0.0), n_cyc, "cycle"),
        "solve": (st.cpu["solve"], n_cyc, "cycle"),
        "payload": (st.cpu.get("payload", 0.0), st.poses, "pose"),
        "publish": (st.cpu.get("publish", 0.0), st.poses, "pose"),
        "ipc": (st.cpu.get("ipc", 0.0), n_cyc, "cycle"),
    }
    total = sum(v[0] for v in per.values())
    print(f"  {st.sweeps} sweeps, {n_cyc} cycles, {st.poses} poses "
          f"({100 * st.poses / max(n_cyc, 1):.1f} %)")  # fmt: skip
    for stage, (cpu, n, unit) in per.items():
        print(f"  {stage:9} {cpu:7.3f} s  {1e6 * cpu / max(n, 1):9.1f} us/{unit}"
              f"  {100 * cpu / seconds:5.1f} % of a core")  # fmt: skip
    r = np.array(rest) * 1e3 if rest else np.zeros(1)
    f = np.array(list(first.values())) * 1e3
    print(f"  first cycle per object: {f.min():.1f}-{f.max():.1f} ms; later cycles: "
          f"median {np.median(r):.2f} ms, p90 {np.percentile(r, 90):.2f} ms, "
          f"p99 {np.percentile(r, 99):.2f} ms, max {r.max():.2f} ms")  # fmt: skip
    steady = total - sum(first.values())
    print(f"  total {total:.3f} s CPU for {seconds} s of data = {100 * total / seconds:.1f} % "
          f"of a core ({100 * steady / seconds:.1f} % without the cold starts)")  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--load", choices=list(LOADS), default="small")
    parser.add_argument("--seconds", type=float, default=2.0)
    parser.add_argument("--repeat", type=int, default=1)
    parser.add_argument("--profile", action="store_true", help="cProfile the solve stage")
    args = parser.parse_args()
    scenario = cell(*LOADS[args.load])
    print(host_speed())
    for k in range(args.repeat):
        print(f"{args.load} load, run {k + 1}:")
        if args.profile:
            import cProfile
            import pstats

            prof = cProfile.Profile()
            st = prof.runcall(measure, scenario, args.seconds)
            pstats.Stats(prof).sort_stats("cumulative").print_stats(40)
        else:
            st = measure(scenario, args.seconds)
        report(st, args.seconds)
    print(host_speed())


if __name__ == "__main__":
    main()
