"""`wmps-acq record --config FILE -o OUT [--seconds N]`: raw frames into a recording.

Opens the configured inputs and stores every CRC-valid frame with its host
receive time and input name (docs/recording-format.md; the header holds the
configuration in force, the software version and the start time). No solving.
Ends on SIGINT/SIGTERM or after N seconds with exit status 0; progress (frames,
bytes, seconds) on stderr. An input that cannot be opened ends it with status 1
before the file is created (an existing one is left alone), a file that cannot
be created or written with status 1. A disk that stalls does not hold up the
stop: what it has not taken within about 1.5 s is counted, said, and lost.
"""

from __future__ import annotations

import argparse
import asyncio
import signal
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from wmps_acq.errors import ConfigError

if TYPE_CHECKING:
    from wmps_acq.service.recorder import Recorder, RecordSummary

HELP = "store the raw frames arriving at the configured inputs (no solving)"

#: Exit status when an input cannot be opened or the recording cannot be written.
EXIT_IO = 1


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, help="configuration file (TOML)")
    parser.add_argument("-o", "--output", required=True, type=Path, help="recording file to write")
    parser.add_argument("--seconds", type=float, metavar="N",
                        help="stop after N seconds (default: until SIGINT/SIGTERM)")
    parser.add_argument(
        "--log-level", default="WARNING", choices=["DEBUG", "INFO", "WARNING", "ERROR"]
    )


def run(args: argparse.Namespace) -> int:
    from wmps_acq.commands.run import configure_logging
    from wmps_acq.config import load_config
    from wmps_acq.errors import RecordingError, TransportError
    from wmps_acq.service.progress import Progress
    from wmps_acq.service.recorder import Recorder

    if args.seconds is not None and not args.seconds > 0:
        raise ConfigError(f"--seconds must be positive, got {args.seconds}")
    configure_logging(args.log_level)
    config = load_config(args.config)
    recorder = Recorder(config, args.output, progress=Progress("record"))
    try:
        summary = asyncio.run(_main(recorder, args.seconds))
    except (TransportError, RecordingError) as exc:
        print(f"wmps-acq record: {exc}", file=sys.stderr)
        return EXIT_IO
    if summary.dropped_frames:
        print(f"wmps-acq record: {summary.dropped_frames} frames dropped (disk too slow)",
              file=sys.stderr)
    if summary.unrecorded_frames:
        print(f"wmps-acq record: {summary.unrecorded_frames} frames not recorded (the disk "
              "stalled: it did not take them at the stop)", file=sys.stderr)
    return 0


async def _main(recorder: Recorder, seconds: float | None) -> RecordSummary:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for signum in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(signum, stop.set)
    return await recorder.run(stop, seconds)
