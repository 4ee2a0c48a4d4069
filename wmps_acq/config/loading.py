"""Loading a configuration: TOML file, then ``WMPS_`` environment, then calibration.

The one path `run`, `check-config` and every other command use, so that they
agree on what a file means. Order (later wins): the file; environment
variables ``WMPS_`` + key path upper case with ``__`` between levels (a list
or table set whole as JSON: ``WMPS_INPUTS='[{"kind": "udp", ...}]'``); then
the calibration file named by ``calibration`` supplies the transmitters'
rotation and translation. Every problem found is reported at once, each with
the key path and, when the value came from the environment, the variable.

Types: the file's values (and those inside a JSON value) must be of the key's
type, as TOML and JSON write them (``port = "1883"`` is an error); a variable
that sets one key is text, marked `EnvText` and parsed as that key's type.
"""

from __future__ import annotations

import json
import os
import re
import ssl
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from types import UnionType
from typing import Any, Union, cast, get_args, get_origin

from pydantic import BaseModel, ValidationError
from pydantic_settings import BaseSettings, EnvSettingsSource, SettingsError

from wmps_acq.config.calibration_file import read_calibration
from wmps_acq.config.extrinsic_uncertainty import JOINT_TABLE
from wmps_acq.config.fields import EnvText, field_values
from wmps_acq.config.models import (
    EXTRINSICS_PENDING,
    JOINT_TABLE_NAME,
    REQUIRE_EXTRINSICS,
    MqttConfig,
    ServiceConfig,
    SetupConfig,
)
from wmps_acq.config.problems import (
    ConfigFileError,
    Loc,
    Problem,
    any_of,
    format_loc,
    located_messages,
)
from wmps_acq.config.toml_file import read_toml

ENV_PREFIX = "WMPS_"
ENV_DELIMITER = "__"
#: Keys holding file names, resolved relative to the configuration file's directory.
_RELATIVE_FILES = (("calibration",), ("mqtt", "ca_file"), ("mqtt", "certfile"), ("mqtt", "keyfile"))


#: Top-level keys holding lists: the environment can only set them whole.
_LISTS = frozenset(
    name for name, f in ServiceConfig.model_fields.items() if get_origin(f.annotation) is tuple
)


def load_config(path: str | Path, *, require_extrinsics: bool = True) -> ServiceConfig:
    """The validated service configuration of a file plus the environment.

    ``require_extrinsics=False`` accepts transmitters without rotation and
    translation (the calibrate command estimates them). Raises
    `ConfigFileError` (a `ConfigError`) listing every problem.
    """
    source = str(path)
    data = read_toml(path)
    env_values, env_vars, problems = _environment()
    merged = _deep_merge(data, env_values)
    base = Path(path).resolve().parent
    # Problems of values that came from the environment or the calibration file name
    # where they came from (the key path alone would send the operator looking in a file
    # that does not hold the value).
    sources = [(loc, f"from environment variable {name}") for name, loc in env_vars.items()]
    located: list[tuple[Loc, str]] = []
    for key in _RELATIVE_FILES:
        # Without required extrinsics (the calibrate command) the calibration file
        # may not exist yet: it is usually the very file being made.
        optional = key == ("calibration",) and not require_extrinsics
        _resolve(merged, key, base, located, optional=optional)
    refined: list[str] = []
    pending: set[int] = set()
    if isinstance(merged.get("calibration"), str):
        located += _apply_calibration(merged, require_extrinsics, sources, refined, pending)
    problems += [(_key(loc, sources), msg) for loc, msg in located]
    context: dict[str, object] = {
        REQUIRE_EXTRINSICS: require_extrinsics,
        EXTRINSICS_PENDING: frozenset(pending),
    }
    calibration = merged.get("calibration")
    if (("extrinsic_covariance",), _from_calibration(calibration)) in sources:  # merged in
        context[JOINT_TABLE_NAME] = f"{JOINT_TABLE} of the calibration file {calibration}"
    config: ServiceConfig | None = None
    try:
        config = ServiceConfig.model_validate(merged, context=context)
    except ValidationError as exc:
        problems += [(_key(loc, sources), msg) for loc, msg in located_messages(exc)]
    missing = {loc for loc, _ in located}  # a TLS file not found is not also "unusable"
    problems += [
        (" / ".join(_key(loc, sources) for loc in locs), msg)
        for locs, msg in _tls_problems(merged.get("mqtt", {}))
        if not missing.intersection(locs)
    ]
    if problems or config is None:
        raise ConfigFileError(source, problems)
    config.note_refined(refined)
    return config


def _tls_problems(mqtt: object) -> list[tuple[tuple[Loc, ...], str]]:
    """The [mqtt] TLS files as `run` will load them: a file that exists but holds no
    certificate, or a key that does not match its certificate, is the file's problem
    (check-config reports it; `run` would otherwise fail at start with a traceback).
    Each problem comes with the key path(s) it concerns.

    On the raw (merged) table, so that they are reported beside any other problem of the
    configuration; keys that are malformed (their own problems) leave their checks out.
    """
    values = field_values(MqttConfig, mqtt, ("tls", "ca_file", "certfile", "keyfile"))
    if not values.get("tls") or "ca_file" not in values:
        return []
    try:
        context = ssl.create_default_context(cafile=values["ca_file"])
    except (ssl.SSLError, OSError) as exc:
        return [((("mqtt", "ca_file"),), f"not a usable CA certificate file: {exc}")]
    certfile, keyfile = values.get("certfile"), values.get("keyfile")
    if certfile and "keyfile" in values:
        try:
            context.load_cert_chain(certfile, keyfile)
        except (ssl.SSLError, OSError) as exc:
            where: tuple[Loc, ...] = (("mqtt", "certfile"),)
            if keyfile is not None:
                where += (("mqtt", "keyfile"),)
            return [(where, f"not a usable certificate and key: {exc}")]
    return []


def load_setup(path: str | Path) -> SetupConfig:
    """A file with only ``[[transmitters]]``, ``[[objects]]`` (and ``[[points]]``).

    The measurement setup without transport or broker, like
    ``liu2013-setup.toml``: tests and the emulator use it. No environment.
    """
    try:
        return SetupConfig.model_validate(read_toml(path))
    except ValidationError as exc:
        problems = [(format_loc(loc), msg) for loc, msg in located_messages(exc)]
        raise ConfigFileError(str(path), problems) from None


def _environment() -> tuple[dict[str, Any], dict[str, Loc], list[Problem]]:
    """(values as nested dict, variable -> key path, problems) from ``WMPS_*``.

    A variable's own text is marked `EnvText` (parsed as its key's type); a
    JSON value keeps JSON's types. A list key takes a JSON array only.
    """
    env_vars: dict[str, Loc] = {}
    problems: list[Problem] = []
    fields = ServiceConfig.model_fields
    #: variables whose key path goes below a key that holds no table, and that key's path
    misplaced: dict[str, Loc] = {}
    for name in os.environ:
        if not name.upper().startswith(ENV_PREFIX):
            continue
        loc: Loc = tuple(name[len(ENV_PREFIX) :].lower().split(ENV_DELIMITER))
        env_vars[name] = loc
        found = _misplaced(name, loc)
        if found is not None:
            where, message, misplaced[name] = found
            problems.append((where, message))
    # pydantic-settings reads only the fields of a class; any model class will do.
    source = EnvSettingsSource(
        cast(type[BaseSettings], ServiceConfig),
        case_sensitive=False,
        env_prefix=ENV_PREFIX,
        env_nested_delimiter=ENV_DELIMITER,
    )
    try:
        values = source()
    except SettingsError as exc:
        field = re.search(r'field "(\w+)"', str(exc))
        key = field.group(1) if field else ""
        var = ENV_PREFIX + key.upper()
        problems.append((key, f"environment variable {var} is not valid JSON"))
        return {}, {}, problems  # nothing applied: no file problem is the environment's
    for key in _LISTS:  # set by element (reported above) or not to an array (below)
        if key in values and not isinstance(values[key], list):
            del values[key]
    for name, below in misplaced.items():
        # It sets nothing (reported above), and no problem of the file's value is its. What
        # pydantic-settings made a table at the key is the misplaced variables' (a variable
        # of that key itself, set as well, left its text there).
        del env_vars[name]
        for depth in range(len(below), 0, -1):  # and the tables it alone made, left empty
            parent, key = _value_at(values, below[: depth - 1]), below[depth - 1]
            if not isinstance(parent, dict) or not isinstance(parent.get(key), Mapping):
                break
            if depth < len(below) and parent[key]:
                break
            del parent[key]
    applied = dict(env_vars)
    for name, loc in list(env_vars.items()):
        if loc[0] not in fields or _holds(values, loc):
            continue
        # A JSON null is dropped by pydantic-settings, so absent: the variable set nothing
        # (no problem of the file's value is its), and it is an error, not ignored.
        del env_vars[name]
        got = _json_kind(name)
        outer = sorted(other for other, at in applied.items() if _inside(loc, at))
        if outer:  # a table around it, set as well (and dropped with it, if null)
            message = f"{name}: not applied, as {outer[0]} sets {format_loc(applied[outer[0]])}"
            problems.append((format_loc(loc), message))
        elif loc[0] in _LISTS and len(loc) == 1:
            message = f"{name}: expected a list, as a JSON array [...], got {got}"
            problems.append((str(loc[0]), message))
        elif loc[0] not in _LISTS:
            expected = "a table, as a JSON object {...}" if _table_at(loc) else "a value"
            problems.append((format_loc(loc), f"{name}: expected {expected}, got {got}"))
    _mark_text(values, env_vars.values())
    return values, env_vars, problems


def _table(annotation: Any) -> tuple[type[BaseModel] | None, bool]:
    """(the table a key's annotation holds, or None; whether it holds a list)."""
    if get_origin(annotation) is tuple:
        return None, True
    options = get_args(annotation) if get_origin(annotation) in (Union, UnionType) else ()
    for option in (*options, annotation):
        if isinstance(option, type) and issubclass(option, BaseModel):
            return option, False
    return None, False


def _table_at(loc: Loc) -> bool:
    """Whether the key path ``loc`` (every key on it known) names a table."""
    model: type[BaseModel] | None = ServiceConfig
    for part in loc:
        field = model.model_fields.get(str(part)) if model is not None else None
        model = None if field is None else _table(field.annotation)[0]
    return model is not None


def _misplaced(name: str, loc: Loc) -> tuple[str, str, Loc] | None:
    """(printed key path, problem, path of the key it goes below) of a variable whose key
    path is not one: an unknown key above its last (or at the top), a key below one that
    holds a value (``WMPS_SOLVER__METHOD__X``: a method is no table) or below a list (set
    whole, as JSON); None for a path along tables (an unknown key last in a table is the
    model's to report, with the variable). The model fields are walked along the path,
    as pydantic-settings does not: it makes a table of any value a variable goes below."""
    model: type[BaseModel] = ServiceConfig
    for depth, part in enumerate(loc):
        field = model.model_fields.get(str(part))
        here = loc[: depth + 1]
        if field is None:
            if depth == 0 or depth < len(loc) - 1:
                return format_loc(loc), f"unknown key (environment variable {name})", here
            return None
        if depth == len(loc) - 1:
            return None
        table, is_list = _table(field.annotation)
        if is_list:
            whole = ENV_PREFIX + ENV_DELIMITER.join(str(p) for p in here).upper()
            message = f"{name}: a list is set whole, as JSON in {whole}, not by element"
            return format_loc(here), message, here
        if table is None:
            return (
                format_loc(loc),
                f"unknown key (environment variable {name}): {format_loc(here)} holds a "
                "value, not a table",
                here,
            )
        model = table
    return None


def _inside(loc: Loc, table: Loc) -> bool:
    """Whether key path ``loc`` lies inside (below) key path ``table``."""
    return len(table) < len(loc) and loc[: len(table)] == table


def _value_at(values: Mapping[str, Any], loc: Loc) -> Any:
    """The nested ``values`` at key path ``loc``, or None."""
    table: Any = values
    for part in loc:
        table = table.get(part) if isinstance(table, Mapping) else None
    return table


def _holds(values: Mapping[str, Any], loc: Loc) -> bool:
    """Whether the nested ``values`` have an entry at key path ``loc``."""
    table: Any = values
    for part in loc:
        if not isinstance(table, Mapping) or part not in table:
            return False
        table = table[part]
    return True


def _json_kind(name: str) -> str:
    """What the JSON in environment variable `name` is, in JSON's words."""
    try:
        value = json.loads(os.environ[name])  # pydantic-settings decoded it already
    except ValueError:  # text that is no JSON (a value pydantic-settings left out)
        return repr(os.environ[name])
    if isinstance(value, dict):
        return "a JSON object {...}"
    if isinstance(value, str):
        return f"the JSON string {value!r}"
    return json.dumps(value)  # null, true, false, a number


def _mark_text(values: dict[str, Any], locs: Iterable[Loc]) -> None:
    """Mark each variable's own text (not strings inside its JSON) as `EnvText`."""
    for loc in locs:
        table: Any = values
        for part in loc[:-1]:
            table = table.get(part) if isinstance(table, dict) else None
        if isinstance(table, dict) and isinstance(table.get(loc[-1]), str):
            table[loc[-1]] = EnvText(table[loc[-1]])


def _key(loc: Loc, sources: Sequence[tuple[Loc, str]]) -> str:
    """The printed key path, saying where its value came from where that is not the
    file (``sources``: key paths and where their values came from)."""
    text = format_loc(loc)
    matching = [(prefix, origin) for prefix, origin in sources if loc[: len(prefix)] == prefix]
    if matching:  # the most specific: a calibration file's key inside an environment's list
        return f"{text} ({max(matching, key=lambda m: len(m[0]))[1]})"
    return text


def _deep_merge(base: Mapping[str, Any], override: Mapping[str, Any]) -> dict[str, Any]:
    merged = dict(base)
    for key, value in override.items():
        if isinstance(value, Mapping) and isinstance(merged.get(key), Mapping):
            merged[key] = _deep_merge(merged[key], value)
        else:
            merged[key] = value
    return merged


def _resolve(
    data: dict[str, Any],
    key: tuple[str, ...],
    base: Path,
    problems: list[tuple[Loc, str]],
    *,
    optional: bool = False,
) -> None:
    """Make a file-name key absolute (relative to `base`) and check the file exists."""
    table: Any = data
    for part in key[:-1]:
        table = table.get(part) if isinstance(table, dict) else None
    if not isinstance(table, dict) or not isinstance(table.get(key[-1]), str):
        return
    try:
        file = (base / Path(table[key[-1]]).expanduser()).resolve()
        found, directory = file.is_file(), file.is_dir()
    except (OSError, RuntimeError) as exc:  # a name too long, ~nosuchuser: no such file
        problems.append((key, f"not a usable file name ({exc}): {table[key[-1]]!r}"))
        return
    if not found and not optional:
        what = "a directory, not a file" if directory else "file not found"
        problems.append((key, f"{what}: {file}"))
    table[key[-1]] = str(file)


def _is_file(path: str) -> bool:
    """Whether ``path`` names a file (False where the name itself is unusable)."""
    try:
        return Path(path).is_file()
    except OSError:
        return False


def _integer_id(transmitter: object) -> int | None:
    """A raw transmitter table's ``id`` where it is an integer, else None."""
    if not isinstance(transmitter, dict):
        return None
    value = transmitter.get("id")
    return value if any_of(value, (int,)) else None


def _from_calibration(path: object) -> str:
    """Where a value merged from the calibration file ``path`` came from, as problems say."""
    return f"from the calibration file {path}"


def _given_twice(path: object) -> str:
    """The problem of a value given in the configuration and in the calibration file."""
    return f"given here and in the calibration file {path}"


def _failed_supplies(path: str, transmitters: list[Any]) -> set[int]:
    """The indices of the configured ``transmitters`` whose extrinsics the calibration
    file ``path``, which failed to validate, would have supplied: those whose id its
    ``[[transmitters]]`` list, or all of them where it cannot be read that far (not
    TOML, no list of tables): one bad value in the file is one problem, not also every
    transmitter's rotation and translation "missing"."""
    try:
        raw = read_toml(path).get("transmitters")
    except ConfigFileError:
        raw = None
    everyone = set(range(len(transmitters)))
    if not isinstance(raw, list):
        return everyone
    listed = {_integer_id(t) for t in raw} - {None}
    return {i for i, t in enumerate(transmitters) if _integer_id(t) in listed}


#: The calibration's uncertainty of a transmitter's extrinsics, taken with them.
_UNCERTAINTY_KEYS = ("rotation_std_deg", "translation_std_mm", "extrinsic_covariance")
#: Intrinsics a calibration refined, and their uncertainty: they replace the configured
#: ones (a maker's values and certificate), which were what the refinement started from.
_REFINED_KEYS = ("n1", "n2", "delta_d_mm", "normal_std_deg", "delta_d_std_mm")


def _apply_calibration(
    data: dict[str, Any],
    require_extrinsics: bool,
    sources: list[tuple[Loc, str]],
    refined_notes: list[str],
    pending: set[int],
) -> list[tuple[Loc, str]]:
    """Fill the raw transmitters' extrinsics, their stated uncertainty (and refined
    intrinsics) from the calibration, each key so filled added to ``sources``, and a
    line to ``refined_notes`` for each transmitter whose configured intrinsics refined
    ones replaced.

    Problems: the file itself, ids that differ between configuration and
    calibration (where extrinsics are required), extrinsics (or a std the file
    states) given in both places. Where the file does not load, ``pending`` gets the
    indices of the transmitters it would have supplied (`_failed_supplies`), whose
    extrinsics are then not also reported missing.
    """
    path = data["calibration"]
    transmitters = data.get("transmitters")
    if not _is_file(path):
        # reported by _resolve; a file not there cannot say which it would supply
        if isinstance(transmitters, list):
            pending.update(range(len(transmitters)))
        return []
    try:
        calibration = read_calibration(path)
    except ConfigFileError as exc:
        if isinstance(transmitters, list):
            pending.update(_failed_supplies(path, transmitters))
        return [(("calibration",), line) for line in str(exc).splitlines()]
    if not isinstance(transmitters, list):
        return []
    calibrated = calibration.by_id()
    origin = _from_calibration(path)
    problems: list[tuple[Loc, str]] = []
    # Only ids that are integers are matched (a list or table is unhashable, true is not
    # 1): the model reports any other as the wrong type, at its key.
    ids = [_integer_id(t) for t in transmitters]
    config_ids = {i for i in ids if i is not None}
    missing = sorted(i for i in config_ids if i not in calibrated)
    extra = sorted(set(calibrated) - config_ids)
    # Without required extrinsics (the calibrate command) a transmitter added to the cell
    # since the file was made is what the new calibration is for, not a mismatch.
    if require_extrinsics and (missing or extra):
        detail = []
        if missing:
            detail.append(f"not calibrated in {path}: {missing}")
        if extra:
            detail.append(f"in {path} but not configured: {extra}")
        problems.append((("calibration",), "transmitter ids do not match: " + "; ".join(detail)))
    for i, (t, tid) in enumerate(zip(transmitters, ids, strict=True)):
        if tid is None or tid not in calibrated:
            continue
        cal = calibrated[tid]
        stated = [key for key in _UNCERTAINTY_KEYS if getattr(cal, key) is not None]
        given = [key for key in ("rotation", "translation_mm", *stated) if key in t]
        problems += [(("transmitters", i, key), _given_twice(path)) for key in given]
        refined = [key for key in _REFINED_KEYS if getattr(cal, key) is not None]
        replaced = [key for key in refined if key in t]
        if replaced:
            refined_notes.append(
                f"transmitter {tid}: the calibration file's refined {', '.join(refined)} "
                f"replace the configured {', '.join(replaced)}"
            )
        for key in ("rotation", "translation_mm", *stated, *refined):
            if key in given:  # reported; the configuration's value stays, where it was given
                continue
            value = getattr(cal, key)
            t[key] = [list(row) for row in value] if key == "rotation" else value
            sources.append((("transmitters", i, key), origin))
    # the tables of all transmitters; with ids that differ (reported above, or of no
    # concern to calibrate) they are not taken
    for key in ("extrinsic_covariance", "intrinsic_response"):
        table = getattr(calibration, key)
        if table is None or not set(table.transmitters) <= config_ids:
            continue
        if key in data:  # reported; the configuration's stays
            problems.append(((key,), _given_twice(path)))
        else:
            sources.append(((key,), origin))
            data[key] = table.model_dump()
    return problems
