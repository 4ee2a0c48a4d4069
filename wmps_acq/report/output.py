"""Writing a report directory: the table files and the figures (I/O only).

Files in OUTDIR (``<object>`` and ``<method>`` as configured / named):

* ``deviations.md`` and ``deviations.csv``: per object, method and axis the
  number of compared poses, mean, standard deviation, RMS and largest
  magnitude of the deviation from the reference, and the poses each method
  determined out of the object's cycles;
* the PNG figures of `wmps_acq.report.plots`.
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable
from pathlib import Path

from wmps_acq.errors import WmpsError
from wmps_acq.report import plots, tables
from wmps_acq.report.compute import (
    AXES,
    Coverage,
    Deviations,
    all_deviations,
    coverage,
    summarize,
    visibility,
)
from wmps_acq.report.solve import SolvedRecording
from wmps_acq.report.truth import GroundTruth


def write_report(
    solved: SolvedRecording,
    truth: GroundTruth | None,
    outdir: Path,
    *,
    title: str = "wmps-acq accuracy report",
    progress: Callable[[str], None] | None = None,
) -> list[Path]:
    """Compute the deviations and write table and figures into ``outdir``; the paths."""
    prepare_outdir(outdir)
    written: list[Path] = []
    summary = []
    covered: dict[str, Coverage] = {}
    for name, runs in solved.objects.items():
        devs = all_deviations(runs, truth)
        summary += summarize(devs)
        covered[name] = coverage(runs, truth)
        t0 = runs.cycles[0].t_s if runs.cycles else 0.0
        written += _figures(name, devs, t0, outdir, progress)
        if progress is not None:
            progress(f"{name}: visibility")
        written.append(
            plots.visibility_figure(name, visibility(runs), t0, outdir / f"visibility-{name}.png")
        )
    for filename, text in (
        ("deviations.md", tables.markdown(summary, title, covered)),
        ("deviations.csv", tables.csv_text(summary)),
    ):
        path = outdir / filename
        try:
            path.write_text(text, encoding="utf-8")
        except OSError as exc:
            raise WmpsError(f"cannot write {path}: {exc}") from exc
        written.append(path)
    return written


def prepare_outdir(outdir: Path) -> None:
    """Create ``outdir`` and prove it takes a file, `WmpsError` if not: the command calls
    this before solving, so a path that cannot be used fails at once, not after the work."""
    try:
        outdir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise WmpsError(f"cannot create {outdir}: {exc}") from exc
    try:
        with tempfile.TemporaryFile(dir=outdir):
            pass
    except OSError as exc:
        raise WmpsError(f"cannot write into {outdir}: {exc}") from exc


def _figures(
    name: str,
    devs: list[Deviations],
    t0: float,
    outdir: Path,
    progress: Callable[[str], None] | None,
) -> list[Path]:
    written = []
    for d in devs:
        if progress is not None:
            progress(f"{name}: {d.method}")
        written.append(plots.method_figure(d, t0, outdir / f"deviations-{name}-{d.method}.png"))
    written.append(plots.axes_figure(devs, AXES[3:], t0, outdir / f"orientation-{name}.png"))
    written.append(plots.axes_figure(devs, AXES[:3], t0, outdir / f"position-{name}.png"))
    return written
