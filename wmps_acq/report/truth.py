"""Ground truth for the report: an emulator truth file (``wmps-acq sim --truth``).

The file (`wmps-sim-truth/1`, docs/scenarios.md) samples each object's pose
at a fixed rate on the emulator's *true* time axis, while a pose describes an
instant on its object's *processor* clock. The header's ``clocks`` give each
processor's clock law, ``seconds = (1 + drift) (t - epoch) + offset`` (epoch 0
with ``offset_s`` from boot; a restart at r starts a clock with epoch r and
offset 0), which this module inverts. Between samples the pose is
interpolated: by a cubic spline in position, by SLERP in rotation
(`TruthTrack` says why; a still object is exact).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation, Slerp

from wmps_acq.errors import WmpsError
from wmps_acq.geometry import FloatArray

TRUTH_FORMAT = "wmps-sim-truth/1"


class TruthFileError(WmpsError):
    """A truth file that cannot be used (names the file and what is wrong)."""


@dataclass(frozen=True)
class ProcessorClock:
    """One processor's clock law: boots (start s, epoch s, offset s) and drift."""

    drift: float
    boots: tuple[tuple[float, float, float], ...]

    def true_times(self, clock_s: FloatArray) -> FloatArray:
        """True time of each reading; after a restart a reading may match several boots,
        the one continuing the previous reading's true time forward is taken (the poses
        of one object come in time order)."""
        out = np.empty(len(clock_s))
        starts = [b[0] for b in self.boots] + [np.inf]
        previous = -np.inf
        for i, reading in enumerate(np.asarray(clock_s, dtype=np.float64)):
            candidates = [
                t
                for k, (_, epoch, offset) in enumerate(self.boots)
                if starts[k]
                <= (t := (reading - offset) / (1.0 + self.drift) + epoch)
                < starts[k + 1]
            ]
            later = [t for t in candidates if t >= previous]
            chosen = min(later) if later else (max(candidates) if candidates else np.nan)
            out[i] = chosen
            if np.isfinite(chosen):
                previous = chosen
        return out


@dataclass(frozen=True)
class TruthTrack:
    """Sampled true poses of one object on true time, interpolable.

    Position is a cubic spline through the samples: the emulator's moves are
    minimum-jerk, smooth to the acceleration, and a straight line between 50 Hz
    samples of a moving object errs by tens of micrometres (0.035 mm on the seed
    scenario's moves: a third of the deviations the report measures), the
    spline by nanometres. Rotation is SLERP (errs < 0.001 deg there).
    """

    t_s: FloatArray
    T_mm: FloatArray  # (n, 3)
    R: Rotation  # n rotations, object to global

    @cached_property
    def _position(self) -> CubicSpline:
        return CubicSpline(self.t_s, self.T_mm, axis=0)

    @cached_property
    def _rotation(self) -> Slerp:
        return Slerp(self.t_s, self.R)

    def _inside(self, t_true_s: FloatArray) -> npt.NDArray[np.bool_]:
        inside: npt.NDArray[np.bool_] = (t_true_s >= self.t_s[0]) & (t_true_s <= self.t_s[-1])
        return inside

    def at(self, t_true_s: FloatArray) -> tuple[FloatArray, FloatArray]:
        """(R (n, 3, 3), T (n, 3) mm) at true times inside the sampled span (NaN outside)."""
        t = np.asarray(t_true_s, dtype=np.float64)
        inside = self._inside(t)
        T = np.full((len(t), 3), np.nan)
        R = np.full((len(t), 3, 3), np.nan)
        if inside.any():
            T[inside] = self._position(t[inside])
            R[inside] = self._rotation(t[inside]).as_matrix()
        return R, T

    def speeds(self, t_true_s: FloatArray) -> FloatArray:
        """Speed (mm/s) of the object origin at true times inside the span (NaN outside)."""
        t = np.asarray(t_true_s, dtype=np.float64)
        inside = self._inside(t)
        speed = np.full(len(t), np.nan)
        if inside.any():
            speed[inside] = np.linalg.norm(self._position(t[inside], 1), axis=1)
        return speed


@dataclass(frozen=True)
class GroundTruth:
    """Truth tracks per object and clock laws per processor."""

    tracks: dict[str, TruthTrack]
    clocks: dict[int, ProcessorClock]

    def missing(self, name: str, processor: int) -> str:
        """Why object ``name`` (times on ``processor``'s clock) has no truth here, or ""."""
        if name not in self.tracks:
            return f"the truth file has no object {name!r}"
        if processor not in self.clocks:
            return f"the truth file has no clock of processor {processor}"
        return ""

    def at(
        self, name: str, processor: int, clock_s: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """True (R, T, speed in mm/s) of object ``name`` at readings ``clock_s`` of
        ``processor``'s clock (NaN where unknown); the clock is inverted once."""
        track = self.tracks.get(name)
        clock = self.clocks.get(processor)
        n = len(clock_s)
        if track is None or clock is None:
            return np.full((n, 3, 3), np.nan), np.full((n, 3), np.nan), np.full(n, np.nan)
        t_true = clock.true_times(np.asarray(clock_s, dtype=np.float64))
        return (*track.at(t_true), track.speeds(t_true))


def load_truth(path: str | Path) -> GroundTruth:
    """Read a `wmps-sim-truth/1` file; `TruthFileError` when it is not usable."""
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise TruthFileError(f"cannot read truth file {path}: {exc}") from exc
    try:
        records = [json.loads(line) for line in lines if line.strip()]
    except ValueError as exc:
        raise TruthFileError(f"{path}: not JSON lines: {exc}") from exc
    if not records or records[0].get("kind") != "header":
        raise TruthFileError(f"{path}: no header line")
    header = records[0]
    if header.get("format") != TRUTH_FORMAT:
        raise TruthFileError(f"{path}: format {header.get('format')!r}, expected {TRUTH_FORMAT}")
    try:
        clocks = {int(pid): _clock(spec) for pid, spec in header["clocks"].items()}
        tracks = _tracks([r for r in records[1:] if r.get("kind") == "pose"])
    except (KeyError, TypeError, ValueError) as exc:
        raise TruthFileError(
            f"{path}: incomplete truth ({exc}); write it with a current `wmps-acq sim --truth`"
        ) from exc
    return GroundTruth(tracks, clocks)


def _clock(spec: dict[str, Any]) -> ProcessorClock:
    boot = float(spec["boot_s"])
    boots = [(boot, 0.0, float(spec["offset_s"]))]
    boots += [(float(r), float(r), 0.0) for r in spec["restarts_s"]]
    return ProcessorClock(float(spec["drift_ppm"]) * 1e-6, tuple(boots))


def _tracks(poses: list[dict[str, Any]]) -> dict[str, TruthTrack]:
    by_object: dict[str, list[dict[str, Any]]] = {}
    for pose in poses:
        by_object.setdefault(str(pose["object"]), []).append(pose)
    tracks = {}
    for name, rows in by_object.items():
        rows.sort(key=lambda r: float(r["t"]))
        if len(rows) < 2:
            raise ValueError(f"object {name!r} has fewer than 2 truth samples")
        tracks[name] = TruthTrack(
            np.array([float(r["t"]) for r in rows]),
            np.array([r["position_mm"] for r in rows], dtype=np.float64),
            Rotation.from_matrix(np.array([r["rotation"] for r in rows], dtype=np.float64)),
        )
    return tracks
