"""`wmps-acq report RECORDING --config FILE [--truth TRUTH] -o OUTDIR`: accuracy report.

Solves every cycle of the recording with each pose method (conventional,
three_point, six_point, all_planes; forced one at a time, tracking off) and
writes into OUTDIR a table (``deviations.md``, ``deviations.csv``) and PNG
figures like the seed paper's Figs. 5-8: per-axis deviations (x, y, z in mm,
omega, phi, kappa in deg) of each method from the reference, and visibility
(receivers x transmitters seen) per cycle. The reference is the ground truth
when ``--truth`` names an emulator truth file (``wmps-acq sim --truth``), else
the conventional method, as in the paper. Progress on stderr.

Exit status: 0 written; 1 the recording, the truth file or OUTDIR cannot be
used, matplotlib is missing (``pip install 'wmps-acq[plot]'``), or the
recording is damaged inside (the report is written from everything around the
damaged stretches, and the last line says what was skipped), or the report
was interrupted (SIGINT); 2 a bad configuration or argument.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

HELP = "accuracy report of a recording: every pose method against truth or the conventional"

#: Exit status when an input or output cannot be used.
EXIT_IO = 1
#: Interrupted before the end (`wmps_acq.cli`): the report is incomplete or not written.
EXIT_INTERRUPTED = EXIT_IO


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", metavar="RECORDING", type=Path, help="recording file")
    parser.add_argument("--config", required=True, help="configuration file (TOML)")
    parser.add_argument(
        "--truth",
        type=Path,
        metavar="TRUTH",
        help="ground truth from `wmps-acq sim --truth` (default reference: "
        "the conventional method)",
    )
    parser.add_argument(
        "-o",
        "--output",
        required=True,
        type=Path,
        metavar="OUTDIR",
        help="directory for the table and the figures",
    )


def run(args: argparse.Namespace) -> int:
    from wmps_acq.config import load_config
    from wmps_acq.errors import WmpsError
    from wmps_acq.report import load_truth, plots, prepare_outdir, solve_recording, write_report
    from wmps_acq.service.progress import Progress

    config = load_config(args.config)
    progress = Progress("report")
    try:
        plots.pyplot()  # before the work: a missing extra is known at once
        prepare_outdir(args.output)  # and so is an OUTDIR that cannot be written
        truth = load_truth(args.truth) if args.truth is not None else None
        solved = solve_recording(
            config,
            args.recording,
            progress=lambda fraction, cycles: progress.update(
                f"solving {100.0 * fraction:5.1f} %, {cycles} cycles"
            ),
        )
        progress.done(
            f"solved {solved.frames} frames, "
            f"{sum(len(o.cycles) for o in solved.objects.values())} cycles"
        )
        written = write_report(
            solved,
            truth,
            args.output,
            title=f"Accuracy report of {args.recording.name}",
            progress=lambda text: progress.update(f"plotting {text}"),
        )
    except WmpsError as exc:
        print(f"wmps-acq report: {exc}", file=sys.stderr)
        return EXIT_IO
    progress.done(f"wrote {len(written)} files to {args.output}")
    if solved.damage is not None:
        print(f"wmps-acq report: {solved.damage}", file=sys.stderr)
        return EXIT_IO
    return 0
