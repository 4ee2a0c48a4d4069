"""What `wmps-acq monitor` shows, as state updated from deliveries and pure rendering.

No I/O here: `LiveView.update` folds one `Delivery` into the state, and
`render_screen` / `render_lines` turn the state into text at a given instant,
so the display is testable without a terminal or a broker.

Why there is no "latency" column computed from the pose: a pose's ``t`` is on
the signal processor's clock (ticks / tick_hz), which this host does not
share, so ``now - t`` means nothing. What the monitor can measure is on its own
clock: the **age** of the latest pose (time since it arrived here; a stalled
stream shows as a growing age), the **rate** (poses per second over a sliding
window of arrival times) and the **jitter** (standard deviation of the
intervals between arrivals in that window; bunching after a network or broker
hiccup shows here).

Visibility: a pose lists the receivers whose planes it used (``receivers``),
so the monitor shows, per object, how often each receiver took part over the
window, and from ``planes_per_receiver`` which transmitters each receiver saw
in the latest pose (T1:2 = both fans of transmitter 1, T1:1 = one fan). Per
transmitter it also shows the sweep rate from the health counters, and the
spin's revolution-to-revolution period jitter the service measured.
"""

from __future__ import annotations

import itertools
import math
import os
import unicodedata
from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

from pydantic import JsonValue

from wmps_acq.client.decoder import ClientStats
from wmps_acq.client.sequence import Gap
from wmps_acq.client.subscriber import Delivery
from wmps_acq.payloads import HealthPayload, PointPayload, PosePayload, StatusPayload

#: Sliding window of the rate, jitter and visibility figures (s).
DEFAULT_WINDOW_S = 5.0

#: Age of an object's latest pose (or a point's position) above which it is marked
#: STALE (s): far more than any cycle period, so only a stopped or stalled stream trips it.
STALE_AFTER_S = 1.0

#: Age of the latest health report above which it is marked STALE (s): twice the
#: longest interval the contract allows (5 s), so a late report does not trip it.
HEALTH_STALE_AFTER_S = 10.0


@dataclass(slots=True)
class _Arrivals:
    """Arrival instants (s, monotonic) of the last window, with the receivers used.

    Every figure is taken over the window ending at the instant asked for, and a
    stream whose newest message is older than `STALE_AFTER_S` has no rate and no
    jitter: it stopped, and its last rate (kept until the window empties) read as live.
    """

    window_s: float
    times: deque[float] = field(default_factory=deque)
    receivers: deque[tuple[str, ...]] = field(default_factory=deque)

    def add(self, arrived: float, receivers: tuple[str, ...] = ()) -> None:
        self.times.append(arrived)
        self.receivers.append(receivers)
        while self.times and self.times[0] < arrived - self.window_s:
            self.times.popleft()
            self.receivers.popleft()

    def _recent(self, now: float) -> list[float]:
        if not self.times or _is_stale(self.times[-1], now):
            return []
        return [t for t in self.times if t >= now - self.window_s]

    def rate_hz(self, now: float) -> float | None:
        """Messages per second in the window ending at `now` (None with fewer than 2)."""
        t = self._recent(now)
        if len(t) < 2 or t[-1] <= t[0]:
            return None
        return (len(t) - 1) / (t[-1] - t[0])

    def jitter_s(self, now: float) -> float | None:
        """Standard deviation of the inter-arrival intervals (None with fewer than 3)."""
        t = self._recent(now)
        if len(t) < 3:
            return None
        gaps = [b - a for a, b in itertools.pairwise(t)]
        mean = sum(gaps) / len(gaps)
        return math.sqrt(sum((g - mean) ** 2 for g in gaps) / len(gaps))

    def visibility(self, receiver: str, now: float) -> float:
        """Share of the window's messages that used `receiver` (0..1)."""
        used = [
            r for t, r in zip(self.times, self.receivers, strict=True) if t >= now - self.window_s
        ]
        if not used:
            return 0.0
        return sum(receiver in r for r in used) / len(used)


@dataclass(slots=True)
class ObjectState:
    """One object's latest pose and its figures; `receivers` = configured + ever seen."""

    last: PosePayload
    arrived: float
    arrivals: _Arrivals
    receivers: list[str]
    gaps: int = 0
    missing: int = 0


@dataclass(slots=True)
class PointState:
    """One point's latest position and its arrivals."""

    last: PointPayload
    arrived: float
    arrivals: _Arrivals


class LiveView:
    """The monitor's state: per object and point, the latest status and health.

    ``expected_receivers`` (object -> "processor:channel" list, e.g. from the
    service configuration) makes a receiver that is never seen show as 0 %
    rather than not at all.
    """

    def __init__(
        self,
        *,
        window_s: float = DEFAULT_WINDOW_S,
        expected_receivers: Mapping[str, Iterable[str]] | None = None,
    ) -> None:
        self.window_s = window_s
        self.expected = {k: list(v) for k, v in (expected_receivers or {}).items()}
        self.objects: dict[str, ObjectState] = {}
        self.points: dict[str, PointState] = {}
        self.status: StatusPayload | None = None
        self.health: HealthPayload | None = None
        self.health_arrived = 0.0
        self.sweep_rates: dict[int, float] = {}
        self.connected = False
        self.client_stats = ClientStats()

    def update(self, delivery: Delivery) -> None:
        """Fold one delivery into the state."""
        event, arrived = delivery.event, delivery.arrived
        if isinstance(event, PosePayload):
            self._pose(event, arrived)
        elif isinstance(event, PointPayload):
            state = self.points.get(event.name)
            if state is None:
                state = self.points[event.name] = PointState(event, arrived, self._arrivals())
            state.last, state.arrived = event, arrived
            state.arrivals.add(arrived)
        elif isinstance(event, Gap) and event.kind == "pose" and event.name in self.objects:
            self.objects[event.name].gaps += 1
            self.objects[event.name].missing += event.missing
        elif isinstance(event, StatusPayload):
            self.status = event
        elif isinstance(event, HealthPayload):
            self._health(event)
            self.health_arrived = arrived

    def _arrivals(self) -> _Arrivals:
        return _Arrivals(self.window_s)

    def _pose(self, pose: PosePayload, arrived: float) -> None:
        state = self.objects.get(pose.object)
        if state is None:
            receivers = list(self.expected.get(pose.object, ()))
            state = ObjectState(pose, arrived, self._arrivals(), receivers)
            self.objects[pose.object] = state
        state.last, state.arrived = pose, arrived
        state.arrivals.add(arrived, pose.receivers)
        state.receivers += [r for r in pose.receivers if r not in state.receivers]

    def _health(self, health: HealthPayload) -> None:
        previous, self.health = self.health, health
        if previous is None or previous.run_id != health.run_id:
            self.sweep_rates = {}
            return
        dt = health.uptime_s - previous.uptime_s
        if dt > 0:
            self.sweep_rates = {
                tx: (n - previous.sweeps_per_transmitter.get(tx, 0)) / dt
                for tx, n in health.sweeps_per_transmitter.items()
            }

    @property
    def has_pose(self) -> bool:
        """True once any pose has arrived."""
        return bool(self.objects)

    def stale(self, now: float) -> frozenset[str]:
        """Names of the objects and points whose latest message is older than STALE_AFTER_S.

        Line mode prints when this changes, so that a log shows a stream that stopped
        (no new message would ever print its line again).
        """
        states: list[tuple[str, ObjectState | PointState]] = [
            *self.objects.items(),
            *self.points.items(),
        ]
        return frozenset(name for name, state in states if _is_stale(state.arrived, now))


#: Unicode categories shown escaped: controls (ESC, newline, ...), format characters
#: (bidirectional overrides, zero widths) and the line and paragraph separators.
_UNSAFE_CATEGORIES = frozenset({"Cc", "Cf", "Zl", "Zp"})


def _s(value: object) -> str:
    """`value` as text safe to print: control characters escaped as ``\\x1b``, ``\\n``...

    Every string taken from a payload goes through here before display: a payload is
    anyone's to publish, and one with a newline or an escape sequence must not fake
    a monitor line or drive the terminal.
    """
    text = str(value)
    if not any(unicodedata.category(c) in _UNSAFE_CATEGORIES for c in text):
        return text
    return "".join(
        repr(c)[1:-1] if unicodedata.category(c) in _UNSAFE_CATEGORIES else c for c in text
    )


def _f(values: Iterable[float], digits: int, width: int) -> str:
    return " ".join(f"{v:{width}.{digits}f}" for v in values)


def _opt(value: float | None, fmt: str, scale: float = 1.0) -> str:
    return "-" if value is None else format(value * scale, fmt)


def _is_stale(arrived: float, now: float, after_s: float = STALE_AFTER_S) -> bool:
    return now - arrived > after_s


def _age(arrived: float, now: float, after_s: float = STALE_AFTER_S) -> str:
    """The age of a message and, past `after_s`, the STALE mark."""
    return f"{now - arrived:.3f} s" + (" STALE" if _is_stale(arrived, now, after_s) else "")


def state_line(view: LiveView) -> str:
    """Broker connection and service state in one line (line mode prints it on change)."""
    broker = f"broker {'connected' if view.connected else 'DISCONNECTED'}"
    st = view.status
    if st is None:
        return f"{broker}; service: no status received"
    return (
        f"{broker}; service {st.state.upper()} ({st.reason})  run {_s(st.run_id)}  "
        f"v{_s(st.version)}  {_s(st.host)} pid {st.pid}  started {st.started:%Y-%m-%d %H:%M:%S %Z}"
    )


def _header(view: LiveView) -> list[str]:
    s = view.client_stats
    uptime = f"  up {view.health.uptime_s:.0f} s" if view.health else ""
    return [
        state_line(view) + uptime,
        f"received {s.received}  duplicates dropped {s.duplicates}  gaps {s.gaps} "
        f"(missing {s.missing})  invalid {s.invalid}  queue overflow {s.overflow}",
    ]


def _object_block(name: str, o: ObjectState, now: float, health: HealthPayload | None) -> list[str]:
    p, a = o.last, o.arrivals
    visibility = "  ".join(f"{_s(r)} {100.0 * a.visibility(r, now):3.0f}%" for r in o.receivers)
    lines = [
        f"{_s(name)}  seq {p.seq}  method {_s(p.method)}  source {p.source}  "
        f"run {_s(p.run_id)}",
        f"  position mm          {_f(p.position_mm, 3, 11)}",
        f"  omega/phi/kappa deg  {_f(p.omega_phi_kappa_deg, 4, 11)}",
        f"  sigma position mm    {_f(p.std_position_mm, 4, 11)}",
        f"  sigma rotation deg   {_f(p.std_rotation_deg, 5, 11)}",
        *_calibration_lines(p),
        f"  rate {_opt(a.rate_hz(now), '.1f')} Hz  age {_age(o.arrived, now)}  "
        f"jitter {_opt(a.jitter_s(now), '.1f', 1e3)} ms  gaps {o.gaps} (missing {o.missing})",
        f"  planes {p.n_planes}  rms {p.rms_residual_mm:.4f} mm  t {p.t:.3f} s (processor clock)",
        f"  receivers  {visibility}",
    ]
    if p.planes_per_receiver:
        seen = "  ".join(
            f"{_s(r)} " + ",".join(f"T{_s(tx)}:{n}" for tx, n in per_tx.items())
            for r, per_tx in p.planes_per_receiver.items()
        )
        lines.append(f"  planes per receiver and transmitter (latest)  {seen}")
    return lines + _cycles_lines(name, health)


def _cycles_lines(name: str, health: HealthPayload | None) -> list[str]:
    """The health's solved and insufficient cycles of `name`, with the latest reason."""
    if health is None:
        return []
    reason = _engine_value(health, "last_insufficient", name)
    factor = _engine_value(health, "variance_factor", name)
    return [
        f"  cycles solved {health.poses_per_object.get(name, 0)}"
        f" insufficient {health.insufficient_cycles_per_object.get(name, 0)}"
        + (f" (latest: {_s(reason)})" if isinstance(reason, str) else "")
        + (f"  variance factor {factor:.2f}" if isinstance(factor, float) else "")
    ]


def _no_pose_block(name: str, view: LiveView) -> list[str]:
    """An object (or a point) known from the configuration or the health, never seen."""
    receivers = "  ".join(f"{_s(r)}   0%" for r in view.expected.get(name, ()))
    return [
        f"{_s(name)}  no pose received",
        *([f"  receivers  {receivers}"] if receivers else []),
        *_cycles_lines(name, view.health),
    ]


def _unseen(view: LiveView) -> list[str]:
    """Names expected (configuration) or counted (health) without a pose or position.

    An object whose every cycle is insufficient publishes nothing: without this it
    would not show at all, though the health says how often and why it failed.
    """
    named = set(view.expected)
    if view.health is not None:
        named |= set(view.health.poses_per_object)
        named |= set(view.health.insufficient_cycles_per_object)
    return sorted(named - set(view.objects) - set(view.points))


def _calibration_lines(p: PosePayload) -> list[str]:
    """The calibration's 1-sigmas of a pose, where its calibration states them."""
    if p.calibration_std_position_mm is None or p.calibration_std_rotation_deg is None:
        return []
    return [
        f"  calibration mm       {_f(p.calibration_std_position_mm, 4, 11)}  (1-sigma, a bias)",
        f"  calibration deg      {_f(p.calibration_std_rotation_deg, 5, 11)}",
    ]


def _engine_value(health: HealthPayload, key: str, name: str) -> JsonValue:
    """``health.engine[key][name]``, None where the report has none."""
    per_name = health.engine.get(key)
    return per_name.get(name) if isinstance(per_name, dict) else None


def _point_line(name: str, pt: PointState, now: float) -> str:
    p = pt.last
    stated = p.calibration_std_mm
    return (
        f"point {_s(name)}  seq {p.seq}  position mm {_f(p.position_mm, 3, 11)}  "
        f"sigma mm {_f(p.std_mm, 4, 7)}  "
        + ("" if stated is None else f"calibration {_f(stated, 4, 7)}  ")
        + f"planes {p.n_planes}  "
        f"rate {_opt(pt.arrivals.rate_hz(now), '.1f')} Hz  age {_age(pt.arrived, now)}"
    )


def _health_lines(view: LiveView, now: float) -> list[str]:
    h = view.health
    if h is None:
        return ["health: none received yet"]
    jitter = h.assembler.get("tx_period_jitter_ppm")
    jitter_ppm = jitter if isinstance(jitter, dict) else {}
    sweeps = "  ".join(
        f"T{tx} {_opt(view.sweep_rates.get(tx), '.1f')}/s ({n})"
        + (f" spin jitter {j:.1f} ppm" if isinstance(j := jitter_ppm.get(str(tx)), float) else "")
        + (f" misfit {fit:.2f}"
           if isinstance(fit := _engine_value(h, "transmitter_misfit", str(tx)), float) else "")
        for tx, n in sorted(h.sweeps_per_transmitter.items())
    )
    lines = [
        f"transmitters  sweeps per second (total): {sweeps or 'none'}",
        f"health  age {_age(view.health_arrived, now, HEALTH_STALE_AFTER_S)}  "
        f"frames {h.frames}  crc errors {h.crc_errors}  lost frames {h.lost_frames}",
    ]
    if h.mqtt is not None:
        m = h.mqtt
        lines[-1] += (
            f"  publisher {'up' if m.connected else 'DOWN'} outbox {m.outbox_depth} "
            f"dropped {m.dropped} reconnects {m.reconnects}"
        )
    return lines


def render_screen(
    view: LiveView,
    now: float,
    title: str = "wmps-acq monitor",
    size: os.terminal_size | None = None,
) -> str:
    """The full-screen text (no escape codes) of the view at monotonic instant `now`.

    With the terminal's `size` the text fits it: lines are cut to its width, and
    below the header what does not fit in its height is left out with a
    "... N more lines" line (a frame taller than the screen would scroll, and the
    next redraw would start mid-frame).
    """
    lines = [title, *_header(view), ""]
    header = len(lines)
    if not view.objects and not view.points:
        lines.append("no pose received yet")
    for name in sorted(view.objects):
        lines += [*_object_block(name, view.objects[name], now, view.health), ""]
    for name in _unseen(view):
        lines += [*_no_pose_block(name, view), ""]
    for name in sorted(view.points):
        lines.append(_point_line(name, view.points[name], now))
        if view.health is not None and name in view.health.insufficient_cycles_per_object:
            lines += _cycles_lines(name, view.health)
    lines += _health_lines(view, now)
    if size is not None:
        lines = _fit(lines, header, size)
    return "\n".join(lines) + "\n"


def _fit(lines: list[str], header: int, size: os.terminal_size) -> list[str]:
    """`lines` cut to the width, and to the height less one (the last newline)."""
    width, height = max(size.columns, 1), max(size.lines - 1, header + 1)
    if len(lines) > height:
        keep = height - 1
        lines = [*lines[:keep], f"... {len(lines) - keep} more lines"]
    return [line[:width] for line in lines]


def render_lines(view: LiveView, now: float) -> list[str]:
    """One compact line per object and point, for output that is not a terminal."""
    out = []
    for name in sorted(view.objects):
        o = view.objects[name]
        p = o.last
        out.append(
            f"{_s(name)} seq={p.seq} method={_s(p.method)} source={p.source} "
            f"xyz_mm=[{_f(p.position_mm, 3, 0)}] opk_deg=[{_f(p.omega_phi_kappa_deg, 4, 0)}] "
            f"std_mm=[{_f(p.std_position_mm, 4, 0)}] std_deg=[{_f(p.std_rotation_deg, 5, 0)}] "
            + (
                ""
                if p.calibration_std_position_mm is None
                else f"calibration_std_mm=[{_f(p.calibration_std_position_mm, 4, 0)}] "
            )
            + f"rate_hz={_opt(o.arrivals.rate_hz(now), '.1f')} age_s={now - o.arrived:.3f} "
            f"jitter_ms={_opt(o.arrivals.jitter_s(now), '.1f', 1e3)} "
            f"receivers={_s(','.join(p.receivers))} gaps={o.gaps}"
            + (" STALE" if _is_stale(o.arrived, now) else "")
        )
    h = view.health
    for name in _unseen(view):
        reason = None if h is None else _engine_value(h, "last_insufficient", name)
        failed = None if h is None else h.insufficient_cycles_per_object.get(name, 0)
        out.append(
            f"{_s(name)} no_pose"
            + ("" if failed is None else f" insufficient={failed}")
            + (f" latest: {_s(reason)}" if isinstance(reason, str) else "")
        )
    out += [_point_line(name, view.points[name], now) for name in sorted(view.points)]
    return out
