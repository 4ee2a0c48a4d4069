"""Recording file format: round trip, truncation by power loss, refusal of foreign files."""

from __future__ import annotations

import re
import struct
from pathlib import Path

import pytest

from drivers.recording import (
    FORMAT_VERSION,
    MAGIC,
    RecordedFrame,
    RecordingReader,
    RecordingWriter,
)
from wmps_acq.errors import RecordingError
from wmps_acq.protocol import Sweep, encode_message

HEADER = {"config": {"inputs": [{"kind": "udp", "bind": "0.0.0.0:5005"}]}, "note": "µ"}


def _frames(n: int) -> list[RecordedFrame]:
    return [
        RecordedFrame(
            100.0 + i * 0.001,
            "udp:0.0.0.0:5005" if i % 3 else "serial:/dev/ttyUSB0",
            encode_message(Sweep(1, i % 4, 2, i, 10 * i, 5, 6, 7, 3, 9), i),
        )
        for i in range(n)
    ]


def _write(path: Path, frames: list[RecordedFrame]) -> None:
    with RecordingWriter(path, HEADER) as writer:
        for f in frames:
            writer.write(f.host_time_s, f.source, f.frame)


def test_round_trip_keeps_header_times_sources_and_bytes(tmp_path: Path) -> None:
    path = tmp_path / "run.wmpsrec"
    frames = [*_frames(50), RecordedFrame(200.5, "replay", b"")]
    _write(path, frames)
    reader = RecordingReader(path)
    assert reader.header == HEADER
    assert list(reader) == frames
    assert list(reader) == frames  # iterating again reads the file again
    assert not reader.truncated


def test_file_starts_with_magic_and_version(tmp_path: Path) -> None:
    path = tmp_path / "run.wmpsrec"
    _write(path, [])
    raw = path.read_bytes()
    assert raw[:8] == MAGIC
    assert struct.unpack_from("<H", raw, 8)[0] == FORMAT_VERSION


def test_cut_anywhere_in_the_last_record_reads_everything_before(tmp_path: Path) -> None:
    path = tmp_path / "run.wmpsrec"
    frames = _frames(5)
    _write(path, frames)
    whole = path.read_bytes()
    last_record = 1 + 12 + len(frames[-1].frame)
    for cut in range(1, last_record):
        path.write_bytes(whole[: len(whole) - cut])
        reader = RecordingReader(path)
        assert list(reader) == frames[:-1]
        assert reader.truncated


def test_cut_inside_a_source_declaration(tmp_path: Path) -> None:
    path = tmp_path / "run.wmpsrec"
    frames = _frames(3)  # frame 0 declares serial, frame 1 declares udp
    _write(path, frames)
    whole = path.read_bytes()
    cut_at = whole.index(b"udp:0.0.0.0") + 3
    path.write_bytes(whole[:cut_at])
    reader = RecordingReader(path)
    assert list(reader) == frames[:1]
    assert reader.truncated


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"", "bad magic"),
        (b"hello world, not a recording", "bad magic"),
        (MAGIC + struct.pack("<HI", 2, 2) + b"{}", "version 2"),
        (MAGIC + struct.pack("<HI", 1, 10) + b"{}", "inside its header"),
        (MAGIC + struct.pack("<HI", 1, 2) + b"[]", "not a JSON object"),
        (MAGIC + struct.pack("<HI", 1, 2) + b"{x", "not valid JSON"),
        (MAGIC + struct.pack("<HI", 1, 0xFFFFFFFF), "implausible"),
    ],
)
def test_foreign_or_damaged_files_raise_recording_error(
    tmp_path: Path, content: bytes, message: str
) -> None:
    path = tmp_path / "bad.wmpsrec"
    path.write_bytes(content)
    with pytest.raises(RecordingError, match=message):
        RecordingReader(path)


def test_garbage_after_the_last_record_is_skipped_and_said(tmp_path: Path) -> None:
    path = tmp_path / "run.wmpsrec"
    frames = _frames(2)
    _write(path, frames)
    path.write_bytes(path.read_bytes() + b"X123")
    reader = RecordingReader(path)
    assert list(reader) == frames
    assert (reader.damaged, reader.damaged_bytes, reader.truncated) == (1, 4, False)
    assert "unknown record tag" in str(reader.damage)


def _offsets(path: Path) -> list[int]:
    """Byte offset of each frame record of a file `_write` made."""
    raw, out = path.read_bytes(), []
    pos = 14 + struct.unpack_from("<I", raw, 10)[0]
    while pos < len(raw):
        if raw[pos : pos + 1] == b"F":
            out.append(pos)
            pos += 13 + struct.unpack_from("<H", raw, pos + 11)[0]
        else:
            pos += 5 + struct.unpack_from("<H", raw, pos + 3)[0]
    return out


def _damage(raw: bytearray, at: int, kind: str) -> None:
    """Damage the frame record at byte ``at`` of ``raw`` in place, as ``kind`` says."""
    if kind == "tag":
        raw[at] = 0
    elif kind == "longer length":  # it swallows the next records
        raw[at + 11 : at + 13] = struct.pack("<H", struct.unpack_from("<H", raw, at + 11)[0] + 300)
    elif kind == "shorter length":
        raw[at + 11 : at + 13] = struct.pack("<H", struct.unpack_from("<H", raw, at + 11)[0] - 9)
    elif kind == "undeclared source":
        raw[at + 9 : at + 11] = struct.pack("<H", 7)
    elif kind == "nan time":
        raw[at + 1 : at + 9] = struct.pack("<d", float("nan"))
    elif kind == "zeroed block":  # as a crashed file system may leave it
        raw[at - 20 : at + 500] = bytes(520)
    elif kind == "inserted garbage":
        raw[at:at] = bytes((i * 37 + 11) % 256 for i in range(100))


@pytest.mark.parametrize(
    "kind",
    ["tag", "longer length", "shorter length", "undeclared source", "nan time",
     "zeroed block", "inserted garbage"],
)  # fmt: skip
def test_damage_inside_the_file_is_skipped_and_the_records_after_it_are_read(
    tmp_path: Path, kind: str
) -> None:
    path = tmp_path / "run.wmpsrec"
    frames = _frames(60)
    _write(path, frames)
    raw = bytearray(path.read_bytes())
    offsets = _offsets(path)
    _damage(raw, offsets[30], kind)
    path.write_bytes(bytes(raw))
    reader = RecordingReader(path)
    got = list(reader)
    hit = {  # the bytes damaged
        "zeroed block": range(offsets[30] - 20, offsets[30] + 500),
        "inserted garbage": range(offsets[30], offsets[30]),
    }.get(kind, range(offsets[30], offsets[30] + 1))
    ends = [*offsets[1:], len(raw)]
    kept = [
        f for f, a, b in zip(frames, offsets, ends, strict=True) if b <= hit.start or a >= hit.stop
    ]
    # a damaged record may still come out (with its bytes: replay validates them again)
    assert [r for r in got if r in frames] == kept
    assert len(got) - len(kept) <= 1
    assert reader.damaged == 1
    assert not reader.truncated
    assert reader.damage is not None
    first = int(re.search(r"at byte (\d+)", reader.damage).group(1))  # type: ignore[union-attr]
    assert hit.start - 20 <= first <= offsets[31]


def test_a_cut_frame_record_of_an_undeclared_source_is_damage_not_a_cut(
    tmp_path: Path,
) -> None:
    """A writer writes no frame of an undeclared source, so such a record is damage even
    where the file ends inside it: the reader does not report the file as cut."""
    path = tmp_path / "run.wmpsrec"
    frames = _frames(20)
    _write(path, frames)
    raw = bytearray(path.read_bytes())
    last = _offsets(path)[-1]
    _damage(raw, last, "undeclared source")
    path.write_bytes(bytes(raw[:-3]))
    reader = RecordingReader(path)
    assert list(reader) == frames[:-1]
    assert (reader.damaged, reader.truncated) == (1, False)
    assert reader.damage is not None
    assert "frame from undeclared source" in reader.damage


def test_a_damaged_source_declaration_loses_only_that_source(tmp_path: Path) -> None:
    path = tmp_path / "run.wmpsrec"
    frames = _frames(30)  # frame 0 declares serial, frame 1 declares udp
    _write(path, frames)
    raw = bytearray(path.read_bytes())
    tag = raw.index(b"udp:0.0.0.0") - 5  # the tag of udp's declaration
    raw[tag] = 0
    path.write_bytes(bytes(raw))
    reader = RecordingReader(path)
    assert list(reader) == [f for f in frames if f.source == "serial:/dev/ttyUSB0"]
    assert reader.damaged >= 1  # the declaration, then udp's frames (an undeclared source)
    assert reader.damage is not None
    assert f"(the first at byte {tag}: unknown record tag b'\\x00')" in reader.damage


def test_missing_file_and_bad_header(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match="cannot read"):
        RecordingReader(tmp_path / "absent.wmpsrec")
    with pytest.raises(RecordingError, match="JSON"):
        RecordingWriter(tmp_path / "x.wmpsrec", {"bad": object()})
    writer = RecordingWriter(tmp_path / "y.wmpsrec", {})
    writer.close()
    writer.close()
    with pytest.raises(RecordingError, match="closed"):
        writer.write(0.0, "s", b"")
