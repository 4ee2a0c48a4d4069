"""The report's numbers: per-axis deviations of each method and visibility (pure, no I/O).

A deviation is *method minus reference* on each of the six axes the seed paper
plots (Figs. 5-8): position x, y, z in mm (T of ``P_g = R P_o + T``) and the
angles omega, phi, kappa in degrees (``R = Rz(kappa) Ry(phi) Rx(omega)``, the
service contract's convention), angle differences wrapped to (-180, 180]. The
reference is the ground truth at the pose's instant when one is given, else
the conventional method's pose of the same cycle, as in the paper (a cycle the
reference did not solve has no deviation).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from wmps_acq.geometry import FloatArray
from wmps_acq.payloads import rotation_fields
from wmps_acq.report.solve import ObjectRuns, PoseRow
from wmps_acq.report.truth import GroundTruth

#: The six axes, in column order of every deviation array.
AXES = ("x_mm", "y_mm", "z_mm", "omega_deg", "phi_deg", "kappa_deg")
#: Name of the reference when it is the ground truth ...
TRUTH = "truth"
#: ... and the method that is the reference without it, as in the seed paper.
REFERENCE_METHOD = "conventional"
#: A pose counts as taken while still when the true speed is below this (mm/s) ...
STILL_SPEED_MM_S = 1.0
#: ... or, without truth, when the reference moved less than this (mm) to each
#: neighbouring cycle (about five times the single-cycle scatter of a still target).
STILL_STEP_MM = 0.5
#: Cycles apart that still count as neighbours for that test.
STILL_NEIGHBOUR_CYCLES = 2


@dataclass(frozen=True)
class Deviations:
    """Deviations of one method's poses of one object from the reference."""

    object: str
    method: str
    reference: str
    t_s: FloatArray  # (n,) pose times, s on the object's processor clock
    values: FloatArray  # (n, 6) in AXES order
    still: np.ndarray  # (n,) bool: the object stood still at that pose
    poses: int  # poses the method gave (compared or not)
    cycles: int  # cycles the object had


@dataclass(frozen=True)
class SummaryRow:
    """Statistics of one (object, method, axis) deviation series."""

    object: str
    method: str
    reference: str
    #: "all" compared poses, or only those of a "still" object.
    subset: str
    axis: str
    n: int
    mean: float
    std: float
    rms: float
    max_abs: float
    #: Poses the method determined and cycles the object had: ``n`` counts only the
    #: compared ones, so these say how many cycles a method failed or could not be compared.
    poses: int
    cycles: int


def wrap_deg(angle_deg: FloatArray) -> FloatArray:
    """Angles wrapped into (-180, 180] degrees."""
    wrapped: FloatArray = 180.0 - np.mod(180.0 - angle_deg, 360.0)
    return wrapped


def _axes(rows: list[PoseRow]) -> FloatArray:
    if not rows:
        return np.empty((0, 6))
    return np.array([(*r.position_mm, *r.opk_deg) for r in rows], dtype=np.float64)


def _difference(a: FloatArray, b: FloatArray) -> FloatArray:
    d = a - b
    d[:, 3:] = wrap_deg(d[:, 3:])
    return d


def against_method(runs: ObjectRuns, method: str, reference: str) -> Deviations:
    """``method`` minus ``reference`` (another method), cycle by cycle."""
    rows = runs.poses[method]
    ref = runs.poses[reference]
    slot = {r.cycle: i for i, r in enumerate(ref)}
    paired = [(r, slot[r.cycle]) for r in rows if r.cycle in slot]
    values = _difference(_axes([p for p, _ in paired]), _axes([ref[i] for _, i in paired]))
    t = np.array([p.t_s for p, _ in paired], dtype=np.float64)
    still = np.array([_still_reference(ref, i) for _, i in paired], dtype=bool)
    return Deviations(runs.name, method, reference, t, values, still, len(rows), len(runs.cycles))


def _still_reference(ref: list[PoseRow], i: int) -> bool:
    """True when the reference pose ``i`` barely moved to its neighbouring cycles."""
    here = np.array(ref[i].position_mm)
    steps = [
        float(np.linalg.norm(np.array(ref[j].position_mm) - here))
        for j in (i - 1, i + 1)
        if 0 <= j < len(ref) and abs(ref[j].cycle - ref[i].cycle) <= STILL_NEIGHBOUR_CYCLES
    ]
    return bool(steps) and max(steps) < STILL_STEP_MM


def against_truth(runs: ObjectRuns, method: str, truth: GroundTruth) -> Deviations:
    """``method`` minus the ground truth at each pose's instant (mapped to true time)."""
    rows = runs.poses[method]
    t = np.array([r.t_s for r in rows], dtype=np.float64)
    R_true, T_true, speed = truth.at(runs.name, runs.reference_processor, t)
    known = np.isfinite(T_true).all(axis=1)
    true_axes = np.array(
        [(*T_true[i], *rotation_fields(R_true[i])[1]) for i in np.flatnonzero(known)],
        dtype=np.float64,
    ).reshape(-1, 6)
    values = _difference(_axes([rows[i] for i in np.flatnonzero(known)]), true_axes)
    still = speed[known] < STILL_SPEED_MM_S
    return Deviations(
        runs.name, method, TRUTH, t[known], values, still, len(rows), len(runs.cycles)
    )


def all_deviations(runs: ObjectRuns, truth: GroundTruth | None) -> list[Deviations]:
    """Every method against the reference (the reference method itself left out)."""
    if truth is not None:
        return [against_truth(runs, m, truth) for m in runs.poses]
    return [against_method(runs, m, REFERENCE_METHOD) for m in runs.poses if m != REFERENCE_METHOD]


def summarize(deviations: list[Deviations]) -> list[SummaryRow]:
    """Mean, standard deviation, RMS and largest magnitude per axis, over all compared
    poses and over those taken while the object stood still."""
    rows = []
    for d in deviations:
        for subset, mask in (("all", np.ones(len(d.t_s), dtype=bool)), ("still", d.still)):
            for k, axis in enumerate(AXES):
                rows.append(_stats(d, subset, axis, d.values[mask, k]))
    return rows


def _stats(d: Deviations, subset: str, axis: str, v: FloatArray) -> SummaryRow:
    n = len(v)
    nan = float("nan")
    return SummaryRow(
        d.object,
        d.method,
        d.reference,
        subset,
        axis,
        n,
        float(np.mean(v)) if n else nan,
        float(np.std(v, ddof=1)) if n > 1 else nan,
        float(np.sqrt(np.mean(v**2))) if n else nan,
        float(np.max(np.abs(v))) if n else nan,
        d.poses,
        d.cycles,
    )


@dataclass(frozen=True)
class Coverage:
    """One object's cycles and the poses each method determined in them.

    Each method's statistics are over its own poses, so where these counts
    differ the methods were compared on different cycles; the table says so
    instead of letting a method that failed in half the cycles look as good
    as one that never failed. ``note`` says why nothing could be compared.
    """

    reference: str
    cycles: int
    poses: dict[str, int]
    note: str


def coverage(runs: ObjectRuns, truth: GroundTruth | None) -> Coverage:
    """Cycles, poses per method (the reference method included) and a note of one object."""
    poses = {m: len(rows) for m, rows in runs.poses.items()}
    if truth is None:
        return Coverage(REFERENCE_METHOD, len(runs.cycles), poses, "")
    return Coverage(
        TRUTH, len(runs.cycles), poses, truth.missing(runs.name, runs.reference_processor)
    )


@dataclass(frozen=True)
class Visibility:
    """Per cycle, which (receiver, transmitter) pairs delivered a plane."""

    t_s: FloatArray  # (cycles,)
    labels: list[str]  # "receiver / T<id>" per row
    seen: np.ndarray  # (pairs, cycles) bool
    receivers_per_transmitter: dict[int, FloatArray]  # id -> (cycles,) receivers seen


def visibility(runs: ObjectRuns) -> Visibility:
    """The visibility matrix of one object, rows ordered by receiver then transmitter."""
    transmitters = runs.transmitters()
    pairs = [(r, tx) for r in range(len(runs.receivers)) for tx in transmitters]
    seen = np.array([[p in c.pairs for c in runs.cycles] for p in pairs], dtype=bool)
    seen = seen.reshape(len(pairs), len(runs.cycles))
    per_tx = {
        tx: seen[[i for i, (_, t) in enumerate(pairs) if t == tx]].sum(axis=0).astype(np.float64)
        for tx in transmitters
    }
    labels = [f"{runs.receivers[r]} / T{tx}" for r, tx in pairs]
    t = np.array([c.t_s for c in runs.cycles], dtype=np.float64)
    return Visibility(t, labels, seen, per_tx)
