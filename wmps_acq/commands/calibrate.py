"""``wmps-acq calibrate``: transmitter extrinsics from a recorded scale-bar session.

Reads the recording (raw WSP/1 frames), keeps the sweeps of the two bar
receivers (and of static control receivers), turns them into scan angles with
each processor's tick rate, finds the bar's still positions, and hands the
averaged angles to `wmps_acq.calibration.calibrate`. Writes the calibration
file (`wmps_acq.config.write_calibration`) that ``calibration = "OUT"`` in a
configuration loads, prints the report on stdout and progress on stderr.

Exit status: 0 written; 1 the data cannot calibrate (the message says what is
missing), the recording cannot be read, the output cannot be written, or Ctrl-C;
2 a bad configuration or argument.
"""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "estimate the transmitters' extrinsics from a recorded scale-bar session"

#: Interrupted (`wmps_acq.cli`): nothing was written.
EXIT_INTERRUPTED = 1


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The contract's arguments plus the session's tuning knobs."""
    parser.add_argument("recording", metavar="RECORDING", type=Path, help="recording file")
    parser.add_argument("--config", required=True, type=Path, help="configuration (intrinsics)")
    parser.add_argument("--bar", required=True, metavar="P:C,P:C",
                        help="the two bar receivers as processor:channel")
    parser.add_argument("--bar-length-mm", required=True, type=float,
                        help="calibrated distance of the two bar receivers (mm)")
    parser.add_argument("--bar-sigma-mm", type=float, default=0.005,
                        help="1-sigma of one position's bar length (mm; default 0.005)")
    parser.add_argument("--bar-length-std-mm", type=float, default=0.0,
                        help="1-sigma of --bar-length-mm itself, its certificate's (mm; "
                             "default 0: exact), carried into the covariance")
    parser.add_argument("--reference-transmitter", type=int, metavar="ID",
                        help="transmitter whose frame is the global frame (default: the first)")
    parser.add_argument("--control-points", type=Path, metavar="CSV",
                        help="static receivers with known global coordinates: "
                             "processor,channel,x_mm,y_mm,z_mm[,sigma_mm]")
    parser.add_argument("--refine-intrinsics", action="store_true",
                        help="also estimate n1 tilt, n2 tilt and azimuth, delta_d")
    parser.add_argument("--motion-threshold-arcsec", type=float, default=15.0,
                        help="angle change over 0.1 s that counts as motion (default 15)")
    parser.add_argument("--min-still-s", type=float, default=0.2,
                        help="shortest usable bar dwell after trimming (s; default 0.2)")
    parser.add_argument("-o", "--output", required=True, type=Path, help="calibration file")


def refuse_special_output(path: Path) -> None:
    """Refuse an output that exists and is no regular file (``/dev/null`` for a dry run, a
    FIFO, ``/dev/stdout``): the file is written beside it and renamed over it, so the
    device or pipe itself was replaced by a regular file after the whole calibration (as
    root, ``-o /dev/full`` left ``/dev/full`` a 17 kB text file)."""
    from wmps_acq.errors import ConfigError

    if path.exists() and not path.is_file() and not path.is_dir():  # a directory: _output's
        raise ConfigError(
            f"-o {path}: not a regular file (the calibration file would replace it); "
            "give a file name"
        )


def run(args: argparse.Namespace) -> int:
    """Calibrate; the module docstring gives the exit status."""
    from wmps_acq.commands._calibrate_session import run as calibrate

    refuse_special_output(args.output)
    return calibrate(args)
