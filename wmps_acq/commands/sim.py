"""``wmps-acq sim SCENARIO.toml``: run the hardware emulator (simulator/) on a scenario.

Sends WSP/1 as the signal processors of the scenario would: over UDP
(``--udp HOST:PORT``, one source socket per processor), over a serial port or
a pseudo-terminal (``--serial PORT``, ``--serial pty`` creates one and prints
its name), into a recording file (``--record FILE``), and writes the ground
truth (``--truth FILE``, JSON lines) and a matching service configuration
(``--write-config FILE``). Real time by default, ``--speed X`` to
scale it, ``--fast`` for as fast as possible. The simulator is imported inside
`run` so that ``wmps-acq --help`` stays fast.
"""

from __future__ import annotations

import argparse
import asyncio
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from wmps_acq.errors import ConfigError, TransportError

if TYPE_CHECKING:
    from simulator.emulator import Emulator
    from simulator.outputs import Sink

HELP = "emulate transmitters and signal processors from a scenario file (WSP/1 out)"
#: Truth samples per second written by --truth.
TRUTH_RATE_HZ = 50.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The scenario and the outputs (any combination, or none for a dry run)."""
    parser.add_argument("scenario", metavar="SCENARIO", help="scenario file (wmps-sim/1 TOML)")
    parser.add_argument("--udp", metavar="HOST:PORT", help="send WSP/1 datagrams to HOST:PORT")
    parser.add_argument("--serial", metavar="PORT", help="write the byte stream to PORT ('pty')")
    parser.add_argument("--baudrate", type=int, default=921600, help="serial baud rate")
    parser.add_argument("--record", metavar="FILE", help="write a recording file")
    parser.add_argument("--truth", metavar="FILE", help="write ground truth as JSON lines")
    parser.add_argument(
        "--write-config", metavar="FILE", help="write a matching service configuration"
    )
    parser.add_argument("--fast", action="store_true", help="as fast as possible")
    parser.add_argument("--speed", type=float, default=1.0, help="time scale (2 = twice real time)")
    parser.add_argument("--seconds", type=float, help="simulated duration (default: scenario's)")
    parser.add_argument("--seed", type=int, help="random seed (default: scenario's)")


def _host_port(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError(f"--udp: expected HOST:PORT, got {text!r}")
    return host.strip("[]"), int(port)


async def _run(args: argparse.Namespace, emulator: Emulator) -> int:
    from simulator import outputs, runner

    sinks: list[Sink] = []
    closers: list[Callable[[], None]] = []
    try:
        if args.udp:
            host, port = _host_port(args.udp)
            udp = await outputs.UdpSink(host, port).open(
                [p.id for p in emulator.scenario.processors]
            )
            sinks.append(udp)
        serial_name: str | None = args.serial
        if args.serial == "pty":
            pty = outputs.PtyPort()
            closers.append(pty.close)
            sinks.append(pty.sink())
            serial_name = pty.slave_name
            print(f"serial: pty {serial_name}", flush=True)
        elif args.serial:
            serial_port = outputs.SerialPort(args.serial, args.baudrate)
            closers.append(serial_port.close)
            sinks.append(serial_port.sink())
        if args.write_config:
            _write_config(args, emulator, serial_name)
        if args.record:
            header = {
                "source": "wmps-acq sim",
                "scenario": emulator.scenario.name,
                "seed": emulator.seed,
            }
            sinks.append(outputs.RecordingSink(args.record, header))
        return await runner.run(
            emulator, sinks, seconds=args.seconds, speed=args.speed, fast=args.fast
        )
    finally:
        for s in reversed(sinks):
            s.close()
            if isinstance(s, outputs.StreamSink) and s.dropped_bytes:
                print(f"wmps-acq sim: {s.name}: {s.dropped_bytes} bytes dropped", file=sys.stderr)
        for close in reversed(closers):
            close()


def _write_config(args: argparse.Namespace, emulator: Emulator, serial: str | None) -> None:
    from simulator.service_config import service_config_toml

    inputs: list[dict[str, object]] = []
    if args.udp:
        inputs.append({"kind": "udp", "bind": args.udp})
    if serial:
        inputs.append({"kind": "serial", "port": serial, "baudrate": args.baudrate})
    if not inputs:
        inputs.append({"kind": "udp", "bind": "127.0.0.1:5005"})
    try:
        Path(args.write_config).write_text(service_config_toml(emulator.scenario, inputs))
    except OSError as exc:
        raise ConfigError(f"--write-config {args.write_config}: {exc}") from exc


def _unfinished_motions(emulator: Emulator, duration_s: float) -> list[str]:
    """The objects whose motion the run ends before it is through, one line each: the
    moves take as long as the speed limits make them, and a ``duration_s`` written for the
    dwells alone cuts the motion short without a word.

    A scale-bar session: its positions held to the end of their dwell within the run (40
    positions in a 4 m box at the default 250 mm/s and 30 deg/s take some 750 s; one
    written for its dwells recorded 4 of 40, which `calibrate` then refused as too few).
    Waypoints: the last one reached within the run."""
    notes = []
    for o in emulator.scenario.objects:
        motion = o.motion
        if motion.type == "static":
            continue
        windows = emulator.truth.static_windows(o.name)
        if motion.type == "scale_bar":
            held = sum(1 for t0, t1 in windows if min(t1, t0 + motion.dwell_s) <= duration_s)
            if held < motion.count:
                notes.append(
                    f"{o.name}: {held} of its {motion.count} positions are held within the "
                    f"run's {duration_s:g} s (the last from {windows[-1][0]:.0f} s at its speed "
                    "limits): give duration_s (or --seconds) that, or raise the limits"
                )
        elif windows[-1][0] > duration_s:  # the last waypoint's hold is the final, open one
            notes.append(
                f"{o.name}: the run's {duration_s:g} s end before its last waypoint is reached "
                f"(at {windows[-1][0]:.1f} s at its speed limits): give duration_s (or "
                "--seconds) that, or raise the limits"
            )
    return notes


def run(args: argparse.Namespace) -> int:
    """Load the scenario, run it into the outputs, print a summary line."""
    from simulator import Emulator, Scenario, write_truth_jsonl

    if args.speed <= 0:
        raise ConfigError(f"--speed must be positive, got {args.speed}")
    if args.seconds is not None and args.seconds <= 0:
        raise ConfigError(f"--seconds must be positive, got {args.seconds}")
    scenario = Scenario.load(args.scenario)
    emulator = Emulator(scenario, seed=args.seed)
    duration = scenario.duration_s if args.seconds is None else args.seconds
    for note in _unfinished_motions(emulator, duration):
        print(f"wmps-acq sim: note: {note}", file=sys.stderr)
    if args.truth:
        try:
            write_truth_jsonl(emulator.truth, args.truth, duration, TRUTH_RATE_HZ)
        except OSError as exc:  # a user error, as with --write-config
            raise ConfigError(f"--truth {args.truth}: {exc}") from exc
    interrupted = ""
    try:
        asyncio.run(_run(args, emulator))
    except KeyboardInterrupt:
        interrupted = " (interrupted)"
    except TransportError as exc:
        print(f"wmps-acq sim: {exc}", file=sys.stderr)
        return 1
    stats = emulator.stats
    # The emulator's own count, as its frame counts are: the run's return value is lost
    # on Ctrl-C, which printed "0 datagrams" beside the thousands of frames they held.
    datagrams = sum(stats.datagrams_by_processor.values())
    print(
        f"{scenario.name}{interrupted}: {datagrams} datagrams, {stats.frames_sent} frames "
        f"({stats.sweeps_sent} sweeps), lost {stats.frames_lost_network}, "
        f"duplicated {stats.frames_duplicated}, reordered {stats.frames_reordered}, "
        f"dropped in processors {stats.sweeps_dropped_in_processor}",
        file=sys.stderr,
    )
    return 0
