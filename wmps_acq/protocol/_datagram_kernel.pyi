"""Type stub of the compiled per-datagram decoder (`_datagram_kernel.pyx`)."""

from collections.abc import Sequence

from wmps_acq.protocol.decode import Buffer
from wmps_acq.protocol.messages import Message
from wmps_acq.protocol.stats import FrameAccounting, InputStats

def decode_each(
    datagrams: Sequence[Buffer], source: str, accounting: FrameAccounting, stats: InputStats
) -> list[tuple[list[bytes], list[Message]]]: ...
