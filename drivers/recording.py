"""Recording files: raw WSP/1 frames with host receive times (docs/recording-format.md).

A recording keeps what arrived, not what was decoded from it, so a replay
through a newer decoder reproduces (or improves on) a run exactly. Layout::

    magic   8 bytes   b"\\x89WMPSREC"   (a high byte first, so text-mode damage shows)
    version u16 LE    1
    hlen    u32 LE    length of the header
    header  hlen      UTF-8 JSON object (the configuration in force, ...)
    records           until end of file, each starting with a tag byte:
      'S' u16 id, u16 n, n bytes UTF-8   declares source name ``id`` (before its first frame)
      'F' f64 host_time_s, u16 id, u16 n, n bytes   one frame from source ``id``

A file cut inside its last record (power loss) reads up to that record;
`RecordingReader.truncated` then says so. A damaged stretch inside the file (a
bad sector, a block of zeros after a crash, a flipped length) is skipped: the
reader resumes at the next frame record holding exactly one CRC-valid WSP/1
frame of a declared source (a check random bytes pass about once in 2^32
tries), so the data on both sides is kept, and `RecordingReader.damage` says
what was skipped.
"""

from __future__ import annotations

import json
import logging
import math
import re
import struct
from collections.abc import Iterator
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO, NamedTuple, Self

from wmps_acq.errors import RecordingError
from wmps_acq.protocol.decode import FrameCheck, check_frame
from wmps_acq.protocol.messages import MAX_FRAME

MAGIC = b"\x89WMPSREC"
FORMAT_VERSION = 1
_PREAMBLE = struct.Struct("<8sHI")
_SOURCE = struct.Struct("<HH")
_FRAME = struct.Struct("<dHH")
_TAG_SOURCE = b"S"
_TAG_FRAME = b"F"
#: A header larger than this is not one we wrote (protects against reading a huge bogus length).
MAX_HEADER = 16 << 20
MAX_SOURCES = 1 << 16
#: Where a record may start: resynchronisation only looks at these bytes.
_CANDIDATE = re.compile(rb"[FS]")

log = logging.getLogger(__name__)


class RecordedFrame(NamedTuple):
    """One recorded frame: host receive time (s, monotonic clock of the recorder), input, bytes."""

    host_time_s: float
    source: str
    frame: bytes


class RecordingWriter:
    """Append frames to a new recording file; use as a context manager or call `close`."""

    def __init__(self, path: str | Path, header: dict[str, Any]) -> None:
        try:
            header_bytes = json.dumps(header, sort_keys=True).encode()
        except (TypeError, ValueError) as exc:
            raise RecordingError(f"recording header is not JSON-serialisable: {exc}") from exc
        self.path = Path(path)
        self._sources: dict[str, int] = {}
        try:
            self._file: BinaryIO | None = self.path.open("wb")
            self._file.write(_PREAMBLE.pack(MAGIC, FORMAT_VERSION, len(header_bytes)))
            self._file.write(header_bytes)
        except OSError as exc:
            raise RecordingError(f"cannot write recording {self.path}: {exc}") from exc
        self.frames = 0

    def write(self, host_time_s: float, source: str, frame: bytes) -> None:
        """Record one raw frame received at ``host_time_s`` from input ``source``."""
        if self._file is None:
            raise RecordingError(f"recording {self.path} is closed")
        if len(frame) > MAX_FRAME:  # a reader takes a longer one for damage
            raise RecordingError(f"a frame of {len(frame)} bytes is no WSP/1 frame")
        source_id = self._sources.get(source)
        try:
            if source_id is None:
                source_id = self._declare(source)
            self._file.write(_TAG_FRAME + _FRAME.pack(host_time_s, source_id, len(frame)) + frame)
        except (OSError, struct.error) as exc:
            raise RecordingError(f"cannot write to recording {self.path}: {exc}") from exc
        self.frames += 1

    def _declare(self, source: str) -> int:
        assert self._file is not None
        if len(self._sources) >= MAX_SOURCES:
            raise RecordingError(f"more than {MAX_SOURCES} sources in one recording")
        source_id = len(self._sources)
        name = source.encode()
        self._file.write(_TAG_SOURCE + _SOURCE.pack(source_id, len(name)) + name)
        self._sources[source] = source_id
        return source_id

    def flush(self) -> None:
        """Push buffered records to the operating system (bounds what a crash can lose)."""
        if self._file is not None:
            self._file.flush()

    def close(self) -> None:
        """Flush and close; idempotent."""
        if self._file is not None:
            file, self._file = self._file, None
            file.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


class _DamagedError(Exception):
    """A record that cannot be what a writer wrote (the reader resynchronises after it)."""


class _CutError(Exception):
    """The file ends inside a record."""


#: Bytes searched per read while resynchronising after damage.
_SCAN_BLOCK = 1 << 16
#: Longest source declaration followed by the longest frame record: what must be in memory
#: beyond a candidate position to judge it.
_LOOKAHEAD = 1 + _SOURCE.size + 0xFFFF + 1 + _FRAME.size + MAX_FRAME
#: Damaged stretches logged one by one at most (the rest are counted).
_LOGGED_DAMAGE = 10


def _read_exact(file: BinaryIO, n: int) -> bytes:
    data = file.read(n)
    if len(data) < n:
        raise _CutError
    return data


def _read_record(
    file: BinaryIO, tag: bytes, sources: dict[int, str]
) -> tuple[int, RecordedFrame | None]:
    """The record after ``tag``: its size and frame (None for a source declaration)."""
    if tag == _TAG_FRAME:
        host_time_s, source_id, length = _FRAME.unpack(_read_exact(file, _FRAME.size))
        if problem := _frame_record_problem(host_time_s, source_id, length, sources):
            raise _DamagedError(problem)
        frame = _read_exact(file, length)
        return 1 + _FRAME.size + length, RecordedFrame(host_time_s, sources[source_id], frame)
    if tag == _TAG_SOURCE:
        source_id, length = _SOURCE.unpack(_read_exact(file, _SOURCE.size))
        raw = _read_exact(file, length)
        if problem := _source_record_problem(source_id, raw, sources):
            raise _DamagedError(problem)
        sources[source_id] = raw.decode()
        return 1 + _SOURCE.size + length, None
    raise _DamagedError(f"unknown record tag {tag!r}")


def _frame_record_problem(
    host_time_s: float, source_id: int, length: int, sources: dict[int, str] | set[int]
) -> str:
    """Why a frame record with these fields cannot be one a writer wrote ("" if it can)."""
    if length > MAX_FRAME:
        return f"frame record of {length} bytes (WSP/1: <= {MAX_FRAME})"
    if not math.isfinite(host_time_s):
        return f"host time {host_time_s}"
    if source_id not in sources:
        return "frame from undeclared source"
    return ""


def _source_record_problem(source_id: int, name: bytes, sources: dict[int, str]) -> str:
    """Why a source declaration cannot be one a writer wrote ("" if it can): a writer
    declares each source once, with a UTF-8 name."""
    if source_id in sources:
        return f"source {source_id} declared twice"
    try:
        name.decode()
    except UnicodeDecodeError:
        return "bad source name"
    return ""


def _frame_record_at(data: bytes, pos: int, sources: dict[int, str] | set[int]) -> int:
    """Size of a frame record at ``data[pos]`` that holds exactly one valid WSP/1 frame of
    a declared source (0 if there is none): strong enough to resume at after damage."""
    end = pos + 1 + _FRAME.size
    if data[pos : pos + 1] != _TAG_FRAME or end > len(data):
        return 0
    host_time_s, source_id, length = _FRAME.unpack_from(data, pos + 1)
    if _frame_record_problem(host_time_s, source_id, length, sources) or end + length > len(data):
        return 0
    check, size = check_frame(data[end : end + length])
    return 1 + _FRAME.size + length if check is FrameCheck.OK and size == length else 0


def _resumes_at(data: bytes, pos: int, sources: dict[int, str]) -> bool:
    """Whether a record a writer wrote plausibly starts at ``data[pos]``: a valid frame
    record, or a source declaration followed by a valid frame record of that source."""
    if _frame_record_at(data, pos, sources):
        return True
    end = pos + 1 + _SOURCE.size
    if data[pos : pos + 1] != _TAG_SOURCE or end > len(data):
        return False
    source_id, length = _SOURCE.unpack_from(data, pos + 1)
    if _source_record_problem(source_id, data[end : end + length], sources):
        return False
    # the writer declares a source just before its first frame
    return _frame_record_at(data, end + length, {source_id}) > 0


class RecordingReader:
    """Read a recording: `header` at once, frames by iteration (each pass reads the file anew)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        #: True once an iteration met a record cut short at the end of the file.
        self.truncated = False
        #: Damaged stretches the last pass met, and their bytes (see `damage`).
        self.damaged = 0
        self.damaged_bytes = 0
        self._first_damage = ""
        try:
            with self.path.open("rb") as file:
                preamble = file.read(_PREAMBLE.size)
                self.header, self._records_at = self._parse_preamble(file, preamble)
        except OSError as exc:
            raise RecordingError(f"cannot read recording {self.path}: {exc}") from exc

    def _parse_preamble(self, file: BinaryIO, preamble: bytes) -> tuple[dict[str, Any], int]:
        if len(preamble) < _PREAMBLE.size or not preamble.startswith(MAGIC):
            raise RecordingError(f"{self.path} is not a wmps-acq recording (bad magic)")
        _magic, version, header_len = _PREAMBLE.unpack(preamble)
        if version != FORMAT_VERSION:
            raise RecordingError(
                f"{self.path}: recording format version {version}, this build reads "
                f"{FORMAT_VERSION}"
            )
        if header_len > MAX_HEADER:
            raise RecordingError(f"{self.path}: header length {header_len} is implausible")
        raw = file.read(header_len)
        if len(raw) < header_len:
            raise RecordingError(f"{self.path}: file ends inside its header")
        try:
            header = json.loads(raw)
        except (UnicodeDecodeError, ValueError) as exc:
            raise RecordingError(f"{self.path}: header is not valid JSON: {exc}") from exc
        if not isinstance(header, dict):
            raise RecordingError(f"{self.path}: header is not a JSON object")
        return header, _PREAMBLE.size + header_len

    def __iter__(self) -> Iterator[RecordedFrame]:
        try:
            with self.path.open("rb") as file:
                file.seek(self._records_at)
                yield from self._records(file)
        except OSError as exc:
            raise RecordingError(f"cannot read recording {self.path}: {exc}") from exc

    def _records(self, file: BinaryIO) -> Iterator[RecordedFrame]:
        self.truncated, self.damaged, self.damaged_bytes, self._first_damage = False, 0, 0, ""
        sources: dict[int, str] = {}
        offset = self._records_at
        previous: int | None = None  # offset of the last whole record
        while tag := file.read(1):
            try:
                size, record = _read_record(file, tag, sources)
            except (_DamagedError, _CutError) as problem:
                # resume inside the previous record too: a length made too long by the
                # damage swallowed the records after it
                resumed = _resync(file, (offset if previous is None else previous) + 1, sources)
                if resumed is None and isinstance(problem, _CutError):
                    self._cut(offset)
                    return
                end = resumed if resumed is not None else file.seek(0, 2)
                # resumed inside the previous record: that one was the damaged record
                start = offset if previous is None or end >= offset else previous
                self._skip(start, end, str(problem) or "record cut short")
                if resumed is None:
                    return
                file.seek(resumed)
                offset, previous = resumed, None
                continue
            if record is not None:
                yield record
            offset, previous = offset + size, offset

    @property
    def damage(self) -> str | None:
        """What the last pass skipped as damaged, in one line; None if nothing."""
        if not self.damaged:
            return None
        return (
            f"{self.path}: {self.damaged} damaged stretch(es) of {self.damaged_bytes} bytes "
            f"in all skipped (the first at byte {self._first_damage}); the records around "
            "them were read"
        )

    def _skip(self, start: int, resumed: int, reason: str) -> None:
        size = resumed - start
        self.damaged += 1
        self.damaged_bytes += size
        where = f"{start}: {reason}"
        if self.damaged == 1:
            self._first_damage = where
        if self.damaged <= _LOGGED_DAMAGE:
            log.warning(
                "recording %s damaged at byte %s; %d bytes skipped, reading resumes at byte %d%s",
                self.path, where, size, resumed,
                " (further damage only counted)" if self.damaged == _LOGGED_DAMAGE else "",
            )  # fmt: skip

    def _cut(self, offset: int) -> None:
        self.truncated = True
        log.warning("recording %s is cut inside its last record at byte %d", self.path, offset)


def _resync(file: BinaryIO, start: int, sources: dict[int, str]) -> int | None:
    """Offset of the first place at or after ``start`` where a record plausibly starts
    (`_resumes_at`); None if there is none before the end of the file."""
    pos = start
    while True:
        file.seek(pos)
        data = file.read(_SCAN_BLOCK + _LOOKAHEAD)
        for match in _CANDIDATE.finditer(data, 0, _SCAN_BLOCK):
            if _resumes_at(data, match.start(), sources):
                return pos + match.start()
        if len(data) <= _SCAN_BLOCK:
            return None
        pos += _SCAN_BLOCK
