"""`wmps-acq monitor`: live view of a service's poses, rates and health in the terminal.

Subscribes like any other consumer (`wmps_acq.client.WmpsClient`, its own
random client id and a clean session, so it never takes over or disturbs a
production subscriber's queued messages) and redraws the screen with plain
ANSI escapes (no curses dependency, works over ssh and in the journal viewer's
pager alike). When stdout is not a terminal it prints one line per object at
each refresh instead, which logs and pipes can read.

Latency is deliberately not computed from the pose's ``t``: that is on the
signal processor's clock, which this host does not share. The monitor shows
the age of the latest pose and the jitter of the arrival intervals instead;
see `wmps_acq.client.live_view`.

``--once`` prints one screen as soon as a pose has arrived (waiting
`ONCE_DEFAULT_S` at most, or ``--seconds``); ``--seconds N`` stops after N
seconds. Either ends with exit status 1 when no pose arrived
(a quick check that a service is publishing).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import select
import shutil
import sys
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

from wmps_acq.commands._output import discard_stdout

if TYPE_CHECKING:
    from wmps_acq.client import WmpsClient
    from wmps_acq.client.live_view import LiveView

HELP = "show live poses, rates, visibility and health of a running service"

#: Cursor home + clear to end of screen: one redraw without flicker or scrollback spam.
REDRAW = "\x1b[H\x1b[J"

#: Exit status when --once/--seconds saw no pose.
EXIT_NO_POSE = 1

#: How long --once waits for a first pose when --seconds is not given (s).
ONCE_DEFAULT_S = 10.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", help="service configuration: broker settings and receivers")
    parser.add_argument("--host", help="broker host (default: config, else 127.0.0.1)")
    parser.add_argument("--port", type=int, help="broker port (default: config, else 1883)")
    parser.add_argument("--topic-prefix", help="topic prefix (default: config, else wmps)")
    parser.add_argument("--refresh", type=float, default=0.5, help="seconds between redraws")
    parser.add_argument(
        "--window", type=float, default=5.0, help="seconds of history for rate and visibility"
    )
    parser.add_argument(
        "--once", action="store_true",
        help=f"print once a pose has arrived (wait at most {ONCE_DEFAULT_S:g} s, or --seconds)",
    )
    parser.add_argument("--seconds", type=float, help="stop after this many seconds")


def run(args: argparse.Namespace) -> int:
    client, view = build(args)
    tty = sys.stdout.isatty()
    seconds = args.seconds if args.seconds is not None else (ONCE_DEFAULT_S if args.once else None)
    reader_left = False

    def left() -> None:
        nonlocal reader_left
        reader_left = True

    def output_gone() -> bool:
        if not reader_left and _stdout_gone():
            left()
        return reader_left

    seen = asyncio.run(
        watch(
            client,
            view,
            _writer(left),
            tty=tty,
            refresh_s=args.refresh,
            seconds=seconds,
            once=args.once,
            output_gone=output_gone,
        )
    )
    if reader_left:
        return 0  # the reader's choice, not a failure (nor "no pose": it did not wait)
    if not seen and seconds is not None:
        print("wmps-acq monitor: no pose received", file=sys.stderr)
        return EXIT_NO_POSE
    return 0


def _writer(on_broken_pipe: Callable[[], None]) -> Callable[[str], None]:
    def write(text: str) -> None:
        try:
            sys.stdout.write(text)
            sys.stdout.flush()
        except BrokenPipeError:  # the reader is gone (`wmps-acq monitor | head`)
            discard_stdout()
            on_broken_pipe()
            raise

    return write


def _stdout_gone() -> bool:
    """True once stdout is a pipe whose reader closed it (`wmps-acq monitor | head -1`).

    Line mode writes only when something changed, so with a quiet stream no write
    would ever meet the BrokenPipeError that ends the monitor: the pipe is polled at
    each refresh instead. Only errors and hang-ups are asked for (events 0), which a
    terminal or a file never reports while usable.
    """
    if not hasattr(select, "poll"):
        return False  # no poll (Windows): the next write's BrokenPipeError ends it
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):
        return False
    poller = select.poll()
    poller.register(fd, 0)
    if any(events & (select.POLLERR | select.POLLHUP) for _, events in poller.poll(0)):
        discard_stdout()  # nothing may be written there any more, not even at exit
        return True
    return False


def build(args: argparse.Namespace) -> tuple[WmpsClient, LiveView]:
    """The client and view the arguments (and the configuration file) ask for."""
    from wmps_acq.client import WmpsClient
    from wmps_acq.client.live_view import LiveView
    from wmps_acq.config import load_config
    from wmps_acq.errors import ConfigError
    from wmps_acq.publish import tls_context

    for option, value in (
        ("--refresh", args.refresh),
        ("--window", args.window),
        ("--seconds", args.seconds),
    ):
        # `not value > 0` rather than `value <= 0`: NaN compares false either way, and
        # --seconds nan never ended, --window nan never forgot an arrival.
        if value is not None and not (math.isfinite(value) and value > 0):
            msg = f"{option} must be a positive number of seconds, got {value}"
            raise ConfigError(msg)
    expected: dict[str, list[str]] = {}
    settings: dict[str, object] = {"host": "127.0.0.1", "port": 1883, "topic_prefix": "wmps"}
    tls = None
    auth: tuple[str | None, str | None] = (None, None)
    if args.config:
        config = load_config(args.config, require_extrinsics=False)
        m = config.mqtt
        settings = {"host": m.host, "port": m.port, "topic_prefix": m.topic_prefix}
        tls = tls_context(m)
        auth = (m.username, m.password.get_secret_value() if m.password else None)
        expected = {
            o.name: [f"{r.processor}:{r.channel}" for r in o.receivers] for o in config.objects
        }
    for key in ("host", "port", "topic_prefix"):
        if getattr(args, key) is not None:
            settings[key] = getattr(args, key)
    try:
        client = WmpsClient(
            str(settings["host"]),
            int(str(settings["port"])),
            topic_prefix=str(settings["topic_prefix"]),
            username=auth[0],
            password=auth[1],
            tls=tls,
            kinds=("pose", "point", "status", "health"),
        )
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    return client, LiveView(window_s=args.window, expected_receivers=expected)


async def watch(
    client: WmpsClient,
    view: LiveView,
    write: Callable[[str], None],
    *,
    tty: bool,
    refresh_s: float,
    seconds: float | None = None,
    once: bool = False,
    output_gone: Callable[[], bool] | None = None,
) -> bool:
    """Feed the view from the client and write a frame every `refresh_s`.

    Returns whether any pose arrived. Ends after `seconds` (if given), after
    the first frame with a pose when `once`, when `write` raises BrokenPipeError
    or `output_gone` (asked at each refresh) is true (the reader of a pipe went
    away), or when cancelled (Ctrl-C).
    """
    from wmps_acq.client.live_view import render_lines, render_screen, state_line

    first_pose = asyncio.Event()
    title = f"wmps-acq monitor  {client.host}:{client.port}  prefix {client.parser.topics.prefix}"

    async def consume() -> None:
        async for delivery in client.deliveries():
            view.update(delivery)
            if view.has_pose:
                first_pose.set()

    printed: tuple[int, frozenset[str]] = (-1, frozenset())
    state = ""

    def frame() -> None:
        nonlocal printed, state
        view.connected, view.client_stats = client.connected, client.stats
        now = time.monotonic()
        if tty:
            write(REDRAW + render_screen(view, now, title, shutil.get_terminal_size()))
            return
        # A log gets lines only when something changed: state, new messages, or which
        # streams are stale (a stream that stopped would otherwise never show it).
        if (new_state := "# " + state_line(view)) != state:
            state = new_state
            write(state + "\n")
        if (shown := (client.stats.delivered, view.stale(now))) != printed:
            printed = shown
            write("".join(line + "\n" for line in render_lines(view, now)))

    loop = asyncio.get_running_loop()
    deadline = None if seconds is None else loop.time() + seconds
    async with client, asyncio.TaskGroup() as tg:
        consumer = tg.create_task(consume())
        while True:
            wait_s = refresh_s if deadline is None else min(refresh_s, deadline - loop.time())
            if once:  # wake as soon as a pose is there
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(max(wait_s, 0.0)):
                        await first_pose.wait()
            else:
                await asyncio.sleep(max(wait_s, 0.0))  # the redraw interval
            if output_gone is not None and output_gone():
                break  # as for BrokenPipeError below, without waiting for a write
            if view.has_pose or not once:
                try:
                    frame()
                except BrokenPipeError:
                    break  # nobody reads the output any more: a normal end, no traceback
            if (once and view.has_pose) or (deadline is not None and loop.time() >= deadline):
                break
        consumer.cancel()
    return view.has_pose
