"""The work of ``wmps-acq calibrate`` (`wmps_acq.commands.calibrate`).

Apart from the command module because it needs numpy at import: the CLI imports
every command module before any command starts, and a SIGTERM in that time has its
default action (commands/__init__.py: heavy imports inside ``run``).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import datetime as dt
import math
import sys
from functools import cached_property
from importlib.metadata import version
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from wmps_acq.commands._output import check_output_file
from wmps_acq.errors import CalibrationError, ConfigError, WmpsError

if TYPE_CHECKING:
    from wmps_acq.calibration import Calibration, Intrinsics
    from wmps_acq.calibration.session import AngleSamples
    from wmps_acq.config import ServiceConfig, TransmitterConfig
    from wmps_acq.geometry import FloatArray

#: Control receivers, their global coordinates (mm) and 1-sigma (mm).
ControlTable = tuple[list[tuple[int, int]], NDArray[np.float64], NDArray[np.float64]]

#: Progress is reported every this many frames while the recording is read.
PROGRESS_FRAMES = 200_000


def _progress(message: str) -> None:
    print(f"calibrate: {message}", file=sys.stderr, flush=True)


def parse_receiver(text: str, what: str) -> tuple[int, int]:
    """``"P:C"`` as ``(processor, channel)``; ConfigError naming ``what`` otherwise."""
    try:
        processor, channel = (int(v) for v in text.strip().split(":"))
    except ValueError:
        raise ConfigError(f"{what}: expected processor:channel, got {text!r}") from None
    if not (0 <= processor <= 0xFFFF and 0 <= channel <= 0xFF):
        raise ConfigError(f"{what}: {text!r} is out of range (processor 0..65535, channel 0..255)")
    return processor, channel


def read_control_points(path: Path) -> ControlTable:
    """Control receivers, their global coordinates (mm) and 1-sigma (mm, default 0.01)."""
    keys, xyz, sigma = [], [], []
    try:
        with path.open(newline="", encoding="utf-8") as file:
            rows = list(csv.reader(file))
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read control points: {exc}") from exc
    for line, row in enumerate(rows, start=1):
        cells = [c.strip() for c in row]
        if not cells or not cells[0] or cells[0].startswith("#") or cells[0] == "processor":
            continue
        try:
            if len(cells) not in (5, 6):
                raise ValueError(f"{len(cells)} columns")
            values = [float(c) for c in cells[2:]]
            keys.append(parse_receiver(f"{cells[0]}:{cells[1]}", f"{path}:{line}"))
        except ValueError as exc:
            raise ConfigError(
                f"{path}:{line}: expected processor,channel,x_mm,y_mm,z_mm[,sigma_mm] ({exc})"
            ) from None
        if not all(np.isfinite(values)) or (len(values) == 4 and not values[3] > 0):
            raise ConfigError(f"{path}:{line}: coordinates must be finite and sigma positive")
        xyz.append(values[:3])
        sigma.append(values[3] if len(values) == 4 else 0.01)
    if len(set(keys)) != len(keys):
        raise ConfigError(f"{path}: a receiver is listed twice")
    return keys, np.array(xyz, dtype=np.float64).reshape(-1, 3), np.array(sigma)


class _Collected:
    """Sweeps of the watched receivers, as flat lists (the recording is read once)."""

    def __init__(self) -> None:
        self.rows: list[tuple[float, int, int, int, int, int, int, int]] = []
        self.tick_hz: dict[int, float] = {}
        self.unlocked: set[int] = set()
        self.frames = 0
        self.skipped_unlocked = 0
        #: What the reader skipped as damaged, or None.
        self.damage: str | None = None

    @cached_property
    def array(self) -> NDArray[np.float64]:
        """The rows as one (N, 8) float array, made once (the whole session's sweeps)."""
        return np.array(self.rows, dtype=np.float64)


def read_sweeps(path: Path, watched: set[tuple[int, int]]) -> _Collected:
    """Every SWEEP of a watched (processor, channel) in a recording, with host times.

    Each record is framed like a datagram (a record may hold several frames);
    HELLOs give tick rates, HEARTBEATs the clock-unlocked state (sweeps of an
    unlocked processor are skipped and counted, WSP/1 section 3).
    """
    from drivers.recording import RecordingReader
    from wmps_acq.protocol.decode import decode_frame
    from wmps_acq.protocol.messages import Heartbeat, Hello, Sweep
    from wmps_acq.protocol.stats import InputStats
    from wmps_acq.protocol.stream import frame_datagram

    out = _Collected()
    stats = InputStats()
    reader = RecordingReader(path)
    for record in reader:
        for frame in frame_datagram(record.frame, stats):
            out.frames += 1
            if out.frames % PROGRESS_FRAMES == 0:
                _progress(f"read {out.frames} frames")
            msg = decode_frame(frame)
            if isinstance(msg, Sweep):
                if (msg.processor_id, msg.channel) not in watched:
                    continue
                if msg.processor_id in out.unlocked:
                    out.skipped_unlocked += 1
                    continue
                out.rows.append((record.host_time_s, msg.processor_id, msg.channel,
                                 msg.transmitter_id, msg.dt1, msg.dt2, msg.period, msg.flags))
            elif isinstance(msg, Hello):
                out.tick_hz[msg.processor_id] = float(msg.tick_hz)
            elif isinstance(msg, Heartbeat):
                if msg.clock_unlocked:
                    out.unlocked.add(msg.processor_id)
                else:
                    out.unlocked.discard(msg.processor_id)
    out.damage = reader.damage
    return out


def _samples(
    collected: _Collected, receivers: list[tuple[int, int]], config: ServiceConfig,
    intrinsics: Intrinsics,
) -> tuple[AngleSamples, int, int]:
    """`AngleSamples.from_sweeps` of the collected sweeps, with the configuration's tick
    rates (configured, else announced) and nominal transmitter speeds."""
    from wmps_acq.calibration.session import AngleSamples

    processors = {p for _, p, *_ in collected.rows}
    return AngleSamples.from_sweeps(
        collected.array,
        receivers,
        intrinsics.ids.tolist(),
        {p: config.tick_hz(p, collected.tick_hz.get(p)) for p in processors},
        {t.id: 2 * np.pi * t.speed_rpm / 60.0
         for t in config.transmitters if t.speed_rpm is not None},
    )  # fmt: skip


def run(args: argparse.Namespace) -> int:
    """Calibrate; see `wmps_acq.commands.calibrate` for the exit status."""
    from wmps_acq.config import load_config

    # extrinsics optional: they are what this command estimates
    config = load_config(args.config, require_extrinsics=False)
    bar_text = str(args.bar).split(",")
    if len(bar_text) != 2:
        raise ConfigError(f"--bar: expected two receivers P:C,P:C, got {args.bar!r}")
    bar = (parse_receiver(bar_text[0], "--bar"), parse_receiver(bar_text[1], "--bar"))
    if bar[0] == bar[1]:
        raise ConfigError("--bar: the two bar receivers must differ")
    for name in ("bar_length_mm", "bar_sigma_mm", "motion_threshold_arcsec", "min_still_s"):
        value = getattr(args, name)
        if not (math.isfinite(value) and value > 0):  # inf passed `> 0`: a wrong calibration
            option = "--" + name.replace("_", "-")
            raise ConfigError(f"{option} must be a finite number > 0, got {value}")
    if not (math.isfinite(args.bar_length_std_mm) and args.bar_length_std_mm >= 0):
        raise ConfigError(
            f"--bar-length-std-mm must be a finite number >= 0, got {args.bar_length_std_mm}"
        )
    check_output_file(args.output, "-o")
    control = None
    if args.control_points is not None:
        control = read_control_points(args.control_points)
        if set(control[0]) & set(bar):
            raise ConfigError(f"{args.control_points}: a bar receiver cannot be a control point")
    if control is not None and args.reference_transmitter is not None:
        raise ConfigError(
            "--reference-transmitter and --control-points exclude each other: with control "
            "points the global frame is theirs and every transmitter is free"
        )
    ids = [t.id for t in config.transmitters]
    reference = ids[0] if args.reference_transmitter is None else args.reference_transmitter
    if reference not in ids:
        raise ConfigError(f"--reference-transmitter {reference} is not configured (known: {ids})")
    try:
        return _calibrate(args, config, bar, control, reference)
    except WmpsError as exc:
        print(f"wmps-acq calibrate: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:  # writing the output (disk full, permissions)
        # the reason alone: the exception names the temporary file written beside it
        print(f"wmps-acq calibrate: cannot write {args.output}: {exc.strerror or exc}",
              file=sys.stderr)  # fmt: skip
        return 1


def _calibrate(
    args: argparse.Namespace,
    config: ServiceConfig,
    bar: tuple[tuple[int, int], tuple[int, int]],
    control: ControlTable | None,
    reference: int,
) -> int:
    from wmps_acq.calibration import Intrinsics, calibrate, format_report
    from wmps_acq.calibration.session import (
        ARCSEC,
        ControlObservations,
        StillOptions,
        average,
        build_problem,
        despike,
        drop_creeping,
        fit_noise,
        measured_period_jitter,
        still_windows,
    )

    intrinsics = Intrinsics.from_values(
        [t.id for t in config.transmitters],
        [np.array(t.n1) for t in config.transmitters],
        [np.array(t.n2) for t in config.transmitters],
        [t.delta_d_mm for t in config.transmitters],
    )
    control_keys = [] if control is None else control[0]
    receivers = [*bar, *control_keys]
    _progress(f"reading {args.recording}")
    collected = read_sweeps(args.recording, set(receivers))
    if collected.damage is not None:
        _progress(collected.damage)
    samples, unknown, invalid = _samples(collected, receivers, config, intrinsics)
    _progress(f"{collected.frames} frames, {len(samples.theta)} crossings of the watched "
              f"receivers (dropped: {collected.skipped_unlocked} sweeps with the clock "
              f"unlocked, {unknown} sweeps of unconfigured transmitters, {invalid} invalid "
              f"scan angles)")
    _check_bar_crossed(samples.receiver, bar, args.recording)
    jitter = config.solver.period_jitter  # None: "auto", measured from the periods
    if jitter is None:
        jitter = measured_period_jitter(collected.array)
        _progress(f"{jitter * 1e6:.2f} ppm period jitter in the sweeps' periods")
    options = StillOptions(
        sigma_single_rad=config.solver.sigma_theta_arcsec * ARCSEC,
        period_jitter=jitter,  # the windows' scatter refits it below
        motion_threshold_rad=args.motion_threshold_arcsec * ARCSEC,
        min_still_s=args.min_still_s,
    )
    samples, spikes = despike(samples, options)
    on_bar = samples.receiver < 2
    windows = still_windows(samples.select(on_bar), options)
    bar_avg, creeping = drop_creeping(average(samples.select(on_bar), windows, options), options)
    fitted = fit_noise(bar_avg, options)
    _progress(f"{len(windows) - creeping} still bar positions ({creeping} dropped: creeping; "
              f"{spikes} isolated spikes removed); "
              f"single-crossing noise {fitted.sigma_single_rad / ARCSEC:.2f} arcsec and "
              f"{fitted.period_jitter * 1e6:.2f} ppm period jitter "
              f"({'fitted' if fitted is not options else 'from [solver]'})")
    options = fitted
    control_obs = None
    if control is not None:
        ctl = samples.select(~on_bar)
        ctl = dataclasses.replace(ctl, receiver=ctl.receiver - 2)
        span = [(float(ctl.time_s.min()), float(ctl.time_s.max()))] if len(ctl.time_s) else []
        control_obs = ControlObservations(average(ctl, span, options), control[1], control[2])
    problem = build_problem(
        intrinsics, bar_avg, (0, 1), args.bar_length_mm, args.bar_sigma_mm,
        intrinsics.index_of(reference), options, control_obs, args.bar_length_std_mm,
    )
    result = calibrate(problem, refine_intrinsics=args.refine_intrinsics,
                       held_intrinsics=_held_intrinsics(config), progress=_progress)
    written = set(intrinsics.ids.tolist()) if args.refine_intrinsics else _refined_before(config)
    # the positions the adjustment used: those whose ends two transmitters located
    used = int(result.report.bar.errors_mm.size)
    _write(args, result, reference if control is None else None, used,
           {t.id: _stated_intrinsic_std(t) for t in config.transmitters if t.id in written})
    print(format_report(result.report))
    _progress(f"wrote {args.output}")
    return 0


def _check_bar_crossed(
    receiver: NDArray[np.integer], bar: tuple[tuple[int, int], tuple[int, int]], recording: str
) -> None:
    """Both bar receivers must have crossings (``receiver``: each crossing's index into
    the watched receivers, the bar's two first). A ``--bar`` naming a channel that is not
    on the bar otherwise ended in "cannot locate every transmitter: transmitter 12 shares
    at most 20 bearings ...", as if the session had been too short."""
    names = [f"{p}:{c}" for p, c in bar]
    silent = [name for k, name in enumerate(names) if not np.any(receiver == k)]
    if silent:
        raise CalibrationError(
            f"--bar {','.join(names)}: no crossing of {' or '.join(silent)} in {recording} "
            "(a receiver not on the bar, or one no transmitter saw?)"
        )


def _held_intrinsics(config: ServiceConfig) -> list[FloatArray | None]:
    """Each configured transmitter's intrinsics' covariance, where stated (a maker's
    1-sigmas, or an earlier refinement's from the calibration file), for the report's
    uncertainty where the adjustment holds them."""
    return [t.intrinsic_covariance for t in config.transmitters]


def _refined_before(config: ServiceConfig) -> set[int]:
    """Ids of the transmitters whose intrinsics the configuration took from its calibration
    file (refined by an earlier ``--refine-intrinsics``).

    The extrinsics estimated now hold with those intrinsics only, so the new file must
    carry them on: without them the service would pair the new extrinsics with the
    configuration's own intrinsics, off by what the refinement had corrected.
    """
    from wmps_acq.config import read_calibration

    if config.calibration is None or not Path(config.calibration).is_file():
        return set()
    return {t.id for t in read_calibration(config.calibration).transmitters
            if (t.n1, t.n2, t.delta_d_mm) != (None, None, None)}


def _stated_intrinsic_std(transmitter: TransmitterConfig) -> dict[str, object]:
    """The intrinsics' 1-sigma keys a transmitter states (an earlier refinement's, from
    the calibration file), to be written on with its intrinsics."""
    from wmps_acq.config.extrinsic_uncertainty import INTRINSIC_SIGMAS

    stated = {key: getattr(transmitter, key) for key, _, _ in INTRINSIC_SIGMAS}
    return {key: value for key, value in stated.items() if value is not None}


def _write(
    args: argparse.Namespace, cal: Calibration, reference: int | None, n_positions: int,
    with_intrinsics: dict[int, dict[str, object]],
) -> None:
    """The calibration file: header, then every transmitter with its 1-sigma, and the
    intrinsics of the transmitters in ``with_intrinsics`` with their 1-sigmas (refined
    now: the adjustment's; carried on: those given, the earlier refinement's); the joint
    covariance of the extrinsics (with the intrinsics where refined), and otherwise how
    the extrinsics absorbed an error of the held intrinsics."""
    from wmps_acq.config import (
        CalibratedTransmitter,
        CalibrationHeader,
        IntrinsicResponse,
        JointCovariance,
        write_calibration,
    )

    res = cal.result
    header = CalibrationHeader(
        created=dt.datetime.now(dt.UTC).replace(microsecond=0),
        software_version=version("wmps-acq"),
        recording=Path(args.recording).name,
        bar_positions=n_positions,
        reference_transmitter=reference,
        rms_residual_mm=cal.report.rms_mm,
        bar_receivers=tuple(t.strip() for t in str(args.bar).split(",")),
        bar_length_mm=args.bar_length_mm,
        bar_sigma_mm=args.bar_sigma_mm,
        bar_length_std_mm=args.bar_length_std_mm,
        control_points=None if args.control_points is None else Path(args.control_points).name,
    )
    transmitters = []
    for k, stats in enumerate(cal.report.transmitters):
        intrinsics: dict[str, object] = {}
        if stats.id in with_intrinsics:
            intrinsics = {
                "n1": res.intrinsics.normals[k, 0].tolist(),
                "n2": res.intrinsics.normals[k, 1].tolist(),
                "delta_d_mm": float(res.intrinsics.delta_d_mm[k]),
            }
            if res.intrinsic_std is not None:  # refined now: their 1-sigmas beside them
                intrinsics["normal_std_deg"] = np.degrees(res.intrinsic_std[k, :3]).tolist()
                intrinsics["delta_d_std_mm"] = float(res.intrinsic_std[k, 3])
            else:
                intrinsics.update(with_intrinsics[stats.id])
        transmitters.append(CalibratedTransmitter(
            id=stats.id,
            rotation=res.R[k].tolist(),
            translation_mm=res.T[k].tolist(),
            rotation_std_deg=stats.rotation_std_deg.tolist(),
            translation_std_mm=stats.translation_std_mm.tolist(),
            rms_residual_mm=stats.rms_mm,
            **intrinsics,
        ))
    ids = tuple(t.id for t in transmitters)
    response = None
    if res.calibration_covariance is None:
        joint = JointCovariance(transmitters=ids, matrix=res.extrinsic_covariance.tolist())
        if res.intrinsic_response is not None:
            response = IntrinsicResponse(transmitters=ids,
                                         matrix=res.intrinsic_response.tolist())  # fmt: skip
    else:  # with the refined intrinsics, correlated with the extrinsics
        joint = JointCovariance(transmitters=ids, parameters="extrinsics+intrinsics",
                                matrix=res.calibration_covariance.tolist())  # fmt: skip
    write_calibration(args.output, header, transmitters, joint, response)
