"""`wmps-acq run --config FILE`: the acquisition service in the foreground.

Runs until SIGINT or SIGTERM; on either it publishes the offline status,
disconnects cleanly and exits 0 (service contract section 1), at any moment
from the CLI's first line on (`EarlyStop`; one before anything connected
just ends it, with 0). A bad
configuration, a ``--record`` file that cannot be written (exit 2, before anything
is opened) or an input that cannot be opened ends it with one clear line and a
non-zero status before systemd is told READY.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from wmps_acq.commands._early_stop import EarlyStop
from wmps_acq.commands._output import check_output_file

if TYPE_CHECKING:
    from wmps_acq.config import ServiceConfig

HELP = "run the acquisition service until SIGINT/SIGTERM"

#: `run` takes the CLI's `EarlyStop` over: a stop before the loop is a clean exit 0.
HOLDS_EARLY_STOP = True

#: Exit status when an input (UDP port, serial device) or a solver worker cannot be
#: started (systemd's Restart=on-failure tries again).
EXIT_START = 1


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, help="configuration file (TOML)")
    parser.add_argument(
        "--record",
        metavar="FILE",
        help="also record every frame the service ingests (replay gives the same poses)",
    )
    parser.add_argument(
        "--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"]
    )


def configure_logging(level: str) -> None:
    """Log lines to stderr (the journal, under systemd)."""
    logging.basicConfig(
        level=level, stream=sys.stderr, format="%(levelname)s %(name)s: %(message)s"
    )


def run(args: argparse.Namespace) -> int:
    """The service until a stop; the module docstring gives the exit status."""
    early: EarlyStop = args.early_stop  # installed by the CLI before any command loaded
    from wmps_acq.config import load_config
    from wmps_acq.errors import SolverError, TransportError

    configure_logging(args.log_level)
    if args.record is not None:
        check_output_file(Path(args.record), "--record")
    config = load_config(args.config)
    for warning in config.warnings():
        logging.getLogger("wmps_acq").warning("%s: %s", args.config, warning)
    if early.requested:
        logging.getLogger("wmps_acq").info("wmps-acq stopped before it started")
        return 0
    try:
        asyncio.run(_main(config, args.record, early))
    except (TransportError, SolverError) as exc:
        print(f"wmps-acq: {exc}", file=sys.stderr)
        return EXIT_START
    return 0


async def _main(config: ServiceConfig, record: str | None, early: EarlyStop) -> None:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for signum in EarlyStop.SIGNALS:
        loop.add_signal_handler(signum, stop.set)
    if early.requested:  # before the loop took the signals over
        stop.set()

    from wmps_acq.service.inputs import transport_for
    from wmps_acq.service.recorder import ArrivalRecorder, RecordingTap, recording_header
    from wmps_acq.service.runner import Service

    if stop.is_set():  # during the imports: nothing has started
        return
    if record is None:
        await Service(config).run(stop)
        return
    transports = [transport_for(c) for c in config.inputs]
    header = recording_header(config, [t.name for t in transports], command="wmps-acq run")
    async with ArrivalRecorder(record, header) as recorder:
        tapped = [RecordingTap(t, recorder) for t in transports]
        await Service(config, transports=list(tapped)).run(stop)
