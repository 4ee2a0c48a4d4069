"""Command line entry point `wmps-acq` (service contract section 1).

Sub-commands live in `wmps_acq.commands`, one module each; this file only finds
them, parses the arguments and turns user errors into exit status 2 with one
clear message and no traceback.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
from types import ModuleType

from wmps_acq import commands
from wmps_acq.commands._early_stop import EarlyStop
from wmps_acq.commands._output import discard_stdout
from wmps_acq.errors import ConfigError

#: Exit status of a user error (bad configuration, bad arguments), as argparse uses it.
EXIT_USAGE = 2
#: Exit status of a SIGINT or SIGTERM before any command started (but `run`, which exits 0,
#: as the contract has it): whatever was asked was not done.
EXIT_INTERRUPTED_AT_START = 1
#: Exit status when the reader of the output went away before it was all written.
EXIT_OUTPUT_CLOSED = 1


def _command_modules() -> dict[str, ModuleType]:
    found = {}
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda i: i.name):
        if not info.name.startswith("_"):
            module = importlib.import_module(f"{commands.__name__}.{info.name}")
            found[info.name.replace("_", "-")] = module
    return found


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every sub-command of `wmps_acq.commands`."""
    parser = argparse.ArgumentParser(
        prog="wmps-acq",
        description="Acquisition service for distributed rotary-laser metrology (wMPS).",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, module in _command_modules().items():
        command = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(command)
        # A batch command that sets EXIT_INTERRUPTED (replay, calibrate, report) has not
        # done its job when interrupted: it says so and fails; the others end with 0 (run,
        # record and monitor run until Ctrl-C).
        command.set_defaults(
            run=module.run,
            exit_interrupted=getattr(module, "EXIT_INTERRUPTED", 0),
            holds_early_stop=getattr(module, "HOLDS_EARLY_STOP", False),
        )
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the process exit status."""
    early = EarlyStop()  # before the command modules load (commands/_early_stop.py)
    try:
        return _parse_and_run(argv, early)
    finally:
        early.restore()


def _parse_and_run(argv: list[str] | None, early: EarlyStop) -> int:
    try:
        args = build_parser().parse_args(argv)
    except KeyboardInterrupt:  # while the commands load: none has started
        return _interrupted_at_start()
    if args.holds_early_stop:
        args.early_stop = early
    elif early.requested:
        return _interrupted_at_start()
    else:
        early.restore()
    try:
        status: int = args.run(args)
    except ConfigError as exc:  # every problem on a line of its own, each said to be ours
        for line in str(exc).splitlines():
            print(f"wmps-acq: {line}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        interrupted: int = args.exit_interrupted
        if interrupted:
            print(f"wmps-acq {args.command}: interrupted", file=sys.stderr)
        return interrupted
    except BrokenPipeError:  # the reader of the output went away (`check-config ... | head`)
        discard_stdout()
        return EXIT_OUTPUT_CLOSED
    return status


def _interrupted_at_start() -> int:
    print("wmps-acq: interrupted before the command started", file=sys.stderr)
    return EXIT_INTERRUPTED_AT_START


if __name__ == "__main__":
    sys.exit(main())
