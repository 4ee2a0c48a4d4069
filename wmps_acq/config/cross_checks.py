"""Checks spanning several entries of a setup, on raw (unvalidated) input.

They run beside the per-field checks (see `SetupConfig`), so they must be
tolerant of anything malformed: what is not the expected shape is skipped,
the field checks report it.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping
from typing import Any

from pydantic import BaseModel

from wmps_acq.config.problems import Loc, any_of, format_loc


def _entries(data: Mapping[str, Any], key: str) -> list[tuple[int, Mapping[str, Any]]]:
    value = data.get(key)
    if not isinstance(value, list | tuple):
        return []
    dumped = (v.model_dump() if isinstance(v, BaseModel) else v for v in value)
    return [(i, v) for i, v in enumerate(dumped) if isinstance(v, Mapping)]


def cross_problems(
    data: Any, *, require_extrinsics: bool = True, pending: Collection[int] = ()
) -> list[tuple[Loc, str]]:
    """Problems spanning several entries, found on raw (unvalidated) input.

    Tolerant of anything malformed (the field checks report that): duplicate
    transmitter ids, duplicate object/point names (one namespace, as both name
    health counters), a (processor, channel) in more than one object or point,
    and transmitters without extrinsics.

    ``pending``: the indices of transmitters whose extrinsics a calibration file that
    failed to load would have supplied: its own problems say what is wrong, and "missing"
    beside them (one per transmitter and key) would bury the one line that matters.
    """
    if isinstance(data, BaseModel):
        data = dict(data)
    if not isinstance(data, Mapping):
        return []
    problems: list[tuple[Loc, str]] = []

    def first_use(seen: dict[Any, Loc], key: Any, loc: Loc, what: str) -> None:
        if key in seen:
            problems.append((loc, f"{what} already used at {format_loc(seen[key])}"))
        else:
            seen[key] = loc

    ids: dict[Any, Loc] = {}
    for i, t in _entries(data, "transmitters"):
        if any_of(t.get("id"), (int,)):
            first_use(
                ids, t["id"], ("transmitters", i, "id"), f"duplicate transmitter id {t['id']}"
            )
        if require_extrinsics and i not in pending:
            for key in ("rotation", "translation_mm"):
                if t.get(key) is None:
                    problems.append(
                        (
                            ("transmitters", i, key),
                            "missing (give it here or in the calibration file)",
                        )
                    )
    names: dict[Any, Loc] = {}
    channels: dict[Any, Loc] = {}
    for section in ("objects", "points"):
        for i, entry in _entries(data, section):
            if isinstance(entry.get("name"), str):
                first_use(
                    names, entry["name"], (section, i, "name"), f"duplicate name {entry['name']!r}"
                )
            if section == "points":
                receivers: list[tuple[Loc, Any]] = [((section, i), entry)]
            else:
                receivers = [
                    ((section, i, "receivers", k), r) for k, r in _entries(entry, "receivers")
                ]
            for loc, r in receivers:
                pc = (r.get("processor"), r.get("channel"))
                if all(any_of(x, (int,)) for x in pc):
                    first_use(channels, pc, loc, f"receiver {pc[0]}:{pc[1]}")
    return problems
