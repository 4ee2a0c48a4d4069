"""The outbox and the backoff schedule: pure logic, no broker."""

from __future__ import annotations

import asyncio

import pytest
from hypothesis import given
from hypothesis import strategies as st

from wmps_acq.publish import Backoff, Outbox, OutgoingMessage
from wmps_acq.publish.backoff import STABLE_CONNECTION_S, after_loss, restored_after
from wmps_acq.publish.outbox import MAX_STRIKES


def msg(i: int, topic: str = "p/objects/a/pose") -> OutgoingMessage:
    return OutgoingMessage(topic, str(i).encode(), qos=1)


def drain(outbox: Outbox) -> list[bytes]:
    """Take and acknowledge everything waiting, in order."""
    out = []
    while (entry := outbox.take()) is not None:
        out.append(entry.message.payload)
        outbox.done(entry.key)
    return out


def test_fifo_order_and_done_empties() -> None:
    outbox = Outbox(10)
    for i in range(5):
        outbox.put(msg(i))
    assert drain(outbox) == [b"0", b"1", b"2", b"3", b"4"]
    assert len(outbox) == 0


def test_overflow_drops_the_oldest_waiting_and_counts() -> None:
    outbox = Outbox(3)
    for i in range(5):
        outbox.put(msg(i))
    assert outbox.dropped == 2
    assert drain(outbox) == [b"2", b"3", b"4"]


def test_overflow_spares_in_flight_messages_while_any_wait() -> None:
    outbox = Outbox(3)
    for i in range(3):
        outbox.put(msg(i))
    in_flight = outbox.take()  # "0" is on the wire
    assert in_flight is not None
    outbox.put(msg(3))  # full: "1", the oldest waiting, goes
    assert outbox.dropped == 1
    assert outbox.requeue() == (1, None)
    assert drain(outbox) == [b"0", b"2", b"3"]


def test_overflow_with_everything_in_flight_gives_up_the_oldest() -> None:
    outbox = Outbox(2)
    outbox.put(msg(0))
    outbox.put(msg(1))
    first, second = outbox.take(), outbox.take()
    assert first is not None
    assert second is not None
    outbox.put(msg(2))
    assert outbox.dropped == 1
    outbox.done(first.key)  # a late ack of the dropped message is ignored
    assert len(outbox) == 2
    outbox.requeue()
    assert drain(outbox) == [b"1", b"2"]


def test_requeue_puts_in_flight_back_in_front_in_original_order() -> None:
    outbox = Outbox(10)
    for i in range(6):
        outbox.put(msg(i))
    taken = [outbox.take() for _ in range(4)]
    assert all(t is not None for t in taken)
    outbox.done(taken[1].key)  # type: ignore[union-attr]  # "1" was acknowledged
    assert outbox.requeue() == (3, None)
    assert outbox.in_flight == 0
    assert drain(outbox) == [b"0", b"2", b"3", b"4", b"5"]


def test_conflated_messages_keep_only_the_newest_waiting_per_topic() -> None:
    outbox = Outbox(10)
    outbox.put(msg(0))
    outbox.put(msg(100, "p/health"), conflate=True)
    outbox.put(msg(1))
    outbox.put(msg(101, "p/health"), conflate=True)  # replaces 100 in its place
    assert len(outbox) == 3
    assert drain(outbox) == [b"0", b"101", b"1"]


def test_a_requeued_report_yields_to_a_newer_one() -> None:
    outbox = Outbox(10)
    outbox.put(msg(100, "p/health"), conflate=True)
    assert outbox.take() is not None  # report 100 in flight
    outbox.put(msg(101, "p/health"), conflate=True)  # a new one waits
    outbox.requeue()
    assert drain(outbox) == [b"101"]


def test_a_requeued_report_with_none_newer_goes_back_and_is_conflated_again() -> None:
    """Only a newer report retires a requeued one: alone, it goes back in its place
    (a lost connection must not lose the last health report), and the next report
    replaces it there, ahead of the pose queued after it."""
    outbox = Outbox(10)
    outbox.put(msg(0))
    outbox.put(msg(100, "p/health"), conflate=True)
    assert outbox.take() is not None  # pose 0 in flight
    assert outbox.take() is not None  # report 100 in flight
    assert outbox.requeue() == (2, None)
    assert len(outbox) == 2
    outbox.put(msg(1))
    outbox.put(msg(101, "p/health"), conflate=True)  # replaces 100 in its place
    assert drain(outbox) == [b"0", b"101", b"1"]


@given(
    maxsize=st.integers(1, 8),
    ops=st.lists(st.sampled_from(["put", "take", "ack", "requeue"]), max_size=80),
)
def test_outbox_invariants_under_any_operation_sequence(maxsize: int, ops: list[str]) -> None:
    """Bounded; nothing duplicated or reordered; every message delivered or counted dropped."""
    outbox = Outbox(maxsize)
    put = 0
    acked: list[int] = []
    flying: list[int] = []
    for op in ops:
        if op == "put":
            outbox.put(msg(put))
            put += 1
        elif op == "take" and (entry := outbox.take()) is not None:
            flying.append(entry.key)
            assert int(entry.message.payload) == entry.key  # keys follow put order
        elif op == "ack" and flying:
            key = flying.pop(0)
            outbox.done(key)  # the broker has it: delivered, even if given up meanwhile
            acked.append(key)
        elif op == "requeue":
            outbox.requeue()
            flying.clear()
        assert len(outbox) <= maxsize
    outbox.requeue()
    rest = [int(p) for p in drain(outbox)]
    delivered = acked + rest
    assert len(delivered) == len(set(delivered))
    assert rest == sorted(rest)
    assert len(delivered) + outbox.dropped + outbox.rejected == put
    assert not outbox.probing  # everything suspected was acknowledged or given up


def test_an_in_flight_message_given_up_but_delivered_is_no_drop() -> None:
    """outbox_size below the send window: the oldest in flight makes room, and is
    counted dropped only if its connection loses it, not when the broker acks it."""
    outbox = Outbox(2)
    outbox.put(msg(0))
    first = outbox.take()
    outbox.put(msg(1))
    second = outbox.take()
    assert first is not None
    assert second is not None
    outbox.put(msg(2))  # full, all in flight: the oldest is given up
    assert outbox.dropped == 1
    outbox.done(first.key)  # ... and reached the broker after all
    assert outbox.dropped == 0
    assert outbox.take() is not None  # 2 in flight too
    outbox.put(msg(3))  # full, all in flight again: gives up the second
    assert outbox.dropped == 1
    outbox.requeue()  # its connection lost it: it stays dropped
    outbox.done(second.key)  # (a late callback changes nothing)
    assert outbox.dropped == 1
    assert drain(outbox) == [b"2", b"3"]


def test_a_message_that_takes_each_connection_down_alone_is_rejected_at_the_cap() -> None:
    """After a loss the suspects go one at a time; the one in flight at every later loss
    is struck, and given up at MAX_STRIKES; the others are delivered, in order."""
    outbox = Outbox(10)
    for i in range(4):
        outbox.put(msg(i))
    while outbox.take() is not None:
        pass
    assert outbox.requeue() == (4, None)  # all four in flight: nobody is struck
    assert outbox.probing
    first = outbox.take()
    assert first is not None
    outbox.done(first.key)  # "0" goes through alone
    for _ in range(MAX_STRIKES - 1):
        assert outbox.take() is not None  # "1", alone
        assert outbox.requeue() == (1, None)
    poison = outbox.take()
    assert poison is not None
    assert outbox.requeue() == (1, poison)
    assert poison.message.payload == b"1"
    assert (outbox.rejected, outbox.dropped) == (1, 0)
    assert drain(outbox) == [b"2", b"3"]
    assert not outbox.probing


def test_losses_with_company_on_the_wire_or_at_stop_strike_nobody() -> None:
    """Only a loss with a suspect alone on the wire counts: a message among others in
    flight, or one cut off by our own stop, is never given up, however often."""
    outbox = Outbox(10)
    outbox.put(msg(0))
    for _ in range(2 * MAX_STRIKES):
        assert outbox.take() is not None
        assert outbox.requeue(lost=False) == (1, None)
    assert not outbox.probing  # a stop is no loss: nothing to probe
    outbox.put(msg(1))
    for _ in range(2 * MAX_STRIKES):
        assert outbox.take() is not None
        assert outbox.take() is not None
        assert outbox.requeue() == (2, None)
    assert outbox.rejected == 0
    assert drain(outbox) == [b"0", b"1"]


async def test_events_wake_the_pump_and_the_flush() -> None:
    outbox = Outbox(4)
    waiter = asyncio.create_task(outbox.wait_waiting())
    await asyncio.sleep(0)
    assert not waiter.done()
    outbox.put(msg(0))
    async with asyncio.timeout(1.0):
        await waiter
    entry = outbox.take()
    assert entry is not None
    flushed = asyncio.create_task(outbox.wait_empty())
    await asyncio.sleep(0)
    assert not flushed.done()  # still in flight
    outbox.done(entry.key)
    async with asyncio.timeout(1.0):
        await flushed


def test_outbox_size_must_be_positive() -> None:
    with pytest.raises(ValueError, match=">= 1"):
        Outbox(0)


def test_backoff_doubles_up_to_the_cap_with_jitter_and_resets() -> None:
    highest = Backoff(0.5, 4.0, uniform=lambda _lo, hi: hi)
    assert [highest.next_delay() for _ in range(6)] == [0.5, 1.0, 2.0, 4.0, 4.0, 4.0]
    highest.reset()
    assert highest.next_delay() == 0.5
    lowest = Backoff(0.5, 4.0, uniform=lambda lo, _hi: lo)
    assert [lowest.next_delay() for _ in range(5)] == [0.25, 0.5, 1.0, 2.0, 2.0]


def test_backoff_stays_finite_after_very_many_failures() -> None:
    backoff = Backoff(0.5, 30.0)
    backoff.failures = 10_000
    assert 15.0 <= backoff.next_delay() <= 30.0


def test_backoff_rejects_inverted_bounds() -> None:
    with pytest.raises(ValueError, match="min_s <= max_s"):
        Backoff(2.0, 1.0)


def test_only_a_connection_that_held_ends_an_outage() -> None:
    """A refused attempt starts an outage; a connection dropped within
    `STABLE_CONNECTION_S` of being made is the same outage, told once; one that held
    ends it and starts the backoff over."""
    backoff = Backoff(0.5, 4.0, uniform=lambda _lo, hi: hi)
    outage, news = after_loss(None, None, 100.0, backoff)
    assert (outage.since, news) == (100.0, "lost")
    assert backoff.next_delay() == 0.5
    assert after_loss(outage, 101.0, 102.0, backoff) == (outage, "dropped")
    assert after_loss(outage, 103.0, 104.0, backoff) == (outage, None)  # told once
    assert after_loss(outage, None, 105.0, backoff) == (outage, None)
    assert backoff.next_delay() == 1.0  # still growing
    held = 110.0
    later, news = after_loss(outage, held, held + STABLE_CONNECTION_S, backoff)
    assert later is not outage
    assert news == "lost"
    assert backoff.next_delay() == 0.5  # started over


def test_an_outage_is_said_restored_once_with_its_length() -> None:
    outage, _ = after_loss(None, None, 100.0, Backoff(0.5, 4.0))
    assert restored_after(None, 101.0) is None  # no outage: nothing to say
    assert restored_after(outage, 102.5) == 2.5
    assert restored_after(outage, 104.0) is None  # said once
