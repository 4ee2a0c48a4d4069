"""`wmps-acq demo`: the whole chain on one machine, live poses on the terminal.

A broker (mosquitto when installed, else the pip-installed iotcore, or the one
named by ``--broker``), the emulator playing the seed paper's setup, the
service, and a subscriber printing the poses. Ends cleanly on Ctrl-C.
"""

from __future__ import annotations

import argparse
import asyncio
import sys
from pathlib import Path

HELP = "run emulator -> service -> broker and print live poses (Ctrl-C ends)"
#: The broker port when --broker names a host only.
MQTT_PORT = 1883
#: Exit status when the broker, the service or the emulator could not run.
EXIT_FAILED = 1


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--broker", metavar="HOST:PORT", help="use this MQTT broker instead of starting one"
    )
    parser.add_argument("--scenario", type=Path, help="emulator scenario (default: seed paper)")
    parser.add_argument("--seconds", type=float, help="stop after N seconds (default: Ctrl-C)")


def run(args: argparse.Namespace) -> int:
    """Run the demo; a broker or emulator that fails ends it with a message and status 1."""
    from wmps_acq.commands.run import configure_logging
    from wmps_acq.errors import SolverError, TransportError

    configure_logging("WARNING")
    try:
        _demo(args)
    except (TransportError, SolverError) as exc:
        print(f"wmps-acq demo: {exc}", file=sys.stderr)
        return EXIT_FAILED
    return 0


def _demo(args: argparse.Namespace) -> None:
    from drivers.udp import parse_host_port
    from wmps_acq.demo.broker import local_broker
    from wmps_acq.demo.run import run_demo

    if args.broker:
        broker = parse_host_port(args.broker, default_port=MQTT_PORT)
        asyncio.run(run_demo(broker, scenario_path=args.scenario, seconds=args.seconds))
        return
    with local_broker() as (port_number, description):
        print(f"demo: broker {description} on 127.0.0.1:{port_number}", flush=True)
        asyncio.run(
            run_demo(("127.0.0.1", port_number), scenario_path=args.scenario, seconds=args.seconds)
        )
