"""Configuration problems: key paths, operator-facing messages, the exception.

A problem is ``(key_path, message)``; the key path is printed as the contract
shows it (``transmitters[1].n2``, list positions 0-based) and is empty for a
problem of the file as a whole (missing, TOML syntax).
"""

from __future__ import annotations

import difflib
import types
from collections.abc import Iterable, Mapping, Sequence
from typing import Annotated, Any, Literal, Union, get_args, get_origin

from pydantic import BaseModel, ValidationError
from pydantic_core import ErrorDetails
from pydantic_core.core_schema import ErrorType

from wmps_acq.config.fields import shown
from wmps_acq.errors import ConfigError

Loc = tuple[int | str, ...]
Problem = tuple[str, str]

#: pydantic's wording replaced where an operator would not know what it means.
_MISPLACED = (
    "unknown key here; it is a top-level key: put it above the first [table] header "
    "(TOML puts every key after a header into that table)"
)
_MESSAGES = {
    "extra_forbidden": "unknown key (a typo? every key is listed in docs/configuration.md)",
    "missing": "required key missing",
}
#: Lists of tagged tables and their tags: pydantic puts the tag into the location.
_TAGGED = {"inputs": {"udp", "serial"}}


def format_loc(loc: Loc) -> str:
    """A key path as the contract prints it: ``transmitters[1].n2`` (0-based)."""
    text = ""
    for part in loc:
        text += f"[{part}]" if isinstance(part, int) else (f".{part}" if text else str(part))
    return text


def clean_loc(loc: Sequence[int | str]) -> Loc:
    """The location without pydantic's union tag (``inputs[0].udp.bind`` -> ``inputs[0].bind``)."""
    parts = list(loc)
    if len(parts) > 2 and parts[2] in _TAGGED.get(str(parts[0]), ()):
        del parts[2]
    return tuple(parts)


def _alternatives(annotation: Any) -> list[Any]:
    """The types an annotation allows: ``Annotated`` unwrapped, unions flattened."""
    if get_origin(annotation) is Annotated:
        return _alternatives(get_args(annotation)[0])
    if get_origin(annotation) in (Union, types.UnionType):
        return [t for member in get_args(annotation) for t in _alternatives(member)]
    return [annotation]


def _follow(annotation: Any, part: int | str) -> Any:
    """The annotation one step of a pydantic location further in (a list position, a
    key, or the tag pydantic puts in the location of a tagged table), None where it
    leads nowhere."""
    models = []
    for t in _alternatives(annotation):
        if isinstance(part, int) and get_origin(t) in (tuple, list):
            return next((a for a in get_args(t) if a is not Ellipsis), None)
        if isinstance(t, type) and issubclass(t, BaseModel):
            models.append(t)
    if isinstance(part, int):
        return None
    for m in models:
        if part in m.model_fields:
            return m.model_fields[part].annotation
    for m in models:  # a tag: the table whose ``kind`` it is
        kind = m.model_fields.get("kind")
        if kind is not None and get_origin(kind.annotation) is Literal and part in get_args(
            kind.annotation
        ):
            return m
    return None


def _table_keys(model: type[BaseModel], loc: Sequence[int | str]) -> list[str]:
    """The keys the table at pydantic's location ``loc`` inside ``model`` takes (empty
    where the location cannot be followed)."""
    annotation: Any = model
    for part in loc:
        annotation = _follow(annotation, part)
    tables = [
        t for t in _alternatives(annotation) if isinstance(t, type) and get_origin(t) is None
    ]
    return [k for t in tables if issubclass(t, BaseModel) for k in t.model_fields]


def _did_you_mean(model: type[BaseModel] | None, loc: Sequence[int | str]) -> str:
    """``; did you mean KEY?`` for an unknown key ``loc[-1]`` close to one its table
    takes (``postion_mm``, ``topic_prefx``, ``bnid``), else ``; it is a key of [TABLE]``
    for one that another top-level table takes (``deadline_ms`` under ``[solver]``),
    else nothing."""
    if model is None or not loc or not isinstance(loc[-1], str):
        return ""
    key = loc[-1]
    close = difflib.get_close_matches(key, _table_keys(model, loc[:-1]), n=1, cutoff=0.7)
    if close:
        return f"; did you mean {close[0]}?"

    def takes(name: str) -> bool:
        return key in _table_keys(model, (name,)) or key in _table_keys(model, (name, 0))

    owners = [
        f"[[{name}]]" if get_origin(field.annotation) in (tuple, list) else f"[{name}]"
        for name, field in model.model_fields.items()
        if name != loc[0] and takes(name)
    ]
    return f"; it is a key of {' and '.join(owners)}" if owners else ""


def located_messages(
    exc: ValidationError,
    top_level: frozenset[str] = frozenset(),
    model: type[BaseModel] | None = None,
) -> list[tuple[Loc, str]]:
    """(location, message) of every error, without consequential noise.

    A list that is "too short after validation" only because its entries
    failed is not a problem of its own: that error is dropped when an error
    inside the list explains it. An unknown key of a table that is one of the
    ``top_level`` keys was written below a ``[table]`` header, where TOML puts it
    into that table: the message says so (a typo it is not). An unknown key close
    to one its table takes in ``model`` (the validated model) is named with it.
    """
    errors = [(clean_loc(e["loc"]), e) for e in exc.errors()]
    out = []
    for loc, e in errors:
        inner = any(len(o) > len(loc) and o[: len(loc)] == loc for o, _ in errors)
        if e["type"] == "too_short" and inner:
            continue
        if e["type"] == "union_tag_invalid":  # the key whose value is wrong: ``kind``
            loc = (*loc, str(e.get("ctx", {}).get("discriminator", "")).strip("'"))
        if e["type"] == "extra_forbidden" and len(loc) > 1 and loc[-1] in top_level:
            out.append((loc, _MISPLACED))
            continue
        hint = _did_you_mean(model, e["loc"]) if e["type"] == "extra_forbidden" else ""
        out.append((loc, _message(e, loc) + hint))
    return out


#: pydantic's bound errors: the bound's name in the error context, and how it reads.
_BOUNDS = {
    "greater_than": ("gt", ">"),
    "greater_than_equal": ("ge", ">="),
    "less_than": ("lt", "<"),
    "less_than_equal": ("le", "<="),
}


#: pydantic's type errors, and what the key takes in the words of the configuration's own
#: messages (``expected an integer, got the string '1883'``, `fields`).
_EXPECTED = {
    "string_type": "a string",
    "tuple_type": "a list", "list_type": "a list", "set_type": "a list",
    "dict_type": "a table", "model_type": "a table", "model_attributes_type": "a table",
    "dataclass_type": "a table",
    "bool_type": "true or false", "bool_parsing": "true or false",
    "int_type": "an integer", "int_from_float": "an integer",
    "float_type": "a number", "float_parsing": "a number",
    "datetime_type": "a TOML date-time", "datetime_parsing": "a TOML date-time",
    "date_type": "a TOML date", "date_parsing": "a TOML date",
}  # fmt: skip
#: pydantic's own error types (ours, `fields.config_error`, carry their whole text).
_PYDANTIC_ERRORS = frozenset(get_args(ErrorType))
#: Errors whose value is not the point (a key that should not be there, or is not).
_NO_VALUE = frozenset({"missing", "extra_forbidden"})


#: Keys whose values are never printed (docs/configuration.md: the password).
_SECRET_KEYS = frozenset({"password"})


def _secret_message(error: ErrorDetails, given: Any) -> str:
    """A problem of a secret's value, naming only its kind."""
    if error["type"] in _NO_VALUE:
        return _MESSAGES.get(error["type"], error["msg"])
    kinds = ((bool, "a boolean"), (int, "an integer"), (float, "a number"),
             (str, "a string"), (Mapping, "a table"), (list | tuple, "a list"))  # fmt: skip
    kind = next((word for t, word in kinds if isinstance(given, t)), type(given).__name__)
    return f"expected {_EXPECTED.get(error['type'], 'a string')}, got {kind} (not shown: secret)"


def _message(error: ErrorDetails, loc: Loc = ()) -> str:
    """The problem in the words of the configuration's other messages (``expected ..., got
    ...``), naming the value found; pydantic's own text only where none is written (with
    the value found). ``loc``: where it is, for a hint."""
    ctx = error.get("ctx", {})
    given = error.get("input")
    if "detail" in ctx or error["type"] not in _PYDANTIC_ERRORS:  # ours: written whole
        return error["msg"]
    if loc and loc[-1] in _SECRET_KEYS:
        return _secret_message(error, given)
    if error["type"] in _BOUNDS:
        bound, relation = _BOUNDS[error["type"]]
        return f"expected a number {relation} {ctx.get(bound)}, got {given!r}"
    if error["type"] == "finite_number":
        return f"expected a finite number, got {given!r}"
    if error["type"] == "int_parsing":
        return f"expected an integer, got {given!r}"
    if error["type"] == "string_pattern_mismatch":
        return f"expected text matching {ctx.get('pattern')}, got {given!r}"
    if error["type"] == "union_tag_not_found":
        return f"required key {ctx.get('discriminator', '')} missing (it selects the kind of table)"
    if error["type"] == "union_tag_invalid":
        return f"unknown kind {ctx.get('tag')!r}: expected one of {ctx.get('expected_tags', '')}"
    if error["type"] in ("too_short", "string_too_short") and isinstance(given, str):
        return f"expected at least {ctx.get('min_length')} character(s), got {shown(given)}"
    if error["type"] in ("too_long", "string_too_long") and isinstance(given, str):
        return f"expected at most {ctx.get('max_length')} characters, got {len(given)}"
    if error["type"] == "too_short" and "min_length" in ctx:
        return f"needs at least {ctx['min_length']} entries, got {ctx.get('actual_length', 0)}"
    if error["type"] in _EXPECTED:
        message = f"expected {_EXPECTED[error['type']]}, got {shown(given)}"
        if _EXPECTED[error["type"]] == "a list" and isinstance(given, Mapping) and len(loc) == 1:
            message += f": write each entry as a [[{loc[0]}]] table ([{loc[0]}] is one table)"
        return message
    if error["type"] == "literal_error":
        return f"expected {ctx.get('expected')}, got {shown(given)}"
    if error["type"] == "value_error" and "error" in ctx:
        return str(ctx["error"])  # the validator's own words, without "Value error, "
    if error["type"] in _MESSAGES:
        return _MESSAGES[error["type"]]
    if error["type"] in _NO_VALUE:
        return error["msg"]
    return f"{error['msg']}, got {shown(given)}"


class ConfigFileError(ConfigError):
    """Every problem of one configuration file (and the environment applied to it).

    ``str()`` is one line per problem, each prefixed by the file, as
    ``check-config`` and ``run`` print it.
    """

    def __init__(self, source: str, problems: Iterable[Problem]) -> None:
        self.source = source
        self.problems: list[Problem] = list(problems)
        super().__init__(self._text())

    def _text(self) -> str:
        return "\n".join(
            f"{self.source}: {key}: {message}" if key else f"{self.source}: {message}"
            for key, message in self.problems
        )

    def __str__(self) -> str:
        return self._text()


def any_of(value: Any, kinds: tuple[type, ...]) -> bool:
    """isinstance that does not count bools as ints (TOML keeps them apart)."""
    return isinstance(value, kinds) and not isinstance(value, bool)
