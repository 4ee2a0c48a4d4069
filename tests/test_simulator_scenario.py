"""Scenario files (wmps-sim/1) and motion: shipped scenarios, validation, trajectories."""

from __future__ import annotations

import copy
import math
import re
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from simulator import Emulator, Scenario
from simulator.crossings import crossing_angle
from simulator.motion import build_trajectory
from simulator.scenario import ScaleBarMotion, WaypointMotion
from simulator.scene import Scene
from wmps_acq.errors import ConfigError

SCENARIOS = sorted((Path(__file__).resolve().parents[1] / "simulator" / "scenarios").glob("*.toml"))
SEED = next(p for p in SCENARIOS if p.stem == "liu2013")
BASE: dict[str, Any] = tomllib.loads(SEED.read_text())


def test_the_promised_scenarios_ship() -> None:
    assert {p.stem for p in SCENARIOS} >= {"liu2013", "moving-robot", "cell-occlusion", "scale-bar"}


@pytest.mark.parametrize("path", SCENARIOS, ids=lambda p: p.stem)
def test_shipped_scenario_loads_and_emits_sweeps(path: Path) -> None:
    scenario = Scenario.load(path)
    emu = Emulator(scenario)
    frames = [f for _, fs in emu.events(seconds=0.3) for f in fs]
    assert sum(1 for f in frames if f[3] == 0x10) > 10
    assert emu.stats.sweeps_sent > 10


def test_cell_scenario_has_64_receivers_and_4_transmitters() -> None:
    scenario = Scenario.load(next(p for p in SCENARIOS if p.stem == "cell-occlusion"))
    assert len(scenario.transmitters) == 4
    assert sum(len(o.receivers) for o in scenario.objects) == 64


def _variant(path: str, value: Any) -> dict[str, Any]:
    data = copy.deepcopy(BASE)
    node: Any = data
    keys = path.split(".")
    for key in keys[:-1]:
        node = node[int(key)] if key.isdigit() else node[key]
    last = keys[-1]
    if last.isdigit():
        node[int(last)] = value
    else:
        node[last] = value
    return data


@pytest.mark.parametrize(
    ("path", "value", "message"),
    [
        ("transmitters.0.rev_per_sec", 30.0, "transmitters[0].rev_per_sec"),
        ("transmitters.1.rev_per_s", 30.0, "duplicate transmitter rev_per_s"),
        ("transmitters.0.n1", [0.0, 1.0], "transmitters[0].n1"),
        ("processors.0.tick_hz", 0, "processors[0].tick_hz"),
        ("objects.0.receivers.1.channel", 1, "duplicate (processor, channel)"),
        ("objects.0.receivers.1.processor", 7, "undeclared processors [7]"),
        ("noise.outlier_probability", 1.5, "noise.outlier_probability"),
        ("objects.0.motion.type", "teleport", "objects[0].motion"),
        ("transmitters.0.range_mm", [5000.0, 100.0], "transmitters[0].range_mm"),
        ("obstacles.0.present_s", [[2.0, 1.0]], "obstacles[0].box.present_s[0]"),
        # what the emulator could not encode or compute (they ended in tracebacks, or
        # were accepted and made nothing seen)
        ("transmitters.0.rev_per_s", 0.02, "transmitters[0].rev_per_s = 0.02"),
        ("transmitters.0.rate_jitter", 2.0, "transmitters[0].rate_jitter"),
        ("processors.0.clock_drift_ppm", -1e6, "processors[0].clock_drift_ppm"),
        ("processors.0.clock_offset_s", 1e11, "processors[0]: Value error, clock_offset_s"),
        ("transmitters.0.delta_d_mm", float("nan"), "transmitters[0].delta_d_mm"),
        ("objects.0.receivers.2.position_mm", [0.0, math.inf, 0.0], "position_mm[1]"),
        # finite but absurd: the emulator's norms overflowed (numpy warnings, NaN crossings)
        ("objects.0.receivers.2.position_mm", [0.0, 1e308, 0.0], "position_mm[1]"),
        ("transmitters.0.translation_mm", [1e300, 0.0, 0.0], "translation_mm[0]"),
        ("transmitters.0.delta_d_mm", -1e300, "transmitters[0].delta_d_mm"),
        ("transmitters.0.n2", [0.0, 0.0, 0.0], "transmitters[0].n2"),
        ("objects.0.receivers.2.normal", [0.0, 0.0, 0.0], "the zero vector"),
    ],
)
def test_invalid_scenarios_name_the_key(path: str, value: Any, message: str) -> None:
    with pytest.raises(ConfigError, match=re.escape(message)):
        Scenario.from_dict(_variant(path, value), source="x.toml")


def test_limits_of_the_wire_format_are_accepted() -> None:
    """The period check refuses only what does not fit: 1 rev/s at 4 GHz ticks does."""
    data = _variant("transmitters.0.rev_per_s", 1.0)
    data["processors"][0]["tick_hz"] = 4_000_000_000
    data["processors"][0]["clock_drift_ppm"] = 0.0
    data["transmitters"][0]["rate_jitter"] = 0.0
    Scenario.from_dict(data)
    data["processors"][0]["clock_drift_ppm"] = 80_000.0  # 4.32e9 ticks a revolution
    with pytest.raises(ConfigError, match=re.escape("2^32 ticks of processor 1")):
        Scenario.from_dict(data)


def test_format_version_is_required() -> None:
    data = copy.deepcopy(BASE)
    data["format"] = "wmps-sim/2"
    with pytest.raises(ConfigError, match="format must be 'wmps-sim/1'"):
        Scenario.from_dict(data)


def test_scene_errors_not_rotation_and_too_short_move(tmp_path: Path) -> None:
    bad = _variant("transmitters.0.rotation", [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])
    with pytest.raises(ConfigError, match="not a rotation"):
        Scene(Scenario.from_dict(bad))
    fast = _variant("objects.0.motion.waypoints.1.move_s", 0.1)
    with pytest.raises(ConfigError, match="move_s"):
        Scene(Scenario.from_dict(fast))
    broken = tmp_path / "broken.toml"
    broken.write_text("format = ")
    with pytest.raises(ConfigError, match="TOML syntax"):
        Scenario.load(broken)


def test_moves_respect_limits_and_reach_their_waypoints() -> None:
    spec = WaypointMotion.model_validate(
        {
            "type": "waypoints",
            "start_s": 0.5,
            "max_speed_mm_s": 400.0,
            "max_accel_mm_s2": 900.0,
            "max_rate_deg_s": 20.0,
            "max_angular_accel_deg_s2": 50.0,
            "waypoints": [
                {"position_mm": [0.0, 0.0, 0.0], "dwell_s": 0.2},
                {
                    "position_mm": [1000.0, 500.0, -200.0],
                    "omega_phi_kappa_deg": [10, -20, 30],
                    "dwell_s": 0.3,
                },
                {"position_mm": [1000.0, 500.0, -150.0], "omega_phi_kappa_deg": [0, 0, 90]},
            ],
        }
    )
    traj = build_trajectory(spec)
    t = np.linspace(0.0, traj.t0[-1] + 1.0, 20001)
    R, T = traj.pose_at(t)
    dt = t[1] - t[0]
    speed = np.linalg.norm(np.diff(T, axis=0), axis=1) / dt
    accel = np.abs(np.diff(speed)) / dt
    rel = np.einsum("nji,njk->nik", R[:-1], R[1:])  # R_k^T R_{k+1}
    rate = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1))) / dt
    assert speed.max() <= 400.0 * 1.001
    assert accel.max() <= 900.0 * 1.01
    assert rate.max() <= 20.0 * 1.001
    assert max(speed.max() / 400.0, rate.max() / 20.0) > 0.99  # one limit is reached
    windows = traj.static_windows()
    np.testing.assert_allclose(windows[0], (0.5, 0.7))
    assert windows[-1][1] == np.inf
    _, T_end = traj.pose_at(windows[1][0] + 0.1)
    np.testing.assert_allclose(T_end[0], [1000.0, 500.0, -200.0], atol=1e-9)
    R_before, T_before = traj.pose_at(0.0)
    np.testing.assert_allclose(T_before[0], [0.0, 0.0, 0.0])
    np.testing.assert_allclose(R_before[0], np.eye(3), atol=1e-15)


def test_scale_bar_poses_stay_in_the_volume() -> None:
    spec = ScaleBarMotion.model_validate(
        {
            "type": "scale_bar",
            "volume_min_mm": [0.0, 0.0, 0.0],
            "volume_max_mm": [1000.0, 2000.0, 500.0],
            "count": 12,
            "dwell_s": 0.5,
        }
    )
    traj = build_trajectory(spec)
    windows = traj.static_windows()
    assert len(windows) == 12
    _, T = traj.pose_at(np.linspace(0.0, traj.t0[-1], 5000))
    assert np.all(T >= -1e-9)
    assert np.all(np.array([1000.0, 2000.0, 500.0]) + 1e-9 >= T)


def test_seed_robot_location_keeps_the_target_off_the_strobe_seam() -> None:
    """The reasoning in liu2013.toml: at (3240, 2260, 0) every scan angle is far from
    0 / 360 deg; at the other candidate (-3980, 660, 0) fan 1 of transmitter 1 is not."""
    scene = Scene(Scenario.from_dict(BASE))

    def angles(point: list[float]) -> np.ndarray:
        out = []
        for tx in scene.transmitters:
            x_t = tx.to_tx(np.array([point]))
            for p in range(2):
                theta, crossed = crossing_angle(tx.normals[p], float(tx.offsets[p]), x_t)
                assert crossed[0]
                out.append(np.degrees(theta[0]))
        return np.array(out)

    def seam_distance(deg: np.ndarray) -> float:
        return float(np.min(np.minimum(deg, 360.0 - deg)))

    assert seam_distance(angles([3240.0, 2260.0, 0.0])) > 30.0
    assert seam_distance(angles([-3980.0, 660.0, 0.0])) < 2.0


def test_generator_is_independent_of_the_measurement_core() -> None:
    """Issue 4: the emulator must not share a sign error with the service, so no module
    of simulator/ imports wmps_acq.geometry or wmps_acq.solvers."""
    import ast

    forbidden = ("wmps_acq.geometry", "wmps_acq.solvers")
    package = Path(__file__).resolve().parents[1] / "simulator"
    for path in package.glob("*.py"):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            bad = [n for n in names if n.startswith(forbidden)]
            assert not bad, f"{path.name} imports {bad}"


def test_emulator_does_not_even_load_the_measurement_core() -> None:
    """Transitively too: running an emulation loads neither module (only the optional
    service-configuration writer pulls in wmps_acq.config, which uses geometry)."""
    import subprocess
    import sys

    code = (
        "import sys, simulator, simulator.emulator, simulator.outputs, simulator.runner\n"
        "from simulator import Emulator, Scenario\n"
        f"e = Emulator(Scenario.load({str(SEED)!r}))\n"
        "n = sum(1 for _ in e.datagrams(0.2))\n"
        "core = ('wmps_acq.geometry', 'wmps_acq.solvers')\n"
        "bad = [m for m in sys.modules if m.startswith(core)]\n"
        "print(n, bad)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    count, loaded = out.stdout.split(" ", 1)
    assert int(count) > 10
    assert loaded.strip() == "[]"
