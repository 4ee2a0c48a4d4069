"""Accuracy report of a recording (`wmps-acq report`), after the seed paper's Figs. 5-8.

`solve_recording` runs a recording through the service's pipeline once and
solves every cycle with each pose method; `wmps_acq.report.compute` turns the
poses into per-axis deviations from a reference (ground truth, else the
conventional method) and visibility per cycle; `write_report` writes the
Markdown/CSV table and the PNG figures (`wmps_acq.report.plots`, matplotlib
imported lazily).
"""

from wmps_acq.report.compute import (
    AXES,
    Deviations,
    SummaryRow,
    Visibility,
    all_deviations,
    summarize,
    visibility,
)
from wmps_acq.report.output import prepare_outdir, write_report
from wmps_acq.report.plots import PlottingUnavailableError
from wmps_acq.report.solve import METHODS, ObjectRuns, SolvedRecording, solve_recording
from wmps_acq.report.truth import GroundTruth, TruthFileError, load_truth

__all__ = [
    "AXES",
    "METHODS",
    "Deviations",
    "GroundTruth",
    "ObjectRuns",
    "PlottingUnavailableError",
    "SolvedRecording",
    "SummaryRow",
    "TruthFileError",
    "Visibility",
    "all_deviations",
    "load_truth",
    "prepare_outdir",
    "solve_recording",
    "summarize",
    "visibility",
    "write_report",
]
