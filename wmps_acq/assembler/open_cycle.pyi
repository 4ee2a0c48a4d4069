"""Type stub of the compiled open cycle (`open_cycle.pyx`)."""

from wmps_acq.assembler.model import CycleFrame, ReceiverId

Row = tuple[int, int, float, int, int, float, float, int, int, float]

class OpenCycle:
    @property
    def index(self) -> int: ...
    @property
    def ref(self) -> int: ...
    t_start: float
    t_end: float
    host_first: float
    host_closed: float
    deadline: float
    expected: frozenset[int]
    @property
    def n_expected(self) -> int: ...
    hits: int
    closed: bool
    complete: bool
    def __init__(self, index: int, ref: int, t_start: float, t_end: float, host: float) -> None: ...
    def set_rows(self, rows: list[tuple[object, ...]]) -> None: ...
    def to_frame(
        self,
        name: str,
        kind: str,
        receivers: tuple[ReceiverId, ...],
        reference_processor: int,
        host_clock: tuple[float, float] | None = None,
    ) -> tuple[CycleFrame, frozenset[int], int]: ...
