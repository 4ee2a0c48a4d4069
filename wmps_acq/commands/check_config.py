"""``wmps-acq check-config FILE``: validate a configuration as `run` would load it.

Applies the ``WMPS_`` environment and the calibration file exactly as `run`
does (the same `load_config`). Every problem is printed and the exit status is
2 (the CLI turns the ConfigError into that); a valid file prints a short
summary and exits 0.
"""

from __future__ import annotations

import argparse
import os
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from wmps_acq.config import ServiceConfig

HELP = "validate a configuration file (and the WMPS_ environment); exit 0 or 2"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """FILE: the configuration to check."""
    parser.add_argument("file", metavar="FILE", help="configuration file (TOML)")


def summary(config: ServiceConfig, env_vars: list[str]) -> str:
    """A few lines an operator reads to confirm the file says what they meant."""
    inputs = ", ".join(
        f"udp {i.bind}" if i.kind == "udp" else f"serial {i.port} @ {i.baudrate}"
        for i in config.inputs
    )
    transmitters = ", ".join(
        f"{t.id} ({t.speed_rpm:g} rpm)" if t.speed_rpm else f"{t.id}" for t in config.transmitters
    )
    objects = ", ".join(f"{o.name} ({len(o.receivers)} receivers)" for o in config.objects)
    points = ", ".join(p.name for p in config.points)
    mqtt = config.mqtt
    lines = [
        f"inputs: {inputs}",
        f"transmitters: {transmitters}",
        f"objects: {objects or 'none'}",
        f"points: {points or 'none'}",
        f"mqtt: {mqtt.host}:{mqtt.port} prefix {mqtt.topic_prefix!r} qos {mqtt.qos}"
        + (" tls" if mqtt.tls else ""),
        f"solver: {config.solver.method}, "
        + (f"{n} worker process(es)" if (n := config.solver_processes) else "on a thread")
        + ", period jitter "
        + (
            "as measured"
            if config.solver.period_jitter_ppm == "auto"
            else f"{config.solver.period_jitter_ppm:g} ppm"
        ),
    ]
    if config.calibration:
        lines.append(f"calibration: {config.calibration}")
        lines += [f"intrinsics: {note}" for note in config.refined_from_calibration]
    lines.append(_calibration_uncertainty(config))
    if env_vars:
        lines.append(f"from the environment: {', '.join(env_vars)}")
    return "\n".join(lines)


def _calibration_uncertainty(config: ServiceConfig) -> str:
    """Which transmitters' calibration uncertainty the poses carry (their own 1-sigmas or
    covariance, or the joint table's; and their intrinsics')."""
    array = config.transmitter_array()
    stated = [str(tid) for tid, s in zip(array.ids.tolist(), array.calibration_stated, strict=True)
              if s]  # fmt: skip
    if not stated:
        return "calibration uncertainty: none stated (poses carry their noise covariance only)"
    joint = " (joint covariance)" if config.extrinsic_covariance is not None else ""
    intrinsics = [str(t.id) for t in config.transmitters if t.intrinsic_covariance is not None]
    if intrinsics:
        joint += f", their intrinsics' for {', '.join(intrinsics)}"
    return (
        f"calibration uncertainty: stated for transmitter(s) {', '.join(stated)}{joint}; "
        "calibration_covariance carried by every pose its cycle fixes (not a track-only "
        "one) and by points"
    )


def run(args: argparse.Namespace) -> int:
    """Load the file; print the summary (0) or let the CLI print the problems (2)."""
    from wmps_acq.config import load_config  # heavy: not at `wmps-acq --help`
    from wmps_acq.config.loading import ENV_PREFIX

    config = load_config(args.file)
    env_vars = sorted(name for name in os.environ if name.upper().startswith(ENV_PREFIX))
    print(f"{args.file}: valid")
    for warning in config.warnings():
        print(f"{args.file}: warning: {warning}")
    print(summary(config, env_vars))
    return 0
