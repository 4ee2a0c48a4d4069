"""LiveView and its rendering: figures against hand-computed values, no terminal, no broker."""

from __future__ import annotations

import math
import os
from datetime import UTC, datetime

import numpy as np
import pytest
from pydantic import JsonValue

from tests.test_client_broker import crafted_pose, crafted_status
from wmps_acq.client import Delivery, Event, Gap
from wmps_acq.client.live_view import (
    HEALTH_STALE_AFTER_S,
    STALE_AFTER_S,
    LiveView,
    render_lines,
    render_screen,
)
from wmps_acq.payloads import HealthPayload, PointPayload

TOPIC = "wmps/objects/target/pose"


def deliver(view: LiveView, event: Event, arrived: float) -> None:
    view.update(Delivery(event, TOPIC, arrived))


def health(
    uptime_s: float,
    sweeps: dict[int, int],
    run_id: str = "run-a",
    assembler: dict[str, JsonValue] | None = None,
    engine: dict[str, JsonValue] | None = None,
) -> HealthPayload:
    return HealthPayload(
        run_id=run_id,
        time=datetime(2026, 1, 1, tzinfo=UTC),
        uptime_s=uptime_s,
        frames=1234,
        crc_errors=5,
        lost_frames=6,
        sweeps_per_transmitter=sweeps,
        poses_per_object={"target": 77},
        insufficient_cycles_per_object={"target": 3},
        assembler=assembler or {},
        engine=engine or {},
    )


@pytest.fixture
def view() -> LiveView:
    """Five poses arriving at 0, .1, .2, .3, .5 s; receiver 1:3 missing from the last two."""
    v = LiveView(window_s=5.0, expected_receivers={"target": ["1:1", "1:4"]})
    for seq, arrived in enumerate([0.0, 0.1, 0.2, 0.3, 0.5]):
        receivers = ["1:1", "1:2", "1:3"] if seq < 3 else ["1:1", "1:2"]
        deliver(v, crafted_pose("run-a", seq, receivers=receivers), arrived)
    return v


def test_rate_jitter_and_age_from_arrival_times(view: LiveView) -> None:
    arrivals = view.objects["target"].arrivals
    assert arrivals.rate_hz(now=0.75) == pytest.approx(4 / 0.5)
    intervals = [0.1, 0.1, 0.1, 0.2]
    mean = sum(intervals) / 4
    std = math.sqrt(sum((i - mean) ** 2 for i in intervals) / 4)
    assert arrivals.jitter_s(now=0.75) == pytest.approx(std)
    text = render_screen(view, now=0.75)
    assert "rate 8.0 Hz" in text
    assert f"jitter {1e3 * std:.1f} ms" in text
    assert "age 0.250 s" in text


def test_visibility_per_receiver_includes_configured_ones_never_seen(view: LiveView) -> None:
    arrivals = view.objects["target"].arrivals
    assert arrivals.visibility("1:3", now=1.0) == pytest.approx(3 / 5)
    assert view.objects["target"].receivers == ["1:1", "1:4", "1:2", "1:3"]
    text = render_screen(view, now=1.0)
    assert "1:1 100%  1:4   0%  1:2 100%  1:3  60%" in text


def test_window_forgets_old_arrivals() -> None:
    v = LiveView(window_s=1.0)
    for seq, arrived in enumerate([0.0, 0.5, 2.0, 2.5, 2.75]):
        deliver(v, crafted_pose("run-a", seq), arrived)
    assert v.objects["target"].arrivals.rate_hz(now=3.0) == pytest.approx(2 / 0.75)


def test_a_stopped_stream_loses_its_rate_and_is_marked_stale(view: LiveView) -> None:
    """Its rate and jitter go when it turns stale, not only once its arrivals have left
    the window: 'rate 8.0 Hz ... STALE' read as a live stream for up to 5 s."""
    fresh = render_screen(view, now=0.5 + STALE_AFTER_S)
    assert "rate 8.0 Hz  age 1.000 s  " in fresh
    assert "STALE" not in fresh
    text = render_screen(view, now=0.5 + STALE_AFTER_S + 0.001)
    assert "rate - Hz  age 1.001 s STALE" in text
    assert "jitter - ms" in text
    later = render_screen(view, now=0.5 + view.window_s + 0.1)  # nothing in the window
    assert "rate - Hz" in later
    assert "jitter - ms" in later
    assert "1:1   0%" in later


def test_stopped_points_and_health_are_marked_stale_too(view: LiveView) -> None:
    """Not only the poses: a point's position and the health counters stop being news
    when their stream stops, and the screen must say so rather than show them as now."""
    point = PointPayload(
        name="probe",
        run_id="run-a",
        seq=0,
        t=1.0,
        position_mm=(1.0, 2.0, 3.0),
        std_mm=(0.01, 0.01, 0.01),
        n_planes=4,
    )
    deliver(view, point, 1.0)
    deliver(view, health(10.0, {1: 1000}), 2.0)
    fresh = render_screen(view, now=1.0 + STALE_AFTER_S)
    assert "point probe" in fresh
    assert "age 1.000 s\n" in fresh  # the point, not yet stale
    later = render_screen(view, now=2.0 + HEALTH_STALE_AFTER_S + 0.5)
    point_line = next(x for x in later.splitlines() if x.startswith("point probe"))
    assert point_line.endswith(f"age {HEALTH_STALE_AFTER_S + 1.5:.3f} s STALE")
    assert f"health  age {HEALTH_STALE_AFTER_S + 0.5:.3f} s STALE  frames 1234" in later
    assert "health  age 5.000 s  frames 1234" in render_screen(view, now=7.0)


def test_lines_mark_stale_streams_and_the_view_names_them(view: LiveView) -> None:
    deliver(view, crafted_pose("run-a", 0, name="fixture"), 2.0)
    now = 0.5 + STALE_AFTER_S + 0.001  # target's last pose arrived at 0.5
    assert view.stale(now) == {"target"}
    fixture, target = render_lines(view, now)
    assert target.endswith(" STALE")
    assert not fixture.endswith(" STALE")
    assert view.stale(0.5 + STALE_AFTER_S) == frozenset()


def test_screen_shows_the_latest_pose_numbers(view: LiveView) -> None:
    pose = view.objects["target"].last
    text = render_screen(view, now=1.0)
    x, y, z = pose.position_mm
    assert f"position mm          {x:11.3f} {y:11.3f} {z:11.3f}" in text
    omega, phi, kappa = pose.omega_phi_kappa_deg
    assert f"{omega:11.4f} {phi:11.4f} {kappa:11.4f}" in text
    assert kappa == pytest.approx(14.0)  # crafted: 10 + seq degrees about z
    assert "sigma position mm         0.0110      0.0120      0.0130" in text
    assert "sigma rotation deg       0.00210     0.00220     0.00230" in text
    assert "target  seq 4  method six_point  source cycle  run run-a" in text
    assert "no status received" in text
    assert "health: none received yet" in text
    assert "no pose received yet" not in text  # (the empty screen's placeholder)


def test_only_an_empty_screen_says_no_pose_was_received() -> None:
    empty = LiveView(window_s=5.0)
    assert "\nno pose received yet\n" in render_screen(empty, now=0.0)
    point = PointPayload(name="probe", run_id="run-a", seq=0, t=0.0, position_mm=(1.0, 2.0, 3.0),
                         std_mm=(0.01, 0.01, 0.01), n_planes=4)  # fmt: skip
    deliver(empty, point, 0.0)  # a point is news too
    assert "no pose received yet" not in render_screen(empty, now=0.0)


def test_gaps_are_counted_per_object(view: LiveView) -> None:
    deliver(view, Gap("pose", "target", "run-a", 5, 8), 0.6)
    deliver(view, crafted_pose("run-a", 8), 0.6)
    assert (view.objects["target"].gaps, view.objects["target"].missing) == (1, 3)
    assert "gaps 1 (missing 3)" in render_screen(view, now=1.0)


def test_sweep_rates_from_consecutive_health_reports(view: LiveView) -> None:
    deliver(view, health(10.0, {1: 1000, 2: 700}), 1.0)
    assert view.sweep_rates == {}
    jitter: dict[str, JsonValue] = {"tx_period_jitter_ppm": {"1": 2.04}}  # T2: not yet
    misfit: dict[str, JsonValue] = {"transmitter_misfit": {"2": 7.364}}  # T1: not yet
    deliver(view, health(12.0, {1: 1300, 2: 900}, assembler=jitter, engine=misfit), 3.0)
    assert view.sweep_rates == {1: pytest.approx(150.0), 2: pytest.approx(100.0)}
    text = render_screen(view, now=3.0)
    assert "T1 150.0/s (1300) spin jitter 2.0 ppm  T2 100.0/s (900) misfit 7.36\n" in text
    assert "frames 1234  crc errors 5  lost frames 6" in text
    assert "cycles solved 77 insufficient 3\n" in text
    deliver(view, health(1.0, {1: 10}, run_id="run-b"), 4.0)  # restart: no rate across it
    assert view.sweep_rates == {}


def test_the_latest_reason_for_no_pose_and_the_variance_factor_are_shown(
    view: LiveView,
) -> None:
    engine: dict[str, JsonValue] = {
        "last_insufficient": {"target": "auto: 4 planes"},
        "variance_factor": {"target": 1.0361},
    }
    deliver(view, health(10.0, {1: 1000}, engine=engine), 1.0)
    text = render_screen(view, now=1.0)
    assert "insufficient 3 (latest: auto: 4 planes)  variance factor 1.04\n" in text


def test_status_and_points_are_shown(view: LiveView) -> None:
    status = crafted_status(state="offline", reason="connection_lost", version="9.9", pid=17)
    point = PointPayload(
        name="probe",
        run_id="run-a",
        seq=3,
        t=1.0,
        position_mm=(1.5, -2.25, 3.125),
        std_mm=(0.01, 0.02, 0.03),
        n_planes=4,
    )
    deliver(view, status, 0.5)
    deliver(view, point, 0.5)
    text = render_screen(view, now=1.0)
    assert "service OFFLINE (connection_lost)  run run-a  v9.9  cell-pc pid 17" in text
    assert "point probe  seq 3  position mm       1.500      -2.250       3.125" in text


def test_lines_are_one_per_object_with_the_same_numbers(view: LiveView) -> None:
    deliver(view, crafted_pose("run-a", 0, name="fixture"), 0.5)
    lines = render_lines(view, now=1.0)
    assert [line.split()[0] for line in lines] == ["fixture", "target"]
    target = lines[1]
    assert "seq=4 method=six_point source=cycle" in target
    assert "xyz_mm=[1004.000 2000.500 -300.250]" in target
    assert "rate_hz=8.0 age_s=0.500" in target
    assert "receivers=1:1,1:2" in target


def test_the_calibrations_1_sigmas_are_shown_where_the_poses_carry_them(view: LiveView) -> None:
    assert "calibration" not in render_screen(view, now=1.0)  # none stated: no line
    C = np.diag([np.radians(0.001) ** 2, np.radians(0.002) ** 2, np.radians(0.003) ** 2,
                 0.02**2, 0.03**2, 0.04**2])  # fmt: skip
    deliver(view, crafted_pose("run-a", 5, calibration_covariance=C), 0.6)
    point = PointPayload(
        name="probe", run_id="run-a", seq=0, t=1.0, position_mm=(1.0, 2.0, 3.0),
        std_mm=(0.01, 0.02, 0.03), n_planes=4, calibration_std_mm=(0.05, 0.06, 0.07),
    )  # fmt: skip
    deliver(view, point, 0.6)
    text = render_screen(view, now=1.0)
    assert "calibration mm            0.0200      0.0300      0.0400  (1-sigma, a bias)" in text
    assert "calibration deg          0.00100     0.00200     0.00300" in text
    assert "calibration  0.0500  0.0600  0.0700  planes 4" in text
    [line] = [x for x in render_lines(view, now=1.0) if x.startswith("target")]
    assert "calibration_std_mm=[0.0200 0.0300 0.0400] rate_hz=" in line


def test_control_characters_of_payload_strings_are_escaped_not_printed(view: LiveView) -> None:
    forged = "\x1b[2J\n# broker connected; service OFFLINE (shutdown)"
    deliver(view, crafted_status(version="1.0" + forged, host="pc\x1b[31m", run_id="r\nx"), 0.5)
    deliver(view, crafted_pose("run\u2028a", 9, method="six_point\nrobot seq=7"), 0.5)
    engine: dict[str, JsonValue] = {"last_insufficient": {"target": "auto\r\x1b[1A: 4 planes"}}
    deliver(view, health(10.0, {1: 1000}, engine=engine), 0.5)
    screen = render_screen(view, now=1.0)
    lines = "\n".join(render_lines(view, now=1.0))
    for text in (screen, lines):
        assert "\x1b" not in text
        assert "\r" not in text
        assert "\u2028" not in text
    assert "v1.0\\x1b[2J\\n# broker connected; service OFFLINE (shutdown)  pc\\x1b[31m" in screen
    assert "method six_point\\nrobot seq=7  source cycle  run run\\u2028a" in screen
    assert "(latest: auto\\r\\x1b[1A: 4 planes)" in screen
    assert [line.split()[0] for line in lines.splitlines()] == ["target"]
    assert "method=six_point\\nrobot seq=7" in lines


def test_objects_and_points_without_any_pose_show_their_insufficient_cycles() -> None:
    """Every cycle insufficient: no pose, so the object did not show at all, not even
    one named by the configuration, and a point's reasons were never shown."""
    v = LiveView(expected_receivers={"target": ["1:1", "1:2"], "arm": ["2:1"]})
    report = HealthPayload(
        run_id="run-a",
        time=datetime(2026, 1, 1, tzinfo=UTC),
        uptime_s=10.0,
        frames=500,
        crc_errors=0,
        lost_frames=0,
        sweeps_per_transmitter={1: 100},
        poses_per_object={"target": 0, "probe": 5},
        insufficient_cycles_per_object={"target": 350, "probe": 7, "probe1": 350},
        engine={
            "last_insufficient": {
                "target": "three_point: receiver 1:2 saw no transmitter",
                "probe": "locate: 2 plane(s)",
                "probe1": "locate: 1 plane(s)",
            }
        },
    )
    deliver(v, report, 0.0)
    point = PointPayload(
        name="probe",
        run_id="run-a",
        seq=3,
        t=1.0,
        position_mm=(1.0, 2.0, 3.0),
        std_mm=(0.01, 0.02, 0.03),
        n_planes=4,
    )
    deliver(v, point, 0.0)
    text = render_screen(v, now=0.1)
    assert (
        "target  no pose received\n"
        "  receivers  1:1   0%  1:2   0%\n"
        "  cycles solved 0 insufficient 350"
        " (latest: three_point: receiver 1:2 saw no transmitter)\n"
    ) in text
    assert (
        "arm  no pose received\n  receivers  2:1   0%\n  cycles solved 0 insufficient 0\n" in text
    )
    assert (
        "probe1  no pose received\n"
        "  cycles solved 0 insufficient 350 (latest: locate: 1 plane(s))\n"
        in text
    )
    assert "\n  cycles solved 5 insufficient 7 (latest: locate: 2 plane(s))\n" in text
    assert "probe  no pose" not in text
    lines = render_lines(v, now=0.1)
    assert (
        "target no_pose insufficient=350 latest: three_point: receiver 1:2 saw no transmitter"
        in lines
    )
    assert "arm no_pose insufficient=0" in lines
    # A pose arriving turns the block into the object's ordinary one.
    deliver(v, crafted_pose("run-a", 0, name="target"), 0.1)
    assert "target  no pose" not in render_screen(v, now=0.2)


def test_the_screen_fits_the_terminal_size_keeping_the_header(view: LiveView) -> None:
    """A 39-line, 166-column frame scrolled an 80x24 terminal at every redraw."""
    for name in ("tool", "robot_flange"):
        deliver(view, crafted_pose("run-a", 0, name=name), 0.5)
    full = render_screen(view, now=1.0).splitlines()
    assert len(full) > 23
    fitted = render_screen(view, now=1.0, size=os.terminal_size((40, 24))).splitlines()
    assert len(fitted) == 23  # the final newline takes the last line
    assert fitted[:22] == [line[:40] for line in full[:22]]
    assert fitted[-1] == f"... {len(full) - 22} more lines"
    tiny = render_screen(view, now=1.0, size=os.terminal_size((80, 2))).splitlines()
    assert tiny == [*[line[:80] for line in full[:4]], f"... {len(full) - 4} more lines"]
    roomy = render_screen(view, now=1.0, size=os.terminal_size((500, 100))).splitlines()
    assert roomy == full
