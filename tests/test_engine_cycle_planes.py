"""`planes_from_cycle`: one row per valid crossing, in a fixed order, discards counted.

Expected rows are written out by hand from the module's contract (plane 1 rows
of every sweep first, then plane 2 rows; scan angle ``2 pi dt / period``, or the
nominal speed when the period is unknown), and compared with the geometry's
own plane of each crossing.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tests.seed_setup import load_seed_setup
from wmps_acq.engine._planes_kernel import planes_per_receiver
from wmps_acq.engine.cycle_planes import (
    SAME_REVOLUTION_S,
    WEAK_SIGNAL_NOISE_FACTOR,
    planes_from_cycle,
)
from wmps_acq.geometry import FloatArray, IntArray, TransmitterArray

SETUP = load_seed_setup()
SIGMA = 1e-5
#: The second transmitter with a nominal speed (its angle without a period), the first without.
ARRAY = TransmitterArray(
    [SETUP.array.transmitters[0], replace(SETUP.array.transmitters[1], speed_rpm=3000.0)]
)


@dataclass(frozen=True)
class Cycle:
    receiver: IntArray
    transmitter: IntArray
    t_sync_s: FloatArray
    dt1_s: FloatArray
    dt2_s: FloatArray
    period_s: FloatArray
    valid1: NDArray[np.bool_]
    valid2: NDArray[np.bool_]
    weak: NDArray[np.bool_]
    period_change_rms: FloatArray


def test_rows_order_angles_and_discards() -> None:
    tx1, tx2 = (int(i) for i in ARRAY.ids[:2])
    period = 0.02
    cycle = Cycle(
        receiver=np.array([0, 1, 2, 3, 4]),
        transmitter=np.array([tx1, tx2, 99, tx1, tx2]),  # 99: not calibrated
        t_sync_s=np.array([10.0, 10.1, 10.2, 10.3, 10.4]),
        dt1_s=np.array([0.001, 0.002, 0.003, 0.025, 0.004]),  # 0.025 >= period: invalid
        dt2_s=np.array([0.011, 0.012, 0.013, 0.014, 0.015]),
        period_s=np.array([period, period, period, period, 0.0]),  # 0: nominal speed
        valid1=np.array([True, True, True, True, False]),
        valid2=np.array([True, False, True, True, True]),
        weak=np.array([False, True, False, False, False]),
        period_change_rms=np.zeros(5),
    )
    planes, discards = planes_from_cycle(cycle, ARRAY, SIGMA)
    assert (discards.unknown_transmitter, discards.invalid_angle) == (2, 1)
    # plane 1 of sweeps 0, 1; then plane 2 of sweeps 0, 3, 4
    sweeps = [0, 1, 0, 3, 4]
    assert planes.receiver.tolist() == sweeps
    assert planes.plane.tolist() == [1, 1, 2, 2, 2]
    assert planes.transmitter.tolist() == [tx1, tx2, tx1, tx1, tx2]
    dt = np.array([0.001, 0.002, 0.011, 0.014, 0.015])
    omega = ARRAY.omega_nominal_rad_s[ARRAY.index_of(tx2)]
    theta = np.append(2 * np.pi * dt[:4] / period, omega * dt[4])
    rows = ARRAY.indices_of(planes.transmitter)
    normals, offsets, tangents, pivots = ARRAY.planes(rows, planes.plane - 1, theta)
    np.testing.assert_allclose(planes.normals, normals, rtol=0, atol=1e-12)
    np.testing.assert_allclose(planes.offsets, offsets, rtol=0, atol=1e-9)
    np.testing.assert_allclose(planes.tangents, tangents, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(planes.pivots, pivots)
    np.testing.assert_allclose(planes.time_s, cycle.t_sync_s[sweeps] + dt, rtol=0, atol=1e-12)
    expected_sigma = [SIGMA, SIGMA * WEAK_SIGNAL_NOISE_FACTOR, SIGMA, SIGMA, SIGMA]
    np.testing.assert_allclose(planes.sigma_theta_rad, expected_sigma, rtol=1e-12)


def test_a_cycle_of_other_dtypes_gives_the_planes_of_its_float64_values() -> None:
    """A caller's own cycle (float32 times, int32 ids, 0/1 flags) is read converted, as
    the same values in the assembler's dtypes would be."""
    tx1, tx2 = (int(i) for i in ARRAY.ids[:2])
    floats = {
        "t_sync_s": np.array([10.0, 10.1, 10.3]), "dt1_s": np.array([0.001, 0.002, 0.004]),
        "dt2_s": np.array([0.011, 0.012, 0.015]), "period_s": np.array([0.02, 0.02, 0.0]),
        "period_change_rms": np.array([1e-6, 0.0, 2e-6]),
    }  # fmt: skip
    flags = {"valid1": [1, 1, 0], "valid2": [1, 0, 1], "weak": [0, 1, 0]}
    narrow_fields: dict[str, Any] = {
        "receiver": np.array([0, 1, 2], dtype=np.int32),
        "transmitter": np.array([tx1, tx2, tx2], dtype=np.int32),
        **{k: v.astype(np.float32) for k, v in floats.items()},
        **{k: np.array(v, dtype=np.uint8) for k, v in flags.items()},
    }
    wide_fields: dict[str, Any] = {
        "receiver": np.array([0, 1, 2]), "transmitter": np.array([tx1, tx2, tx2]),
        **{k: narrow_fields[k].astype(np.float64) for k in floats},
        **{k: np.array(v, dtype=bool) for k, v in flags.items()},
    }  # fmt: skip
    narrow, wide = Cycle(**narrow_fields), Cycle(**wide_fields)
    got, got_discards = planes_from_cycle(narrow, ARRAY, SIGMA, None)
    want, want_discards = planes_from_cycle(wide, ARRAY, SIGMA, None)
    assert len(want) == 4
    assert got_discards == want_discards
    for name in ("normals", "offsets", "tangents", "pivots", "time_s", "sigma_theta_rad",
                 "receiver", "transmitter", "plane"):  # fmt: skip
        assert np.array_equal(getattr(got, name), getattr(want, name)), name
    assert got.jitter is not None
    assert want.jitter is not None
    assert np.array_equal(got.jitter.shared_rad, want.jitter.shared_rad)


def test_an_empty_cycle_gives_no_rows() -> None:
    empty_i, empty_f = np.zeros(0, dtype=np.int64), np.zeros(0)
    empty_b = np.zeros(0, dtype=bool)
    cycle = Cycle(
        empty_i, empty_i, empty_f, empty_f, empty_f, empty_f, empty_b, empty_b, empty_b, empty_f
    )
    planes, discards = planes_from_cycle(cycle, ARRAY, SIGMA)
    assert len(planes) == 0
    assert (discards.unknown_transmitter, discards.invalid_angle) == (0, 0)


def test_period_jitter_is_shared_by_the_crossings_of_one_revolution() -> None:
    """Each revolution's crossings share ``sqrt(2) jitter theta`` of their noise: rows of
    one transmitter's strobe share a label (also when two processors' aligned clocks put
    that strobe microseconds apart), another revolution or transmitter gets its own; the
    marginal sigma is the hypot of the own and the shared part. Without jitter, no labels."""
    tx1, tx2 = (int(i) for i in ARRAY.ids[:2])
    period, jitter = 0.02, 3e-6
    cycle = Cycle(
        receiver=np.array([0, 1, 2, 0, 1, 2]),
        # tx1: one revolution, receiver 2's strobe via another processor 4 us off;
        # tx2: two revolutions (it spins faster than the cycle's reference)
        transmitter=np.array([tx1, tx1, tx1, tx2, tx2, tx2]),
        t_sync_s=np.array([10.0, 10.0, 10.000004, 10.003, 10.003, 10.0215]),
        dt1_s=np.array([0.001, 0.002, 0.003, 0.004, 0.005, 0.006]),
        dt2_s=np.array([0.011, 0.012, 0.013, 0.014, 0.015, 0.016]),
        period_s=np.full(6, period),
        valid1=np.ones(6, dtype=bool),
        valid2=np.array([True, True, False, True, True, True]),
        weak=np.array([False, True, False, False, False, False]),
        period_change_rms=np.zeros(6),  # not measured: only period_jitter=None reads it
    )
    planes, _ = planes_from_cycle(cycle, ARRAY, SIGMA, period_jitter=jitter)
    assert planes.jitter is not None
    # rows: plane 1 of sweeps 0..5, then plane 2 of sweeps 0, 1, 3, 4, 5
    sweeps = [0, 1, 2, 3, 4, 5, 0, 1, 3, 4, 5]
    revolution_of_sweep = [0, 0, 0, 1, 1, 2]
    labels = planes.jitter.revolution.tolist()
    assert set(labels) == {0, 1, 2}  # dense
    for a, sa in enumerate(sweeps):
        for b, sb in enumerate(sweeps):
            assert (labels[a] == labels[b]) == (revolution_of_sweep[sa] == revolution_of_sweep[sb])
    dt = np.concatenate([cycle.dt1_s, cycle.dt2_s[[0, 1, 3, 4, 5]]])
    shared = np.sqrt(2.0) * jitter * 2 * np.pi * dt / period
    own = SIGMA * np.where(cycle.weak[sweeps], WEAK_SIGNAL_NOISE_FACTOR, 1.0)
    np.testing.assert_allclose(planes.jitter.shared_rad, shared, rtol=1e-12)
    np.testing.assert_allclose(planes.jitter.plain_rad, own, rtol=1e-12)
    np.testing.assert_allclose(planes.sigma_theta_rad, np.hypot(own, shared), rtol=1e-12)
    assert planes_from_cycle(cycle, ARRAY, SIGMA)[0].jitter is None
    # "auto": each row's measured relative period change instead (0: not measured yet)
    change = np.array([2e-6, 2e-6, 2e-6, 0.0, 0.0, 0.0])
    measured, _ = planes_from_cycle(
        replace(cycle, period_change_rms=change), ARRAY, SIGMA, period_jitter=None
    )
    assert measured.jitter is not None
    theta = 2 * np.pi * dt / period
    np.testing.assert_allclose(measured.jitter.shared_rad, change[sweeps] * theta, rtol=1e-12)
    np.testing.assert_array_equal(measured.jitter.revolution, planes.jitter.revolution)
    assert planes_from_cycle(cycle, ARRAY, SIGMA, period_jitter=None)[0].jitter is None


def test_revolution_labels_follow_transmitter_then_strobe_on_a_large_cycle() -> None:
    """Labels are dense in the order of (transmitter, strobe time), a new one wherever the
    transmitter changes or the strobe moves on by more than `SAME_REVOLUTION_S`: checked
    against numpy's stable sort of the same keys, on cycles of the large load's shape
    (rows receiver by receiver, as the assembler orders them; 16 transmitters, some with
    two revolutions in the cycle; each strobe seen through aligned clocks microseconds
    apart; a few sweeps missing)."""
    array = TransmitterArray(
        [replace(SETUP.array.transmitters[k % 2], id=10 + k) for k in range(16)]
    )
    rng = np.random.default_rng(7)
    for _ in range(20):
        revolutions = [
            10.0 + rng.uniform(0.0, 0.02) + 0.021 * np.arange(rng.integers(1, 3))
            for _ in range(16)
        ]
        rows = [
            (r, k, strobe + rng.uniform(-4e-6, 4e-6))
            for r in range(8)
            for k in range(16)
            for strobe in revolutions[k]
            if rng.random() < 0.9
        ]
        receiver, tx_row, t_sync = (np.array(column) for column in zip(*rows, strict=True))
        n = len(rows)
        cycle = Cycle(
            receiver=receiver, transmitter=array.ids[tx_row], t_sync_s=t_sync,
            dt1_s=np.full(n, 0.004), dt2_s=np.full(n, 0.012), period_s=np.full(n, 0.02),
            valid1=np.ones(n, dtype=bool), valid2=np.ones(n, dtype=bool),
            weak=np.zeros(n, dtype=bool), period_change_rms=np.zeros(n),
        )  # fmt: skip
        planes, _ = planes_from_cycle(cycle, array, SIGMA, period_jitter=3e-6)
        assert planes.jitter is not None
        tx_rows, strobes = np.tile(tx_row, 2), np.tile(t_sync, 2)  # plane 1 rows, then 2
        order = np.lexsort((strobes, tx_rows))  # stable: by transmitter, then strobe
        expected = np.empty(2 * n, dtype=np.int64)
        label = 0
        for i, k in enumerate(order):
            if i and (
                tx_rows[k] != tx_rows[order[i - 1]]
                or strobes[k] - strobes[order[i - 1]] > SAME_REVOLUTION_S
            ):
                label += 1
            expected[k] = label
        np.testing.assert_array_equal(planes.jitter.revolution, expected)
        assert label + 1 == sum(len(v) for v in revolutions)  # every revolution seen


def test_planes_per_receiver_counts_the_rows_used_in_ascending_order() -> None:
    """A pose's visibility against a count by hand, for the 8-bit ids of the wire (a dense
    table) and for ids no table holds (negative, huge), over a subset of the rows."""
    rng = np.random.default_rng(9)
    for tx_ids in ([3, 1, 200, 17], [-5, 1, 10**12, 7]):
        receiver = rng.integers(0, 6, 60).astype(np.int64)
        transmitter = rng.choice(np.array(tx_ids, dtype=np.int64), 60)
        rows = np.flatnonzero(rng.random(60) < 0.7).astype(np.int64)
        got = planes_per_receiver(receiver, transmitter, rows)
        expected: dict[int, dict[int, int]] = {}
        for k in rows.tolist():
            per_tx = expected.setdefault(int(receiver[k]), {})
            per_tx[int(transmitter[k])] = per_tx.get(int(transmitter[k]), 0) + 1
        assert got == expected
        assert list(got) == sorted(got)
        assert all(list(per_tx) == sorted(per_tx) for per_tx in got.values())
    empty = np.zeros(0, dtype=np.int64)
    assert planes_per_receiver(empty, empty, empty) == {}
