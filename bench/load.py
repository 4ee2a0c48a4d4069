"""Service throughput: many transmitters and receivers at ~50 rev/s, CPU share of one core.

Two loads (issue 5): 8 transmitters x 64 receivers (8 objects; 25,600 sweeps/s)
and 16 transmitters x 128 receivers (16 objects; ~100,000 sweeps/s), at distinct
rates 46-54 rev/s. The emulator's run is computed first, then a sender *process*
plays it over UDP in real time, so the service (this process: event loop, MQTT
and ingest; its solver processes, or its solver thread with --workers 0) is
measured alone: CPU seconds per wall second of the load (the CPU of the last
cycles' deadline and solve after it included), the sender's lag behind real
time, how late the event loop wakes up (a probe on it sleeping 10 ms at a time),
sweeps received against sent, lost frames, queue drops, and the share of cycles
that gave a pose. Goals: the first within 15 % of one core, the second
within 50 %, a pose for >= 99 % of cycles, no loss. No broker is needed for the
measurement: poses go to a local broker if one is given with --broker, else to
a broker started here.

Run: .venv/bin/python bench/load.py [--seconds 5] [--only small|large] [--repeat 3]
     [--no-tracking] [--workers N]
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import multiprocessing as mp
import os
import resource
import socket
import time
from multiprocessing.sharedctypes import Synchronized
from multiprocessing.synchronize import Event as ProcessEvent
from pathlib import Path
from typing import Any

import numpy as np
from host_speed import describe as host_speed

from simulator.emulator import Emulator
from simulator.scenario import Scenario
from wmps_acq.demo.broker import free_udp_port, local_broker
from wmps_acq.demo.run import demo_config
from wmps_acq.service.runner import Service

PAPER_INTRINSICS = [
    ([0.0, 0.6826, 0.7308], [-0.6476, 0.0053, -0.7620], 2.1509),
    ([0.0, 0.7423, 0.6701], [-0.7068, 0.0003, -0.7074], 1.1920),
]
RING_RADIUS_MM = 5000.0
RECEIVERS_PER_OBJECT = 8
#: Longest wait for the MQTT outbox to drain after the load (its backlog is reported).
DRAIN_TIMEOUT_S = 10.0
#: How far ahead of "ready" the sender sets its start: time for this process to wake up.
SENDER_LEAD_S = 0.1
SENDER_START_TIMEOUT_S = 60.0
#: The loop-lag probe's sleep: ~100 wake-ups/s, a negligible share of the CPU measured.
LAG_PROBE_S = 0.01


def cell(n_transmitters: int, n_objects: int) -> Scenario:
    """A ring of transmitters around static objects, every receiver in view of all."""
    transmitters = []
    for k in range(n_transmitters):
        a = 2.0 * math.pi * k / n_transmitters
        c, s = math.cos(a), math.sin(a)
        n1, n2, dd = PAPER_INTRINSICS[k % 2]
        transmitters.append({
            "id": k + 1, "n1": n1, "n2": n2, "delta_d_mm": dd,
            # yawed so that the strobe seam (local +x) points out of the cell
            "rotation": [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]],
            "translation_mm": [RING_RADIUS_MM * c, RING_RADIUS_MM * s, 2200.0],
            "rev_per_s": 46.0 + 8.0 * k / max(n_transmitters - 1, 1),
            "rate_jitter": 2e-6, "phase_s": 0.001 * k, "fan_opening_deg": 90.0,
        })  # fmt: skip
    corners = [[x, y, z] for x in (-150, 150) for y in (-150, 150) for z in (-150, 150)]
    side = math.ceil(math.sqrt(n_objects))
    objects = []
    for j in range(n_objects):
        gx, gy = j % side, j // side
        objects.append({
            "name": f"body{j + 1}", "normal": [0.0, 0.0, 1.0], "cone_half_angle_deg": 180.0,
            "receivers": [
                {"processor": j + 1, "channel": r + 1, "position_mm": corners[r]}
                for r in range(RECEIVERS_PER_OBJECT)
            ],
            "motion": {"type": "static",
                       "position_mm": [600.0 * (gx - side / 2), 600.0 * (gy - side / 2), 0.0]},
        })  # fmt: skip
    return Scenario.from_dict({
        "format": "wmps-sim/1", "name": f"load-{n_transmitters}x{n_objects * 8}",
        "duration_s": 60.0, "noise": {"angle_sigma_arcsec": 2.0},
        "network": {"latency_s": 0.001, "max_frames_per_datagram": 16},
        "transmitters": transmitters,
        "processors": [{"id": j + 1, "clock_offset_s": 10.0 + j} for j in range(n_objects)],
        "objects": objects,
    })  # fmt: skip


def send(
    datagrams: list[tuple[float, int, bytes]],
    port: int,
    start: Synchronized[float],
    ready: ProcessEvent,
    lag: Synchronized[float],
) -> None:
    """The sender process: each processor's datagrams from its own socket, in real time.

    Its clock starts when it is ready to send (``start``, a shared double, then
    ``ready`` set): the parent cannot know when that is, because unpickling the load
    and importing this module take ~0.5 s here, and a start fixed by the parent
    sent the load's first half second in one burst, which overflowed the service's
    receive buffer (4 MB here) and was counted as the service's loss. ``lag`` gets
    the sender's largest delay behind real time (a saturated machine sends late, in
    bursts, which no processor would).
    """
    sockets: dict[int, socket.socket] = {}
    for _, pid, _ in datagrams:
        if pid not in sockets:
            sockets[pid] = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sockets[pid].connect(("127.0.0.1", port))
    t0 = time.monotonic() + SENDER_LEAD_S
    start.value = t0
    ready.set()
    worst = 0.0
    for t, pid, data in datagrams:
        delay = t0 + t - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        else:
            worst = max(worst, -delay)
        sockets[pid].send(data)
    lag.value = worst
    for s in sockets.values():
        s.close()


def cpu_s() -> float:
    """CPU seconds of this process (the service's event loop and its threads)."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def children_cpu_s() -> float:
    """CPU seconds of this process's children that have ended and been waited for."""
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def worker_cpu_s(service: Service) -> float:
    """CPU seconds of the service's solver processes so far (Linux /proc)."""
    total = 0.0
    for solver in service.solvers:
        pid = getattr(solver, "pid", None)
        if pid is not None:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return total


async def loop_lag(late: list[float]) -> None:
    """Sleep `LAG_PROBE_S` at a time on the service's loop, appending how late each wake-up
    was: the longest time the loop could not run (a blocking call, or its process losing
    the CPU)."""
    while True:
        t0 = time.monotonic()
        await asyncio.sleep(LAG_PROBE_S)
        late.append(time.monotonic() - t0 - LAG_PROBE_S)


async def drain(service: Service) -> None:
    """Return once every closed cycle is solved and every pose handed to the broker."""
    while service.backlog:  # noqa: ASYNC110 (polled: the service has no event for it)
        await asyncio.sleep(0.01)
    await service.publisher.outbox.wait_empty()


async def measure(
    label: str,
    scenario: Scenario,
    seconds: float,
    broker: tuple[str, int],
    tracking: bool,
    workers: int | None,
) -> dict[str, float]:
    t0 = time.perf_counter()
    emulator = Emulator(scenario)
    datagrams = [
        (d.host_time_s, d.processor_id, b"".join(d.frames)) for d in emulator.datagrams(seconds)
    ]
    sweeps_sent = emulator.stats.sweeps_sent
    print(f"{label}: emulated {seconds} s in {time.perf_counter() - t0:.1f} s, "
          f"{sweeps_sent} sweeps ({sweeps_sent / seconds:.0f}/s)")  # fmt: skip
    port = free_udp_port()
    config = demo_config(scenario, broker, port)
    if not tracking:
        config = config.model_copy(
            update={"tracking": config.tracking.model_copy(update={"enabled": False})}
        )
    if workers is not None:
        config = config.model_copy(
            update={"solver": config.solver.model_copy(update={"workers": workers})}
        )
    service = Service(config)
    stop = asyncio.Event()
    async with asyncio.TaskGroup() as group:
        serving = group.create_task(service.run(stop))
        await service.ready.wait()
        await service.publisher.wait_connected()
        spawn = mp.get_context("spawn")
        start, ready, lag = spawn.Value("d", 0.0), spawn.Event(), spawn.Value("d", 0.0)
        sender = spawn.Process(target=send, args=(datagrams, port, start, ready, lag))
        sender_cpu0 = children_cpu_s()
        sender.start()
        if not await asyncio.to_thread(ready.wait, SENDER_START_TIMEOUT_S):
            sender.kill()
            raise RuntimeError(f"the sender process was not ready in {SENDER_START_TIMEOUT_S} s")
        await asyncio.sleep(max(start.value - time.monotonic(), 0.0))
        cpu0, wall0, loop0 = cpu_s(), time.monotonic(), time.thread_time()
        workers0 = worker_cpu_s(service)
        late: list[float] = []
        probe = group.create_task(loop_lag(late))
        await asyncio.to_thread(sender.join)
        probe.cancel()
        wall = time.monotonic() - wall0  # the load's span: its CPU is counted per second of it
        sender_cpu = children_cpu_s() - sender_cpu0
        await asyncio.sleep(0.3)  # the last cycles' deadline and solve
        main_cpu = cpu_s() - cpu0
        loop_cpu, solve_cpu = time.thread_time() - loop0, worker_cpu_s(service) - workers0
        health = service.health()
        engine = service.engine_stats()
        solved_in_time = sum(engine.solved.values()) + sum(engine.insufficient.values())
        drained = time.monotonic()
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(drain(service), DRAIN_TIMEOUT_S)
        drained = time.monotonic() - drained
        published = service.publisher.stats().published
        stop.set()
        await serving
    asm: dict[str, Any] = dict(health.assembler)
    udp: list[dict[str, Any]] = [v for k, v in health.inputs.items() if k.startswith("udp")]
    solved = sum(engine.solved.values())
    cycles = solved + sum(engine.insufficient.values())
    closed = asm["cycles_complete"] + asm["cycles_deadline"]
    expected = len(scenario.objects) * seconds * min(t.rev_per_s for t in scenario.transmitters)
    received = sum(health.sweeps_per_transmitter.values())
    out = {
        "cpu_pct": 100 * (main_cpu + solve_cpu) / wall, "main_pct": 100 * main_cpu / wall,
        "loop_pct": 100 * loop_cpu / wall,
        "solve_pct": 100 * solve_cpu / wall, "pose_pct": 100 * solved / max(closed, 1),
        "in_time_pct": 100 * solved_in_time / max(closed, 1),
        "lost": float(max(health.lost_frames, sweeps_sent - received)
                      + sum(health.queue_drops.values())),
        "lag_ms": 1000 * lag.value,
        "loop_late_p99_ms": 1000 * float(np.percentile(late, 99)),
        "loop_late_max_ms": 1000 * max(late),
    }  # fmt: skip
    print(f"  service CPU: {main_cpu + solve_cpu:.2f} s for a load of {wall:.2f} s = "
          f"{out['cpu_pct']:.1f} % of one core: service process {out['main_pct']:.1f} % (event "
          f"loop thread {out['loop_pct']:.1f} %), solver processes {out['solve_pct']:.1f} % "
          f"({len(service.solvers)} {type(service.solvers[0]).__name__}); the load's sender "
          f"process {100 * sender_cpu / wall:.1f} % (2 cores in all here), at most "
          f"{1000 * lag.value:.1f} ms behind real time")  # fmt: skip
    print(f"  the event loop woke up late by {1000 * float(np.median(late)):.2f} ms at the "
          f"median, {out['loop_late_p99_ms']:.2f} ms at p99, {out['loop_late_max_ms']:.2f} ms "
          f"at worst ({len(late)} sleeps of {1000 * LAG_PROBE_S:g} ms)")  # fmt: skip
    print(f"  sweeps: sent {sweeps_sent}, received {received}, lost frames {health.lost_frames}, "
          f"queue drops {health.queue_drops}, UDP queue high water "
          f"{max((u.get('queue_high_water', 0) for u in udp), default=0)}")  # fmt: skip
    print(f"  cycles closed: {closed} (expected ~{expected:.0f}; complete "
          f"{asm['cycles_complete']}, by deadline {asm['cycles_deadline']}), "
          f"late sweeps {asm['late']}, warm-up discards {asm['warmup_discards']}")  # fmt: skip
    print(f"  solved: {cycles} cycles, {solved} poses ({out['pose_pct']:.1f} % of closed cycles; "
          f"{out['in_time_pct']:.1f} % solved by the end of the load, the rest "
          f"{drained:.2f} s later), methods {engine.methods}; MQTT messages delivered "
          f"{published} (poses, status, health)")  # fmt: skip
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--only", choices=["small", "large"])
    parser.add_argument("--repeat", type=int, default=1, help="runs per load (report ranges)")
    parser.add_argument(
        "--no-tracking", action="store_true", help="[tracking] enabled = false (its CPU share)"
    )
    parser.add_argument(
        "--workers", type=int, help="[solver] workers (default: the configuration's; 0: thread)"
    )
    args = parser.parse_args()
    loads: list[tuple[str, Any]] = [
        ("small", ("8 tx x 64 rx, 8 objects", cell(8, 8), 15.0)),
        ("large", ("16 tx x 128 rx, 16 objects", cell(16, 16), 50.0)),
    ]
    with local_broker() as (port, _):
        print(host_speed())
        for name, (label, scenario, goal) in loads:
            if args.only not in (None, name):
                continue
            runs = [
                asyncio.run(measure(label, scenario, args.seconds, ("127.0.0.1", port),
                                    not args.no_tracking, args.workers))
                for _ in range(args.repeat)
            ]  # fmt: skip
            lo = {k: min(r[k] for r in runs) for k in runs[0]}
            hi = {k: max(r[k] for r in runs) for k in runs[0]}
            print(f"{label} over {len(runs)} run(s): CPU {lo['cpu_pct']:.1f}-{hi['cpu_pct']:.1f} "
                  f"% of one core (goal {goal:.0f} %; service process {lo['main_pct']:.1f}-"
                  f"{hi['main_pct']:.1f} %, of it the loop {lo['loop_pct']:.1f}-"
                  f"{hi['loop_pct']:.1f} %; solver processes {lo['solve_pct']:.1f}-"
                  f"{hi['solve_pct']:.1f} %), poses {lo['pose_pct']:.1f}-{hi['pose_pct']:.1f} "
                  f"% of cycles (goal 99 "
                  f"%; solved in time {lo['in_time_pct']:.1f}-{hi['in_time_pct']:.1f} %), lost "
                  f"{hi['lost']:.0f} (goal 0; the sender at most {hi['lag_ms']:.1f} ms behind "
                  f"real time); the loop late by {lo['loop_late_p99_ms']:.2f}-"
                  f"{hi['loop_late_p99_ms']:.2f} ms at p99, {lo['loop_late_max_ms']:.2f}-"
                  f"{hi['loop_late_max_ms']:.2f} ms at worst")  # fmt: skip
            print(host_speed())


if __name__ == "__main__":
    main()
