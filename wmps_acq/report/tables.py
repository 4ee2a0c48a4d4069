"""The deviation table as Markdown and CSV text (pure formatting)."""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Mapping, Sequence

from wmps_acq.report.compute import STILL_SPEED_MM_S, STILL_STEP_MM, Coverage, SummaryRow

CSV_COLUMNS = (
    "object",
    "method",
    "reference",
    "subset",
    "axis",
    "n",
    "mean",
    "std",
    "rms",
    "max_abs",
    "poses",
    "cycles",
)


def _number(value: float, axis: str) -> str:
    if math.isnan(value):
        return "-"
    return f"{value:.4f}" if axis.endswith("_deg") else f"{value:.3f}"


def markdown(rows: Sequence[SummaryRow], title: str, coverage: Mapping[str, Coverage]) -> str:
    """One table per object (in ``coverage`` order), after a line of its cycles and poses per
    method: a row per (method, poses, axis); mm to 0.001, deg to 0.0001."""
    out = [
        f"# {title}",
        "",
        "Deviation = method minus reference. `poses`: `all` compared poses, or `still`: "
        "those taken while the object stood still (with a truth file: true speed below "
        f"{STILL_SPEED_MM_S:g} mm/s; else: the reference moved less than {STILL_STEP_MM:g} mm "
        "to its neighbouring cycles). `n`: poses compared; each method's rows are over "
        "the poses it determined (without a truth file: in cycles the reference also "
        "solved), so methods with different pose counts were compared on different cycles.",
        "",
    ]
    for name, cover in coverage.items():
        mine = [r for r in rows if r.object == name]
        out += [
            f"## {name}: deviation from {cover.reference}",
            "",
            _coverage_line(cover),
            "",
            "| method | poses | axis | n | mean | std | RMS | max abs |",
            "|---|---|---|---:|---:|---:|---:|---:|",
        ]
        out += [
            f"| {r.method} | {r.subset} | {r.axis} | {r.n} | {_number(r.mean, r.axis)} | "
            f"{_number(r.std, r.axis)} | {_number(r.rms, r.axis)} | {_number(r.max_abs, r.axis)} |"
            for r in mine
        ]
        out.append("")
    return "\n".join(out)


def _coverage_line(cover: Coverage) -> str:
    poses = ", ".join(f"{m} {n}" for m, n in cover.poses.items())
    line = f"{cover.cycles} cycles; poses determined: {poses}."
    return f"{line} No deviation: {cover.note}." if cover.note else line


def csv_text(rows: Sequence[SummaryRow]) -> str:
    """Every row, full precision (empty cell: no data)."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(CSV_COLUMNS)
    for r in rows:
        writer.writerow(
            [r.object, r.method, r.reference, r.subset, r.axis, r.n]
            + ["" if math.isnan(v) else repr(v) for v in (r.mean, r.std, r.rms, r.max_abs)]
            + [r.poses, r.cycles]
        )
    return buffer.getvalue()
