"""A `CycleFrame` crosses to a solver process by pickle: it must come back equal, field
for field, with writable arrays, whichever of its two pickled forms it takes."""

from __future__ import annotations

import pickle
from dataclasses import fields, replace

import numpy as np
import pytest

from tests.test_assembler_cycles import make, run, schedule
from wmps_acq.assembler import CycleFrame
from wmps_acq.assembler.model import _rebuild_fields, _rebuild_packed


def assembled_frames() -> list[CycleFrame]:
    frames = run(make(), schedule().arrivals(1.0))
    assert len(frames) > 10
    return frames


def assert_same(got: CycleFrame, want: CycleFrame) -> None:
    for f in fields(CycleFrame):
        a, b = getattr(got, f.name), getattr(want, f.name)
        if isinstance(b, np.ndarray):
            assert a.dtype == b.dtype, f.name
            assert a.shape == b.shape, f.name
            assert a.tobytes() == b.tobytes(), f.name
            assert a.flags.writeable, f.name
        else:
            assert type(a) is type(b), f.name
            assert a == b, f.name


def test_assembled_frames_round_trip_as_one_buffer() -> None:
    frames = assembled_frames()
    for frame in frames:
        assert frame.__reduce__()[0] is _rebuild_packed  # the compact form is the usual one
    for got, want in zip(pickle.loads(pickle.dumps(frames)), frames, strict=True):
        assert_same(got, want)


@pytest.mark.parametrize(
    ("change", "form"),
    [
        ({"receiver": np.array([0, 1, 1], dtype=np.int32)}, _rebuild_fields),  # another dtype
        ({"quality": np.array([[1], [2], [3]], dtype=np.uint8)}, _rebuild_fields),  # shape
        ({"t_sync_s": np.arange(6.0)[::2]}, _rebuild_packed),  # a strided view: packed
    ],
)
def test_hand_made_frames_round_trip_as_they_are(
    change: dict[str, np.ndarray], form: object
) -> None:
    """A hand-made frame outside the documented layout is not converted by pickling: it
    arrives as it was sent (a thread solver would see it so too)."""
    n = 3
    base = CycleFrame(
        object="a", index=4, reference_transmitter=2, t_start_s=0.5, t_end_s=0.52,
        receiver=np.array([0, 1, 1]), transmitter=np.array([2, 2, 3]),
        t_sync_s=np.array([0.5, 0.5, 0.51]), dt1_s=np.full(n, 1e-3), dt2_s=np.full(n, 2e-3),
        period_s=np.full(n, 0.02), valid1=np.ones(n, bool), valid2=np.array([1, 0, 1], bool),
        weak=np.zeros(n, bool), quality=np.array([9, 8, 7], np.uint8),
        period_change_rms=np.zeros(n), complete=False, n_expected=4, missing=((0, 3),),
        receivers=((1, 1), (1, 2)), reference_processor=1, host_first_s=1.0, host_closed_s=1.1,
    )  # fmt: skip
    assert base.__reduce__()[0] is _rebuild_packed
    frame = replace(base, **change)  # type: ignore[arg-type]
    assert frame.__reduce__()[0] is form
    assert_same(pickle.loads(pickle.dumps(frame)), frame)
