"""A signal processor: its clock, revolution counters, periods and WSP/1 messages.

The processor clock reads ``ticks(t) = floor(tick_hz * ((1 + drift) t + offset))``
for true time t (s): offset and drift are invisible to the service except
through the messages, exactly as with hardware. For each transmitter the
processor counts strobes from its start-up (``boot_s``) and measures the
period of the revolution that ended at each strobe, ``t_sync(k) -
t_sync(k-1)`` (0 for the first strobe it sees). A plane whose delay is
negative or not shorter than that period (noise at the seam) is marked
invalid, as the spec requires of a receiver.

It also owns the frame sequence number, the count of sweeps it failed to send
(``drop_probability``, reported in HEARTBEAT.dropped with the overflow bit),
restarts (``restarts_s``: a new clock from 0, sequence and counters from the
start, a HELLO at once) and clock-unlocked windows ``[t0, t1)``: the timestamps
of a revolution whose strobe lies in a window are off by ``unlocked_sigma_ns``,
and HEARTBEAT bit 0 is set from t0 until every such revolution has been sent
(one period after its strobe: up to t1 + ``unlocked_hold_s``, which the
emulator derives from the transmitters' periods). Pure logic: frames go out as
bytes.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from simulator.observe import Observations
from simulator.scenario import U32_TICKS, ProcessorSpec
from simulator.scene import FloatArray, IntArray
from wmps_acq.protocol import Heartbeat, Hello, Sweep, SweepFlags, encode_frame, encode_message
from wmps_acq.protocol.messages import HeartbeatStatus

#: Offsets (ticks) below which `Clock.ticks` sums in float64 as it always did: with a day
#: of time added the sum's ulp is still under 2^-9 tick.
_EXACT_FLOAT_TICKS = float(2**40)


class Clock:
    """A processor timer: ``ticks(t) = floor(tick_hz ((1 + drift) (t - epoch) + offset))``.

    ``epoch`` is 0 with ``offset = clock_offset_s`` for the first start-up; a
    restart at time r starts a new clock with ``epoch = r`` and offset 0.
    """

    def __init__(
        self, spec: ProcessorSpec, epoch_s: float = 0.0, offset_s: float | None = None
    ) -> None:
        self.tick_hz = spec.tick_hz
        self.epoch_s = epoch_s
        self._scale = spec.ticks_per_s()
        self._offset = spec.tick_hz * (spec.clock_offset_s if offset_s is None else offset_s)
        # The offset split into whole ticks (an exact int) and the fraction of one (exact
        # too: a float minus its floor), so that the float part of `ticks` stays small.
        self._offset_ticks = math.floor(self._offset)
        self._offset_frac = self._offset - self._offset_ticks

    def ticks(self, t: FloatArray) -> IntArray:
        """Timer readings at true times t (s).

        Only the time since the epoch and the offset's fraction of a tick are summed in
        float64; the offset's whole ticks are added as integers. A float64 sum with the
        whole offset is quantised to its ulp: 32 ticks at a Unix-epoch 100 MHz timer
        (1.7e9 s), 1024 at the scenario's limit of 2^62 ticks, so 10 ns steps read 0 or
        32 ticks and a 12.3 ms delay 1,230,016. Below 2^40 ticks (3 h at 100 MHz) the
        float sum is kept as it was: its ulp is a small fraction of a tick there, and
        rounding it the other way would change the floor of an odd reading, so every
        scenario the emulator ran before still gives the same bytes.
        """
        if self._offset < _EXACT_FLOAT_TICKS:
            ticks: IntArray = np.floor(self._scale * (t - self.epoch_s) + self._offset).astype(
                np.int64
            )
            return ticks
        since = np.floor(self._scale * (t - self.epoch_s) + self._offset_frac).astype(np.int64)
        return since + np.int64(self._offset_ticks)

    def seconds(self, t: float) -> float:
        """The clock in seconds (ticks / tick_hz) at true time t, as the service sees it."""
        return float(self.ticks(np.array([t]))[0]) / self.tick_hz

    def true_time(self, clock_s: float) -> float:
        """The true time (s) at which the clock reads ``clock_s`` seconds."""
        return (clock_s * self.tick_hz - self._offset) / self._scale + self.epoch_s


def clocks_of(spec: ProcessorSpec) -> list[Clock]:
    """The clock of each start-up: first boot, then one per restart."""
    return [Clock(spec)] + [Clock(spec, r, 0.0) for r in spec.restarts_s]


class ProcessorEmu:
    """State of one emulated processor during a run (create a fresh one per run)."""

    def __init__(
        self,
        spec: ProcessorSpec,
        channels: int,
        rng: np.random.Generator,
        *,
        unlocked_hold_s: float,
    ) -> None:
        """``unlocked_hold_s``: how long after a clock-unlocked window's end a revolution
        timestamped inside it may still be sent (the longest revolution period, with a
        margin); HEARTBEAT bit 0 stays set that long."""
        self.spec = spec
        self.id = spec.id
        self.channels = channels
        self.rng = rng
        self.unlocked_hold_s = unlocked_hold_s
        self.starts = [spec.boot_s, *spec.restarts_s]
        self._clocks = clocks_of(spec)
        self._reset(0)

    def _reset(self, start: int) -> None:
        self.seq = 0
        self.dropped = 0
        self.overflow = False
        self.first_rev: dict[int, int] = {}
        self.clock = self._clocks[start]
        self.ticks = self.clock.ticks

    def start_index(self, t: float) -> int:
        """Which start-up is running at true time t (-1 before the first)."""
        return int(np.searchsorted(self.starts, t, side="right")) - 1

    def restart(self, t: float) -> list[bytes]:
        """Reboot at true time t: new clock, sequence and counters (sends nothing itself)."""
        self._reset(self.start_index(t))
        return []

    def _unlocked(self, t: float) -> bool:
        """Whether the clock is unlocked at true time t (timestamps taken then are noisy)."""
        return any(a <= t < b for a, b in self.spec.clock_unlocked_s)

    def _reports_unlocked(self, t: float) -> bool:
        """HEARTBEAT bit 0 at true time t: set from a window's start until the
        revolutions this start-up timestamped in it have all been sent.

        Their sweeps go out when the revolution ends, up to ``unlocked_hold_s``
        after the window's end. A window that ended before the running start-up
        began holds nothing: the revolutions of the previous start-up are lost
        with the reboot. Overlapping or touching windows give one span.
        """
        up = self.starts[max(self.start_index(t), 0)]
        hold = self.unlocked_hold_s
        return any(a <= t < b + hold and b > up for a, b in self.spec.clock_unlocked_s)

    def _next_seq(self) -> int:
        seq = self.seq
        self.seq = (self.seq + 1) & 0xFFFF
        return seq

    def hello(self, t: float) -> list[bytes]:
        """The HELLO frame sent at true time t (its content does not depend on t)."""
        msg = Hello(self.id, self.spec.firmware, self.spec.tick_hz, min(self.channels, 255))
        return [encode_message(msg, self._next_seq())]

    def heartbeat(self, t: float) -> list[bytes]:
        """The HEARTBEAT frame at true time t; clears the overflow bit it reports."""
        status = HeartbeatStatus.BUFFER_OVERFLOW if self.overflow else 0
        if self._reports_unlocked(t):
            status |= HeartbeatStatus.CLOCK_UNLOCKED
        self.overflow = False
        ticks = int(self.ticks(np.array([t]))[0])
        msg = Heartbeat(self.id, ticks, int(status), self.dropped % U32_TICKS)
        return [encode_message(msg, self._next_seq())]

    def sweeps(
        self,
        tx_id: int,
        rev: int,
        t_strobe: float,
        t_prev_strobe: float,
        obs: Observations,
        pairs: NDArray[np.intp],
        channels: IntArray,
        empty_sweeps: bool,
    ) -> list[bytes]:
        """SWEEP frames of revolution ``rev`` (strobes at ``t_prev_strobe`` and ``t_strobe``).

        ``pairs`` are this processor's rows of ``obs`` for that revolution and
        ``channels`` their channel numbers.
        """
        first = self.first_rev.setdefault(tx_id, rev)
        t_sync, t_prev = (int(v) for v in self.ticks(np.array([t_strobe, t_prev_strobe])))
        period = 0 if rev == first else t_sync - t_prev
        counter = (self.spec.revolution_start + rev - first) % U32_TICKS
        t_meas = np.nan_to_num(obs.t_meas[pairs])
        if self._unlocked(t_strobe):  # an unlocked clock: timestamps off by microseconds
            t_meas = t_meas + self.rng.normal(0.0, self.spec.unlocked_sigma_ns * 1e-9, t_meas.shape)
        dt = self.ticks(t_meas) - t_sync
        limit = period if period > 0 else U32_TICKS
        valid = obs.seen[pairs] & (dt >= 0) & (dt < limit)
        dt = np.where(valid, dt, 0)
        flags = valid[:, 0] * SweepFlags.DT1_VALID + valid[:, 1] * SweepFlags.DT2_VALID
        flags = flags + obs.weak[pairs] * SweepFlags.WEAK
        keep = valid.any(axis=1) | empty_sweeps
        lost = self.rng.random(len(pairs)) < self.spec.drop_probability
        if np.any(lost & keep):
            self.dropped += int(np.count_nonzero(lost & keep))
            self.overflow = True
        # Sweep.LAYOUT packed directly: astuple() of a dataclass per sweep is the hot spot.
        pack = Sweep.LAYOUT.pack
        send = np.flatnonzero(keep & ~lost)
        columns = zip(
            channels[send].tolist(),
            dt[send, 0].tolist(),
            dt[send, 1].tolist(),
            flags[send].tolist(),
            obs.quality[pairs[send]].tolist(),
            strict=True,
        )
        frames = []
        for channel, dt1, dt2, flag, quality in columns:
            payload = pack(
                self.id, channel, tx_id, counter, t_sync, dt1, dt2, period, flag, quality
            )
            frames.append(encode_frame(Sweep.TYPE, payload, self._next_seq()))
        return frames
