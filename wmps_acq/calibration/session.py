"""From a recording's crossings to bar positions: still windows, averaged scan angles.

A scale-bar session alternates moves and dwells. Only dwells are usable: the
two ends of a moving bar are crossed at different instants, so their angles
describe no single bar pose. A window is *still* when no watched stream
(receiver, transmitter, plane) changes by more than `motion_threshold`
between samples ``lag_s`` apart (a lag, not consecutive revolutions, so a slow
creep at the end of a move accumulates and shows), or by `MOTION_SIGMAS` times
the noise of such a difference where that is larger: period jitter puts
``theta (d_k - d_(k-1))`` on every crossing (`fit_noise`), 13 arcsec 1-sigma on a
difference at 5 ppm and theta = 2 pi, which a fixed 15 arcsec took for motion
(dwells cut to pieces, good samples removed as spikes, sessions refused). The
jitter is measured before any window exists, from the periods the sweeps report
(`measured_period_jitter`). The complement of all
moving intervals, trimmed by ``guard_s`` at both ends and at least
``min_still_s`` long, gives one bar position each; every stream's angles are
averaged over it (circular mean), with sigma ``sigma_single / sqrt(n)``.

Static control receivers are averaged over the whole recording in the same way.
Times are host receive times in seconds (any common clock does); angles rad.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from wmps_acq.calibration.model import CalibrationProblem, ControlPoints, Crossings, Intrinsics
from wmps_acq.errors import CalibrationError
from wmps_acq.geometry import TWO_PI, FloatArray, IntArray, scan_angle

ARCSEC = np.pi / 180.0 / 3600.0
#: An averaged angle is never trusted below this sigma (rate jitter, receiver centring).
SIGMA_FLOOR_RAD = 0.05 * ARCSEC
#: A stream whose scatter in a window exceeds this many sigma_single is not still: dropped.
MAX_SCATTER_FACTOR = 3.0
#: A change of angle is motion (or a spike) beyond this many sigma of its noise, where that
#: is more than the motion threshold (with 2 arcsec and no jitter: 14.1 < 15 arcsec).
MOTION_SIGMAS = 5.0
#: A stream's comparison with its sample `lag_s` later spans a gap of that stream (its
#: receiver hidden from that transmitter) when it spans more than the lag plus this many
#: of the stream's typical steps (its revolution period, at ~30 rev/s 0.1 s more).
GAP_STEPS = 3.0


@dataclass(frozen=True)
class AngleSamples:
    """One row per valid plane crossing of a watched receiver.

    ``receiver`` indexes the caller's receiver list, ``transmitter`` is a row of
    the intrinsics (not an id), ``plane`` 0 or 1, ``theta`` in rad.
    """

    time_s: FloatArray
    receiver: IntArray
    transmitter: IntArray
    plane: IntArray
    theta: FloatArray

    def select(self, mask: NDArray[np.bool_] | IntArray) -> AngleSamples:
        """The rows selected by a boolean mask or an index array."""
        return AngleSamples(self.time_s[mask], self.receiver[mask], self.transmitter[mask],
                            self.plane[mask], self.theta[mask])

    @classmethod
    def from_sweeps(
        cls,
        rows: FloatArray,
        receivers: Sequence[tuple[int, int]],
        transmitter_ids: Sequence[int],
        tick_hz: Mapping[int, float],
        omega_rad_s: Mapping[int, float],
    ) -> tuple[AngleSamples, int, int]:
        """Scan angles (WSP/1 section 1) of the valid planes of known transmitters.

        ``rows`` (N, 8): host time, processor, channel, transmitter id, dt1, dt2,
        period, flags per sweep; ``receivers`` the (processor, channel) of each
        receiver index; ``tick_hz`` per processor; ``omega_rad_s`` the nominal speed
        per transmitter id (for sweeps with an unknown period). Returns the samples,
        the sweeps of unknown transmitters and the invalid angles (both dropped).
        """
        time_s, proc, chan, tx_id, dt1, dt2, period, flags = rows.reshape(-1, 8).T
        index = {p * 256 + c: i for i, (p, c) in enumerate(receivers)}
        receiver = _lookup(proc * 256 + chan, index)
        tx = _lookup(tx_id, {int(t): k for k, t in enumerate(transmitter_ids)})
        known = np.isfinite(tx)
        tick = _lookup(proc, dict(tick_hz))
        omega = _lookup(tx_id, dict(omega_rad_s))
        parts = []
        invalid = 0
        for plane, dt_ticks, bit in ((0, dt1, 1), (1, dt2, 2)):
            theta = scan_angle(dt_ticks, period, tick, omega)
            flagged = known & ((flags.astype(np.int64) & bit) > 0)
            ok = flagged & np.isfinite(theta)
            invalid += int(np.count_nonzero(flagged & ~ok))
            parts.append((time_s[ok], receiver[ok], tx[ok], np.full(int(ok.sum()), plane),
                          theta[ok]))  # fmt: skip
        t, r, k, p, th = (np.concatenate(col) for col in zip(*parts, strict=True))
        samples = cls(t, r.astype(np.int64), k.astype(np.int64), p.astype(np.int64), th)
        return samples, int(np.count_nonzero(~known)), invalid


def _lookup(keys: FloatArray, table: Mapping[int, float]) -> FloatArray:
    """``table[key]`` for an array of integral keys (NaN where absent), one call per key."""
    uniq, inverse = np.unique(keys, return_inverse=True)
    values = np.array([table.get(int(u), np.nan) for u in uniq], dtype=np.float64)
    looked_up: FloatArray = values[inverse]
    return looked_up


@dataclass(frozen=True)
class StillOptions:
    """Still-window detection and the noise model of one crossing (``sigma_single_rad``
    plus relative ``period_jitter``); defaults suit 2 arcsec receivers and 1 s dwells."""

    sigma_single_rad: float = 2.0 * ARCSEC
    period_jitter: float = 0.0
    motion_threshold_rad: float = 15.0 * ARCSEC
    lag_s: float = 0.1
    guard_s: float = 0.02
    min_still_s: float = 0.2


def _wrap(angle: FloatArray) -> FloatArray:
    """Angle differences into [-pi, pi)."""
    wrapped: FloatArray = np.mod(angle + np.pi, TWO_PI) - np.pi
    return wrapped


def crossing_noise(theta: FloatArray, options: StillOptions) -> FloatArray:
    """1-sigma of one crossing's angle (rad): its own noise and the period jitter's
    ``theta (d_k - d_(k-1))``."""
    noise: FloatArray = np.sqrt(
        options.sigma_single_rad**2 + 2.0 * (options.period_jitter * theta) ** 2
    )
    return noise


def motion_thresholds(theta: FloatArray, options: StillOptions) -> FloatArray:
    """Per crossing at ``theta``: the change of angle to another crossing of its stream
    that counts as motion: the motion threshold, or `MOTION_SIGMAS` sigma of the change
    where more (two revolutions' jitter terms share a period when adjacent: 6, not 4,
    ``(jitter theta)^2``)."""
    change = np.sqrt(
        2.0 * options.sigma_single_rad**2 + 6.0 * (options.period_jitter * theta) ** 2
    )
    out: FloatArray = np.maximum(options.motion_threshold_rad, MOTION_SIGMAS * change)
    return out


def measured_period_jitter(rows: FloatArray) -> float:
    """The relative period jitter (1-sigma, revolution to revolution) of the most jittery
    transmitter, from the periods the sweeps report (``rows`` as `AngleSamples.from_sweeps`
    takes them; 0 where none is reported).

    Successive sweeps of one receiver and transmitter are distinct revolutions, whose
    relative period deviations differ by ``sqrt(2) jitter``; a robust spread (MAD)
    ignores a missed strobe's doubled period. Motion does not enter: the period is the
    transmitter's, whatever the receiver does.
    """
    _, proc, chan, tx_id, _, _, period, _ = rows.reshape(-1, 8).T
    known = period > 0
    stream = (proc * 256 + chan) * 65536 + tx_id
    order = np.lexsort((rows.reshape(-1, 8)[:, 0], stream))
    order = order[known[order]]
    same = stream[order][1:] == stream[order][:-1]
    p = period[order]
    change = (p[1:] - p[:-1])[same] / p[1:][same]
    tx = tx_id[order][1:][same]
    jitter = 0.0
    for t in np.unique(tx):
        c = change[tx == t]
        if c.size >= 10:
            mad = float(np.median(np.abs(c - np.median(c))))
            jitter = max(jitter, 1.4826 * mad / np.sqrt(2.0))
    return jitter


def _streams(samples: AngleSamples) -> IntArray:
    """A stream id per sample (receiver, transmitter, plane)."""
    key = (samples.receiver * 256 + samples.transmitter) * 2 + samples.plane
    _, stream = np.unique(key, return_inverse=True)
    ids: IntArray = stream.astype(np.int64)
    return ids


def despike(samples: AngleSamples, options: StillOptions) -> tuple[AngleSamples, int]:
    """Samples without isolated spikes (reflections), and how many were removed.

    A sample is a spike when it differs by more than the motion threshold from both its
    neighbours in its stream while they agree with each other: one wrong revolution,
    not motion. Without this a single reflection would cut a dwell in two.
    """
    if len(samples.time_s) < 3:
        return samples, 0
    stream = _streams(samples)
    order = np.lexsort((samples.time_s, stream))
    th, st = samples.theta[order], stream[order]
    inner = np.arange(1, len(th) - 1)
    thr = motion_thresholds(th[inner], options)
    same = (st[inner - 1] == st[inner]) & (st[inner + 1] == st[inner])
    spike = (
        same
        & (np.abs(_wrap(th[inner] - th[inner - 1])) > thr)
        & (np.abs(_wrap(th[inner + 1] - th[inner])) > thr)
        & (np.abs(_wrap(th[inner + 1] - th[inner - 1])) <= thr)
    )
    keep = np.ones(len(th), dtype=bool)
    keep[order[inner[spike]]] = False
    return samples.select(keep), int(spike.sum())


def still_windows(samples: AngleSamples, options: StillOptions) -> list[tuple[float, float]]:
    """``(start, end)`` host times of the still windows of the watched receivers."""
    if len(samples.time_s) == 0:
        return []
    stream = _streams(samples)
    order = np.lexsort((samples.time_s, stream))
    t, th, st = samples.time_s[order], samples.theta[order], stream[order]
    # For every sample, the first sample of its stream at least lag_s later: one sorted key
    # (stream, time) with streams spaced further apart than the recording lasts.
    span = float(t.max() - t.min()) + 2.0 * options.lag_s + 1.0
    key = st * span + (t - t.min())
    later = np.searchsorted(key, key + options.lag_s)
    ok = later < len(t)
    ok[ok] &= st[later[ok]] == st[ok]
    i = np.flatnonzero(ok)
    j = later[i]
    moving = np.abs(_wrap(th[j] - th[i])) > motion_thresholds(th[i], options)
    across = (t[j] - t[i]) > options.lag_s + GAP_STEPS * _typical_steps(t, st)[st[i]]
    starts, ends = t[i[moving & ~across]], t[j[moving & ~across]]
    cuts = list(zip(starts.tolist(), ends.tolist(), strict=True))
    cuts += _silences_moved_across(samples.time_s, t[i[moving & across]], t[j[moving & across]],
                                   options.lag_s)
    t0, t1 = float(samples.time_s.min()), float(samples.time_s.max())
    cuts.sort()
    windows = []
    cursor = t0
    for a, b in [*cuts, (t1, t1)]:
        if a > cursor:
            lo, hi = cursor + options.guard_s, a - options.guard_s
            if hi - lo >= options.min_still_s:
                windows.append((lo, hi))
        cursor = max(cursor, b)
    return windows


def _typical_steps(t: FloatArray, stream: IntArray) -> FloatArray:
    """Per stream id, the median time between its successive samples (``t`` sorted by
    stream, then time): its revolution period where it is seen."""
    same = stream[1:] == stream[:-1]
    step, owner = np.diff(t)[same], stream[1:][same]
    typical = np.zeros(int(stream.max()) + 1)
    for s in np.unique(owner):
        typical[s] = np.median(step[owner == s])
    return typical


def _silences_moved_across(
    time_s: FloatArray, starts: FloatArray, ends: FloatArray, gap_s: float
) -> list[tuple[float, float]]:
    """The silences of the whole session (no sample of any stream for more than ``gap_s``,
    the motion test's lag) inside a gap of a stream that moved across its gap (``starts``,
    ``ends``).

    A stream's gap (its receiver hidden from that transmitter while the bar dwells) does
    not say when it moved: the streams seen meanwhile do, and cutting the whole gap lost
    the dwells inside it (3 of 40 positions in a four-transmitter cell). Only where no
    stream was seen (a recording's damaged stretch) can the bar have moved unseen.
    """
    t = np.sort(time_s)
    quiet = np.flatnonzero(np.diff(t) > gap_s)
    lo, hi = t[quiet], t[quiet + 1]
    if not len(starts) or not len(lo):
        return []
    # a silence is inside a gap when a gap that starts no later ends no earlier: the latest
    # end among the gaps started by then (sorted, not the all-pairs table: a slow cell has
    # a silence every revolution)
    order = np.argsort(starts)
    latest_end = np.maximum.accumulate(ends[order])
    k = np.searchsorted(starts[order], lo, side="right") - 1
    hit = (k >= 0) & (latest_end[np.maximum(k, 0)] >= hi)
    return list(zip(lo[hit].tolist(), hi[hit].tolist(), strict=True))


@dataclass(frozen=True)
class Averages:
    """Mean angle per (window, receiver, transmitter, plane) with its count, scatter about
    the mean and drift (the fitted linear trend's change over the window), all rad;
    ``drift_lever`` turns a single-crossing sigma into the drift's sigma (window length
    over the root sum of squared time deviations)."""

    window: IntArray
    receiver: IntArray
    transmitter: IntArray
    plane: IntArray
    theta: FloatArray
    count: IntArray
    scatter_rad: FloatArray
    drift_rad: FloatArray
    drift_lever: FloatArray

    def select(self, mask: NDArray[np.bool_]) -> Averages:
        """The rows selected by a boolean mask."""
        return Averages(self.window[mask], self.receiver[mask], self.transmitter[mask],
                        self.plane[mask], self.theta[mask], self.count[mask],
                        self.scatter_rad[mask], self.drift_rad[mask], self.drift_lever[mask])


def _moments(
    group: IntArray, theta: FloatArray, time_s: FloatArray, n: int
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """Per group: count, circular mean, scatter about it, slope of the deviations against
    time (rad/s) and the sum of squared time deviations (s^2)."""
    count = np.bincount(group, minlength=n).astype(np.float64)
    mean = np.mod(np.arctan2(np.bincount(group, np.sin(theta), n),
                             np.bincount(group, np.cos(theta), n)), TWO_PI)
    dev = _wrap(theta - mean[group])
    scatter = np.sqrt(np.bincount(group, dev**2, n) / np.maximum(count - 1, 1))
    dt = time_s - (np.bincount(group, time_s, n) / np.maximum(count, 1))[group]
    var_t = np.bincount(group, dt**2, n).astype(np.float64)
    slope = np.bincount(group, dt * dev, n) / np.where(var_t > 0, var_t, np.inf)
    return count, mean.astype(np.float64), scatter.astype(np.float64), slope, var_t


def average(
    samples: AngleSamples, windows: list[tuple[float, float]],
    options: StillOptions | None = None,
) -> Averages:
    """Circular means of every stream over every window (samples outside are ignored).

    With ``options``, samples further than their `motion_thresholds` from their
    stream's median in the window (reflections next to motion, which `despike`
    leaves) are left out of the mean.
    """
    if not windows:
        empty = np.zeros(0, dtype=np.int64)
        zero = np.zeros(0)
        return Averages(empty, empty, empty, empty, zero, empty, zero, zero, zero)
    edges = np.array(windows).ravel()
    slot = np.searchsorted(edges, samples.time_s, side="right") - 1
    inside = (slot >= 0) & (slot % 2 == 0) & (slot < len(edges))
    s = samples.select(inside)
    window = slot[inside] // 2
    key = ((window * 65536 + s.receiver) * 256 + s.transmitter) * 2 + s.plane
    uniq, group = np.unique(key, return_inverse=True)
    n = len(uniq)
    count, mean, _, _, _ = _moments(group, s.theta, s.time_s, n)
    # The (lower) median deviation of each group re-centres it before rejecting.
    dev = _wrap(s.theta - mean[group])
    order = np.lexsort((dev, group))
    first = np.cumsum(count).astype(np.int64) - count.astype(np.int64)
    median = dev[order[first + (count.astype(np.int64) - 1) // 2]]
    reject = np.inf if options is None else motion_thresholds(s.theta, options)
    keep = np.abs(dev - median[group]) <= reject
    count, mean, scatter, slope, var_t = _moments(group[keep], s.theta[keep], s.time_s[keep], n)
    present = count > 0
    duration = np.diff(np.array(windows), axis=1)[:, 0]
    plane = uniq % 2
    rest = uniq // 2
    win = (rest // 256) // 65536
    return Averages(
        window=win[present],
        receiver=((rest // 256) % 65536)[present],
        transmitter=(rest % 256)[present],
        plane=plane[present],
        theta=mean[present],
        count=count[present].astype(np.int64),
        scatter_rad=scatter[present],
        drift_rad=(slope * duration[win])[present],
        drift_lever=(duration[win] / np.sqrt(np.where(var_t > 0, var_t, np.inf)))[present],
    )


def drop_creeping(averages: Averages, options: StillOptions) -> tuple[Averages, int]:
    """Averages without the windows in which any stream drifted by more than the motion
    threshold (a bar creeping too slowly for the lag test) plus three sigma of the drift
    estimate (a trend through few noisy samples is no creep), and how many were dropped."""
    noise = crossing_noise(averages.theta, options)
    limit = options.motion_threshold_rad + 3.0 * noise * averages.drift_lever
    creeping = np.unique(averages.window[np.abs(averages.drift_rad) > limit])
    return averages.select(~np.isin(averages.window, creeping)), len(creeping)


@dataclass(frozen=True)
class ControlObservations:
    """Static control receivers: their averages over the recording (``receiver`` i is
    control point i), known gauge coordinates (M, 3) mm and 1-sigma (M,) mm."""

    averages: Averages
    xyz_mm: FloatArray
    sigma_mm: FloatArray


def fit_noise(averages: Averages, options: StillOptions) -> StillOptions:
    """The single-crossing noise fitted to the streams' scatter: ``s^2 = sigma^2 + b theta^2``.

    The ``b theta^2`` term is period jitter: a scan angle divides by the previous
    revolution's period, so one crossing errs by ``theta (d_k - d_(k-1))``
    (relative period deviations d, ``b = 2 jitter^2``). Returns ``options`` with
    ``sigma_single_rad`` and ``period_jitter`` set, or unchanged when fewer than
    20 degrees of freedom are available. Streams scattering more than five times
    the median (a bar still creeping) are left out.
    """
    if len(averages.scatter_rad) == 0:  # no still stream at all (the median of none warns)
        return options
    quiet = averages.scatter_rad <= 5.0 * float(np.median(averages.scatter_rad))
    dof = np.where(quiet, np.maximum(averages.count - 1, 0), 0).astype(np.float64)
    if dof.sum() < 20:
        return options
    s2, t2 = averages.scatter_rad**2, averages.theta**2
    A = np.stack([np.ones_like(dof), t2], 1) * np.sqrt(dof)[:, None]
    (a, b), *_ = np.linalg.lstsq(A, s2 * np.sqrt(dof), rcond=None)
    if b < 0.0:  # no visible jitter: the floor alone
        a, b = float(np.sum(dof * s2) / dof.sum()), 0.0
    elif a < 0.0:  # no visible floor: the jitter alone
        a, b = 0.0, float(np.sum(dof * s2 * t2) / np.sum(dof * t2 * t2))
    return dataclasses.replace(options, sigma_single_rad=float(np.sqrt(a)),
                               period_jitter=float(np.sqrt(b / 2.0)))


def mean_sigma(theta: FloatArray, count: IntArray, options: StillOptions) -> FloatArray:
    """1-sigma of a mean of ``count`` crossings at angle theta (rad): the independent noise
    averages down as 1/sqrt(n); the jitter telescopes over consecutive revolutions
    (``sum(d_k - d_(k-1)) = d_n - d_0``), so it averages down as 1/n."""
    n = count.astype(np.float64)
    var = options.sigma_single_rad**2 / n + 2.0 * (options.period_jitter * theta / n) ** 2
    sigma: FloatArray = np.maximum(np.sqrt(var), SIGMA_FLOOR_RAD)
    return sigma


def build_problem(
    intrinsics: Intrinsics,
    bar: Averages,
    bar_receivers: tuple[int, int],
    bar_length_mm: float,
    bar_sigma_mm: float,
    reference: int,
    options: StillOptions,
    control: ControlObservations | None = None,
    bar_length_std_mm: float = 0.0,
) -> CalibrationProblem:
    """The calibration problem of averaged bar windows (and control receivers);
    ``bar_length_std_mm`` the bar length's own 1-sigma (`CalibrationProblem`).

    Points: window w gives points 2w (first bar receiver) and 2w+1; control
    receiver i (the ``receiver`` index of ``control``) gives point 2W + i.
    Streams that scatter more than `MAX_SCATTER_FACTOR` sigma are dropped.
    """
    n_windows = int(bar.window.max()) + 1 if len(bar.window) else 0
    if n_windows == 0:
        raise CalibrationError(
            "the recording has no still bar positions: the bar receivers were never seen "
            "at rest (at least "
            f"{options.min_still_s:.1f} s) by the transmitters"
        )
    on_bar = np.isin(bar.receiver, bar_receivers)
    point = 2 * bar.window + (bar.receiver == bar_receivers[1])
    parts = [(bar, point, on_bar)]
    n_control = 0 if control is None else len(control.xyz_mm)
    if control is not None:
        ctl_avg = control.averages
        parts.append((ctl_avg, 2 * n_windows + ctl_avg.receiver, np.ones(len(ctl_avg.theta), bool)))
    rows = []
    for avg, pts, keep in parts:
        quiet = avg.scatter_rad <= MAX_SCATTER_FACTOR * crossing_noise(avg.theta, options)
        sel = keep & (quiet | (avg.count < 3))
        sigma = mean_sigma(avg.theta[sel], avg.count[sel], options)
        rows.append((pts[sel], avg.transmitter[sel], avg.plane[sel], avg.theta[sel], sigma))
    point_all, tx, plane, theta, sigma = (np.concatenate(col) for col in zip(*rows, strict=True))
    ctl = None
    if control is not None:
        ctl = ControlPoints(2 * n_windows + np.arange(n_control), control.xyz_mm,
                            control.sigma_mm)
    return CalibrationProblem(
        intrinsics=intrinsics,
        crossings=Crossings(point_all.astype(np.int64), tx.astype(np.int64),
                            plane.astype(np.int64), theta, sigma),
        n_points=2 * n_windows + n_control,
        bar_a=np.arange(0, 2 * n_windows, 2),
        bar_b=np.arange(1, 2 * n_windows, 2),
        bar_length_mm=bar_length_mm,
        bar_sigma_mm=bar_sigma_mm,
        reference=reference,
        control=ctl,
        bar_length_std_mm=bar_length_std_mm,
    )
