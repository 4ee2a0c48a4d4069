"""`wmps-acq replay RECORDING --config FILE [--speed X] [--jsonl OUT]`: the pipeline offline.

Runs the live service's pipeline on a recording and publishes as `run` does
(MQTT, status online/offline), or with ``--jsonl OUT`` writes one payload per
line to OUT (``-`` for stdout): pose payloads (key ``"object"``) and point
payloads (key ``"name"``), byte for byte what `run` publishes. The poses do not
depend on ``--speed``: the assembler runs on the recorded host receive times.
``--speed`` 1 is real time, 0 (or inf) as fast as possible; the default is 1
when publishing and as fast as possible with ``--jsonl``. Progress on stderr.

Exit status: 0 replayed to the end (a recording cut inside its last record,
as after a power loss, counts as the end); 1 the recording cannot be read,
is damaged inside (the damaged stretches are skipped, everything around them
is replayed, and the last line says what was skipped), or the replay was
interrupted (SIGINT/SIGTERM); 2 a bad configuration or argument.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import signal
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import IO, TYPE_CHECKING

from wmps_acq.commands._output import discard_stdout
from wmps_acq.errors import ConfigError, exception_leaves

if TYPE_CHECKING:
    from wmps_acq.config import ServiceConfig
    from wmps_acq.service.offline import ReplaySummary

HELP = "run the pipeline on a recording: publish as `run` does, or write JSON lines"

#: Exit status when the recording cannot be read, is damaged, or the replay did not reach
#: its end.
EXIT_INCOMPLETE = 1
#: Interrupted before the end (`wmps_acq.cli`): the output is incomplete.
EXIT_INTERRUPTED = EXIT_INCOMPLETE


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", metavar="RECORDING", type=Path, help="recording file")
    parser.add_argument("--config", required=True, help="configuration file (TOML)")
    parser.add_argument("--speed", type=float, metavar="X",
                        help="1 real time, 10 ten times faster, 0 or inf as fast as possible "
                             "(default: 1 when publishing, as fast as possible with --jsonl)")
    parser.add_argument("--jsonl", metavar="OUT",
                        help="write one JSON payload per line to OUT ('-': stdout) "
                             "instead of publishing")
    parser.add_argument(
        "--log-level", default="WARNING", choices=["DEBUG", "INFO", "WARNING", "ERROR"]
    )


def run(args: argparse.Namespace) -> int:
    from wmps_acq.commands.run import configure_logging
    from wmps_acq.config import load_config
    from wmps_acq.errors import RecordingError

    speed = args.speed if args.speed is not None else (0.0 if args.jsonl else 1.0)
    if not speed >= 0.0:
        raise ConfigError(f"--speed must be >= 0, got {args.speed}")
    configure_logging(args.log_level)
    config = load_config(args.config)
    try:
        summary = asyncio.run(_main(config, args.recording, speed, args.jsonl))
    except RecordingError as exc:
        print(f"wmps-acq replay: {exc}", file=sys.stderr)
        return EXIT_INCOMPLETE
    except OSError as exc:  # opening OUT
        print(f"wmps-acq replay: cannot write {args.jsonl}: {exc}", file=sys.stderr)
        return EXIT_INCOMPLETE
    except ExceptionGroup as group:  # writing OUT, inside the replay's tasks
        error = _write_error(group)
        if error is None:
            raise
        if isinstance(error, BrokenPipeError):  # `| head`: stdout is gone for good
            discard_stdout()
        print(f"wmps-acq replay: cannot write {args.jsonl}: {error}", file=sys.stderr)
        return EXIT_INCOMPLETE
    for warning in summary.warnings:
        print(f"wmps-acq replay: warning: {warning}", file=sys.stderr)
    if summary.interrupted:
        print("wmps-acq replay: stopped before the end (interrupted)", file=sys.stderr)
        return EXIT_INCOMPLETE
    if summary.damage is not None:  # what was skipped, or where reading had to stop
        print(f"wmps-acq replay: {summary.damage}", file=sys.stderr)
        return EXIT_INCOMPLETE
    return 0


async def _main(
    config: ServiceConfig, recording: Path, speed: float, jsonl: str | None
) -> ReplaySummary:
    from wmps_acq.payloads import new_run_id
    from wmps_acq.publish import MqttPublisher
    from wmps_acq.publish.live_status import online_service
    from wmps_acq.service.offline import JsonlSink, MqttSink, Replay
    from wmps_acq.service.progress import Progress

    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for signum in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(signum, stop.set)
    progress = Progress("replay")
    if jsonl is None:
        live = await online_service(config.mqtt)
        if live is not None:
            raise ConfigError(
                f"a service is online under topic prefix {config.mqtt.topic_prefix!r} (run "
                f"{live.run_id} on {live.host}, pid {live.pid}): a replay there would mix its "
                "poses into the live streams and leave its own status on the status topic; "
                "replay under another prefix (e.g. WMPS_MQTT__TOPIC_PREFIX=replay) or --jsonl"
            )
        run_id = new_run_id()
        # a client id of its own: under the service's, the broker would close the service's
        # connection (one session per id)
        mqtt = config.mqtt.model_copy(
            update={"client_id": config.mqtt.effective_client_id + "-replay"}
        )
        sink = MqttSink(MqttPublisher(mqtt, run_id), health_interval_s=mqtt.health_interval_s)
        replay = Replay(config, recording, sink, speed=speed, progress=progress, run_id=run_id)
        sink.health = replay.health
        async with sink.running(stop):
            summary = await replay.run(stop)
        if sink.interrupted:  # during the wait for the broker at the end
            summary = dataclasses.replace(summary, interrupted=True)
        return summary
    with _output(jsonl) as file:
        return await Replay(
            config, recording, JsonlSink(file), speed=speed, progress=progress
        ).run(stop)


def _write_error(group: BaseExceptionGroup[BaseException]) -> OSError | None:
    """The OSError a failed write of the output raised inside ``group`` (disk full, a pipe
    closed), None if the group holds anything else (a bug: re-raised)."""
    errors = exception_leaves(group)
    first = errors[0]
    if isinstance(first, OSError) and all(isinstance(e, OSError) for e in errors):
        return first
    return None


@contextlib.contextmanager
def _output(target: str) -> Iterator[IO[bytes]]:
    """The JSON-lines destination: a new file, or stdout for ``-``."""
    if target == "-":
        yield sys.stdout.buffer
        sys.stdout.flush()
        return
    with Path(target).open("wb") as file:
        yield file
