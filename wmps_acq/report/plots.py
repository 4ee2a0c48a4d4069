"""The report's PNG figures, after the seed paper's Figs. 5-8 (matplotlib, Agg backend).

matplotlib is optional (the ``plot`` and ``test`` extras): it is imported
when a figure is drawn, with the Agg backend (no display needed), and its
absence is a `PlottingUnavailableError` naming the extra to install.

Figures per object (times in seconds from the object's first cycle):

* ``deviations-<object>-<method>.png``: (a) rotation-angle and (b) translation
  deviations of one method (Figs. 5 and 6);
* ``orientation-<object>.png`` and ``position-<object>.png``: every method per
  axis, omega/phi/kappa and x/y/z (Figs. 7 and 8);
* ``visibility-<object>.png``: which receiver saw which transmitter in each
  cycle, and receivers seen per transmitter.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from wmps_acq.errors import WmpsError
from wmps_acq.geometry import FloatArray
from wmps_acq.report.compute import AXES, Deviations, Visibility

if TYPE_CHECKING:
    from matplotlib.figure import Figure

DPI = 110
_LABELS = {
    "x_mm": "x (mm)",
    "y_mm": "y (mm)",
    "z_mm": "z (mm)",
    "omega_deg": "omega (deg)",
    "phi_deg": "phi (deg)",
    "kappa_deg": "kappa (deg)",
}


class PlottingUnavailableError(WmpsError):
    """matplotlib is not installed."""


def pyplot() -> Any:
    """matplotlib.pyplot on the Agg backend; `PlottingUnavailableError` if not installed."""
    try:
        import matplotlib
    except ImportError as exc:
        raise PlottingUnavailableError(
            "the report's plots need matplotlib: pip install 'wmps-acq[plot]'"
        ) from exc
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Figure, path: Path) -> Path:
    """Write and close ``fig``; a file that cannot be written is a `WmpsError` (one line
    from the command, as for the tables), not a traceback."""
    import matplotlib.pyplot as plt

    try:
        fig.savefig(path, dpi=DPI)
    except OSError as exc:
        raise WmpsError(f"cannot write {path}: {exc}") from exc
    finally:
        plt.close(fig)
    return path


def _gapped(t: FloatArray, v: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Insert NaN where the series has a gap (> 3 median steps), so no line bridges it."""
    if len(t) < 3:
        return t, v
    step = np.diff(t)
    gaps = np.flatnonzero(step > 3.0 * float(np.median(step)))
    return np.insert(t, gaps + 1, np.nan), np.insert(v, gaps + 1, np.nan, axis=0)


def method_figure(d: Deviations, t0: float, path: Path) -> Path:
    """(a) rotation-angle and (b) translation deviations of one method (Figs. 5-6)."""
    plt = pyplot()
    fig, (ax_rot, ax_pos) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    t, values = _gapped(d.t_s - t0, d.values)
    for k, axis in enumerate(AXES):
        target = ax_pos if k < 3 else ax_rot
        target.plot(t, values[:, k], ".-", ms=3, lw=0.6, label=_LABELS[axis])
    ax_rot.set_ylabel("deviation (deg)")
    ax_rot.set_title(f"(a) rotation angle deviations, {d.method} - {d.reference}")
    ax_pos.set_ylabel("deviation (mm)")
    ax_pos.set_title(f"(b) translation deviations, {d.method} - {d.reference}")
    ax_pos.set_xlabel("time (s)")
    for ax in (ax_rot, ax_pos):
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    fig.suptitle(f"{d.object}: {d.method} ({len(d.t_s)} of {d.poses} poses compared)")
    fig.tight_layout()
    return _save(fig, path)


def axes_figure(devs: Sequence[Deviations], axes: Sequence[str], t0: float, path: Path) -> Path:
    """One panel per axis, every method in it (Figs. 7-8)."""
    plt = pyplot()
    fig, panels = plt.subplots(len(axes), 1, figsize=(8, 2.4 * len(axes)), sharex=True)
    for letter, axis, ax in zip("abcdef", axes, panels, strict=False):
        k = AXES.index(axis)
        for d in devs:
            ax.plot(d.t_s - t0, d.values[:, k], ".", ms=3, label=d.method)
        ax.set_ylabel(_LABELS[axis])
        ax.set_title(f"({letter}) {axis.split('_')[0]} deviations", fontsize=9)
        ax.grid(True, alpha=0.3)
    if devs:
        panels[0].legend(loc="upper right", fontsize=8)
    panels[-1].set_xlabel("time (s)")
    reference = devs[0].reference if devs else "?"
    fig.suptitle(f"{devs[0].object if devs else ''}: deviations from {reference}")
    fig.tight_layout()
    return _save(fig, path)


def visibility_figure(name: str, vis: Visibility, t0: float, path: Path) -> Path:
    """Receiver x transmitter pairs seen per cycle, and receivers seen per transmitter."""
    plt = pyplot()
    fig, (ax_map, ax_count) = plt.subplots(
        2, 1, figsize=(8, 6), sharex=True, gridspec_kw={"height_ratios": [2, 1]}
    )
    t = vis.t_s - t0
    if len(t):
        extent = (
            float(t[0]),
            float(t[-1]) if len(t) > 1 else float(t[0]) + 1.0,
            len(vis.labels) - 0.5,
            -0.5,
        )
        ax_map.imshow(
            vis.seen,
            aspect="auto",
            interpolation="nearest",
            cmap="Greens",
            extent=extent,
            vmin=0,
            vmax=1,
        )
    ax_map.set_yticks(range(len(vis.labels)), vis.labels, fontsize=7)
    ax_map.set_title(f"{name}: receiver / transmitter pairs seen per cycle (green)")
    for tx, count in vis.receivers_per_transmitter.items():
        ax_count.step(t, count, where="mid", label=f"T{tx}")
    ax_count.set_ylabel("receivers seen")
    ax_count.set_xlabel("time (s)")
    ax_count.grid(True, alpha=0.3)
    if vis.receivers_per_transmitter:
        ax_count.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    return _save(fig, path)
