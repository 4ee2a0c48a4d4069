"""The compiled SWEEP message (`sweep.pyx`): a dataclass to Python, the wire's widths in C."""

from __future__ import annotations

import copy
import dataclasses
import pickle

import numpy as np
import pytest

from wmps_acq.protocol import Sweep, decode_frame, encode_message
from wmps_acq.protocol.codes import MessageType, SweepFlags
from wmps_acq.protocol.datagram import decode_each
from wmps_acq.protocol.stats import FrameAccounting, InputStats

#: The largest value of each field (the layout `<HBBIQIIIBB`).
WIDEST = Sweep(0xFFFF, 0xFF, 0xFF, 0xFFFF_FFFF, 2**64 - 1, 0xFFFF_FFFF, 0xFFFF_FFFF,
               0xFFFF_FFFF, 0xFF, 0xFF)  # fmt: skip


def test_it_is_a_dataclass_with_the_wire_fields_in_layout_order() -> None:
    names = [f.name for f in dataclasses.fields(Sweep)]
    assert names == [
        "processor_id", "channel", "transmitter_id", "revolution", "t_sync",
        "dt1", "dt2", "period", "flags", "quality",
    ]  # fmt: skip
    assert Sweep.LAYOUT.unpack(Sweep.LAYOUT.pack(*dataclasses.astuple(WIDEST))) == (
        dataclasses.astuple(WIDEST)
    )
    assert Sweep.TYPE is MessageType.SWEEP
    assert Sweep.__match_args__ == tuple(names)


def test_keywords_default_equality_replace_repr_and_copies_behave_as_a_dataclass() -> None:
    s = Sweep(processor_id=7, channel=2, transmitter_id=3, revolution=4, t_sync=2**40 + 1,
              dt1=10, dt2=20, period=30, flags=SweepFlags.DT1_VALID | SweepFlags.WEAK)  # fmt: skip
    assert s.quality == 0
    assert s == Sweep(7, 2, 3, 4, 2**40 + 1, 10, 20, 30, 5, 0)
    assert s != Sweep(7, 2, 3, 4, 2**40 + 1, 10, 20, 30, 5, 1)
    moved = dataclasses.replace(s, dt2=25)
    assert (moved.dt2, s.dt2) == (25, 20)
    assert repr(s) == (
        "Sweep(processor_id=7, channel=2, transmitter_id=3, revolution=4, "
        "t_sync=1099511627777, dt1=10, dt2=20, period=30, flags=5, quality=0)"
    )
    assert (s.dt1_valid, s.dt2_valid, s.weak) == (True, False, True)
    for other in (pickle.loads(pickle.dumps(WIDEST)), copy.deepcopy(WIDEST)):
        assert other == WIDEST
        assert other is not WIDEST
    with pytest.raises(TypeError):
        hash(s)  # a mutable dataclass with equality, as the slotted one was


@pytest.mark.parametrize(
    "field",
    ["processor_id", "channel", "transmitter_id", "revolution", "t_sync",
     "dt1", "dt2", "period", "flags", "quality"],
)  # fmt: skip
def test_a_value_past_its_wire_width_or_negative_raises(field: str) -> None:
    widest = getattr(WIDEST, field)
    with pytest.raises(OverflowError):
        dataclasses.replace(WIDEST, **{field: widest + 1})
    with pytest.raises(OverflowError):
        dataclasses.replace(WIDEST, **{field: -1})
    assert getattr(dataclasses.replace(WIDEST, **{field: 0}), field) == 0


@pytest.mark.parametrize("value", [1.5, 2.0, float("nan"), "3"])
def test_a_value_that_is_not_an_integer_raises(value: object) -> None:
    """A float is refused, not cut to an integer (1.5 ticks is no wire value), even a
    whole one: the fields are the wire's integers."""
    with pytest.raises(TypeError):
        dataclasses.replace(WIDEST, dt1=value)  # type: ignore[arg-type]  # a caller ignoring types


def test_numpy_integers_are_integers() -> None:
    """A structured array's values (numpy integers, as `batch` rows give them) build the
    same sweep, with plain ints read back."""
    s = Sweep(*(np.uint64(v) for v in dataclasses.astuple(WIDEST)))
    assert s == WIDEST
    assert type(s.t_sync) is int


def test_the_fused_decoder_builds_the_same_sweep_as_the_constructor() -> None:
    """The per-datagram decoder fills the C fields from the bytes: with every field at its
    widest, at zero and at a value with distinct bytes, it gives the constructor's sweep,
    as the scalar decoder does."""
    sweeps = [WIDEST, Sweep(0, 0, 0, 0, 0, 0, 0, 0, 0, 0),
              Sweep(0x1234, 0x56, 0x78, 0x9ABC_DEF0, 0x0123_4567_89AB_CDEF, 0x0BAD_CAFE,
                    0x1357_9BDF, 0x2468_ACE0, 0x5A, 0xA5)]  # fmt: skip
    datagram = b"".join(encode_message(s, seq) for seq, s in enumerate(sweeps))
    [(frames, messages)] = decode_each([datagram], "peer", FrameAccounting(), InputStats())
    assert messages == sweeps
    assert [type(m) for m in messages] == [Sweep] * len(sweeps)
    assert [decode_frame(f) for f in frames] == sweeps
