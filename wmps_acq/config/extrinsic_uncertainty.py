"""A transmitter's stated calibration uncertainty: its 1-sigmas, its covariance, or both.

A transmitter's table (in the calibration file or the configuration) may state its
extrinsics' 1-sigma as ``rotation_std_deg`` and ``translation_std_mm`` and their full
6x6 ``extrinsic_covariance`` (rotation about the global x, y, z in rad, then T in mm;
e.g. from a survey of that transmitter). Stated together, the 1-sigmas must be the
covariance's. A calibration of several transmitters correlates their errors (a
bundle's rotation and translation errors of one transmitter largely cancel in the
volume, and its transmitters are tied through its gauge), so `wmps-acq calibrate`
writes their joint covariance as the ``[extrinsic_covariance]`` table
(`JointCovariance`) and each transmitter's 1-sigmas beside it for a reader; alone,
the 1-sigmas would overstate what the calibration does to a pose several-fold.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any, Literal, Protocol, Self, TypeVar

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ModelWrapValidatorHandler,
    ValidationError,
    field_validator,
    model_validator,
)

from wmps_acq.config.fields import Id8, Real, check_unique, field_values, validated_beside
from wmps_acq.config.problems import Loc
from wmps_acq.errors import GeometryError
from wmps_acq.geometry import FloatArray, covariance_matrix

ModelT = TypeVar("ModelT", bound=BaseModel)

#: Stated 1-sigmas may differ from the roots of the covariance's diagonal by this
#: (relative). `calibrate` writes both with ``repr``, so they agree exactly; 1e-6 admits
#: values printed to 7 significant digits, not fewer.
AGREEMENT = 1e-6


class StatedUncertainty(Protocol):
    """What a transmitter's table (configuration or calibration file) states (``id`` None:
    not known, malformed)."""

    @property
    def id(self) -> int | None: ...
    @property
    def rotation_std_deg(self) -> Sequence[float] | None: ...
    @property
    def translation_std_mm(self) -> Sequence[float] | None: ...
    @property
    def extrinsic_covariance(self) -> Sequence[Sequence[float]] | None: ...
    @property
    def normal_std_deg(self) -> Sequence[float] | None: ...
    @property
    def delta_d_std_mm(self) -> float | None: ...


@dataclass(frozen=True)
class Stated:
    """What a raw transmitter table validly states (`stated_of`): a key that is malformed
    (its own error says so) is None here, as one not stated."""

    id: int | None = None
    rotation_std_deg: Sequence[float] | None = None
    translation_std_mm: Sequence[float] | None = None
    extrinsic_covariance: Sequence[Sequence[float]] | None = None
    normal_std_deg: Sequence[float] | None = None
    delta_d_std_mm: float | None = None


def stated_of(model: type[BaseModel], data: Any) -> Stated | None:
    """What the raw table ``data`` of a transmitter ``model`` validly states; None when it
    is no table. The checks across its keys run on it beside the keys' own checks (an
    after validator was skipped on any error of the table)."""
    if not isinstance(data, Mapping | model):
        return None
    return Stated(**field_values(model, data, [f.name for f in fields(Stated)]))


def valid_or_none(model: type[ModelT], data: Any) -> ModelT | None:
    """``data`` validated as ``model``, or None when absent or invalid (its own errors are
    reported where it is validated as a field)."""
    if data is None or isinstance(data, model):
        return data
    try:
        return model.model_validate(data)
    except ValidationError:
        return None


#: The 1-sigma keys of a transmitter's extrinsics and of its intrinsics: each key, the
#: parameters of its covariance it states, and whether they are angles (the key in
#: degrees, the covariance in rad).
EXTRINSIC_SIGMAS = (
    ("rotation_std_deg", slice(0, 3), True), ("translation_std_mm", slice(3, 6), False)
)
INTRINSIC_SIGMAS = (
    ("normal_std_deg", slice(0, 3), True), ("delta_d_std_mm", slice(3, 4), False)
)


def sigmas_covariance(
    transmitter: StatedUncertainty, sigmas: tuple[tuple[str, slice, bool], ...]
) -> FloatArray | None:
    """The diagonal covariance (rad, mm) the 1-sigma keys ``sigmas`` of a transmitter
    state (uncorrelated; a part not stated counts as exact), or None when none is."""
    std = np.zeros(sigmas[-1][1].stop)
    stated = False
    for key, part, angle in sigmas:
        value = getattr(transmitter, key)
        if value is not None:
            std[part] = np.radians(value) if angle else value
            stated = True
    if not stated:
        return None
    out: FloatArray = np.diag(std * std)
    return out


#: The largest finite float: a variance (a 1-sigma squared, in rad or mm) must not
#: exceed it, or the covariance the poses carry is infinite.
LARGEST_FLOAT = float(np.finfo(np.float64).max)


def unsquarable(
    transmitter: StatedUncertainty,
    sigmas: tuple[tuple[str, slice, bool], ...] = EXTRINSIC_SIGMAS + INTRINSIC_SIGMAS,
) -> list[tuple[str, str]]:
    """(key, problem) for each 1-sigma key of ``sigmas`` whose variance (its square, in rad
    or mm) is beyond the largest float: finite as written (``1e160``), it made the
    covariance infinite, which the transmitter model refuses."""
    problems = []
    for key, _, angle in sigmas:
        value = getattr(transmitter, key)
        if value is None:
            continue
        std = np.atleast_1d(np.asarray(value, dtype=np.float64))
        with np.errstate(over="ignore"):
            in_model = np.radians(std) if angle else std
            if np.all(np.isfinite(in_model * in_model)):
                continue
        bound = np.sqrt(LARGEST_FLOAT)
        unit = "mm"
        if angle:
            bound, unit = np.degrees(bound), "deg"
        shown = list(value) if isinstance(value, Sequence) else value
        problems.append((
            key,
            f"expected 1-sigmas below {bound:.4g} {unit} (squared, a variance over "
            f"{LARGEST_FLOAT:.4g} is not a finite number), got {shown!r}",
        ))  # fmt: skip
    return problems


def stated_covariance(transmitter: StatedUncertainty) -> FloatArray | None:
    """The extrinsics' 6x6 covariance (rad, mm): the stated one, else the 1-sigmas'
    (`sigmas_covariance`), else None."""
    if transmitter.extrinsic_covariance is not None:
        return np.array(transmitter.extrinsic_covariance, dtype=np.float64)
    return sigmas_covariance(transmitter, EXTRINSIC_SIGMAS)


def disagreements(
    transmitter: StatedUncertainty,
    covariance: Sequence[Sequence[float]] | FloatArray | None,
    covariance_name: str = "extrinsic_covariance",
    sigmas: tuple[tuple[str, slice, bool], ...] = EXTRINSIC_SIGMAS,
) -> list[tuple[str, str]]:
    """(key, problem) for each 1-sigma of ``sigmas`` the transmitter states that is not
    its covariance's (named in the problem as ``covariance_name``)."""
    if covariance is None:
        return []
    roots = np.sqrt(np.diag(np.array(covariance, dtype=np.float64)))
    problems = []
    for key, part, angle in sigmas:
        stated = getattr(transmitter, key)
        if stated is None:
            continue
        expected = np.degrees(roots[part]) if angle else roots[part]
        values = np.atleast_1d(np.asarray(stated, dtype=np.float64))
        if not np.allclose(values, expected, rtol=AGREEMENT, atol=0.0):
            problems.append((
                key,
                f"{values.tolist()} are not the roots of {covariance_name}'s diagonal "
                f"({expected.tolist()})",
            ))  # fmt: skip
    return problems


#: ``parameters`` of a joint covariance, and how many each transmitter has: its
#: extrinsics, or its extrinsics then its intrinsics (`geometry.INTRINSIC_NAMES`; a
#: calibration that refined them).
PARAMETERS = {"extrinsics": 6, "extrinsics+intrinsics": 10}


class _TransmittersTable(BaseModel):
    """A table over several transmitters, named by their ids (unique) in its order."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    transmitters: tuple[Id8, ...] = Field(min_length=1)

    @field_validator("transmitters")
    @classmethod
    def _unique(cls, ids: tuple[int, ...]) -> tuple[int, ...]:
        check_unique(list(ids), "transmitter")
        return ids


class JointCovariance(_TransmittersTable):
    """``[extrinsic_covariance]``: the joint covariance of several transmitters' extrinsics,
    with the correlations between them that a calibration of them all gives (`wmps-acq
    calibrate` writes it): ``matrix`` is 6n x 6n, six rows and columns per transmitter in
    the order of ``transmitters`` (their ids), each six as `extrinsic_covariance`'s. With
    ``parameters = "extrinsics+intrinsics"`` (a calibration that refined the intrinsics)
    it is 10n x 10n: per transmitter the six, then its intrinsics (n1 tilt, n2 tilt, n2
    azimuth in rad, delta_d in mm)."""

    parameters: Literal["extrinsics", "extrinsics+intrinsics"] = "extrinsics"
    matrix: tuple[tuple[Real, ...], ...]

    @property
    def per_transmitter(self) -> int:
        """Parameters of each transmitter in ``matrix``: 6 or 10."""
        return PARAMETERS[self.parameters]

    @model_validator(mode="wrap")
    @classmethod
    def _a_covariance(
        cls, data: Any, handler: ModelWrapValidatorHandler[Self]
    ) -> Self:
        values = field_values(cls, data, ("transmitters", "parameters", "matrix"))
        problems: list[tuple[Loc, str]] = []
        if len(values) == 3:  # not with one of them malformed
            try:
                size = PARAMETERS[values["parameters"]] * len(values["transmitters"])
                covariance_matrix(values["matrix"], size)
            except (GeometryError, ValueError) as exc:
                problems.append((("matrix",), str(exc)))
        return validated_beside(cls.__name__, lambda: handler(data), problems)

    def block(self, transmitter_id: int) -> FloatArray:
        """One transmitter's own block: 6x6, or 10x10 with its intrinsics."""
        P = self.per_transmitter
        k = P * self.transmitters.index(transmitter_id)
        out: FloatArray = np.array(self.matrix)[k : k + P, k : k + P]
        return out


#: How a problem names the joint covariance table where it is the file's own.
JOINT_TABLE = "[extrinsic_covariance]"


class IntrinsicResponse(_TransmittersTable):
    """``[intrinsic_response]``: how a calibration that held the transmitters' intrinsics
    absorbed an error of them into their extrinsics, ``de = M di`` (`wmps-acq calibrate`
    writes it): ``matrix`` is 6n x 4n, six rows per transmitter (its extrinsics, as
    `extrinsic_covariance`'s) and four columns per transmitter (its intrinsics, as
    ``normal_std_deg`` and ``delta_d_std_mm`` state them, in rad and mm), both in the
    order of ``transmitters``. With the intrinsics' stated 1-sigmas it gives the poses
    the correlation a calibration made between its extrinsics and them
    (`geometry.TransmitterArray`)."""

    matrix: tuple[tuple[Real, ...], ...]

    @model_validator(mode="wrap")
    @classmethod
    def _sized(
        cls, data: Any, handler: ModelWrapValidatorHandler[Self]
    ) -> Self:
        values = field_values(cls, data, ("transmitters", "matrix"))
        problems: list[tuple[Loc, str]] = []
        if len(values) == 2:
            n, matrix = len(values["transmitters"]), values["matrix"]
            if len(matrix) != 6 * n or any(len(row) != 4 * n for row in matrix):
                problems.append((("matrix",), f"needs {6 * n} rows of {4 * n} numbers"))
        return validated_beside(cls.__name__, lambda: handler(data), problems)


def _configured(transmitters: Sequence[StatedUncertainty | None]) -> tuple[dict[int, int], bool]:
    """{id: position} of the transmitters whose id is known, and whether every one's is
    (else an id a table names may be one of those: none is said not to be configured)."""
    configured = {t.id: k for k, t in enumerate(transmitters) if t is not None and t.id is not None}
    complete = all(t is not None and t.id is not None for t in transmitters)
    return configured, complete


def response_problems(
    transmitters: Sequence[StatedUncertainty | None],
    joint: JointCovariance | None,
    response: IntrinsicResponse,
) -> list[tuple[Loc, str]]:
    """Where an intrinsic response does not fit: ids not configured, or beside a joint
    covariance that holds the intrinsics already (a refinement's). A transmitter None
    (its table or id malformed) is not known."""
    configured, complete = _configured(transmitters)
    problems: list[tuple[Loc, str]] = []
    unknown = [i for i in response.transmitters if i not in configured]
    if unknown and complete:
        problems.append((("intrinsic_response", "transmitters"),
                         f"transmitter(s) {unknown} not in [[transmitters]]"))  # fmt: skip
    if joint is not None and joint.per_transmitter > 6:
        problems.append((("intrinsic_response",), "given beside an [extrinsic_covariance] "
                         "that holds the intrinsics (refined): it is for held intrinsics"))
    return problems


def joint_problems(
    transmitters: Sequence[StatedUncertainty | None],
    joint: JointCovariance,
    table: str = JOINT_TABLE,
) -> list[tuple[Loc, str]]:
    """Where a joint covariance and the transmitters' own statements disagree: an id it
    names that is not configured, a transmitter's own covariance beside it, 1-sigmas that
    are not its blocks'. ``table`` names the joint covariance in the problems (another
    file's, merged in, says so). A transmitter None (its table or id malformed) is not
    known."""
    configured, complete = _configured(transmitters)
    problems: list[tuple[Loc, str]] = []
    unknown = [i for i in joint.transmitters if i not in configured]
    if unknown and complete:
        where = ("extrinsic_covariance", "transmitters")
        problems.append((where, f"transmitter(s) {unknown} not in [[transmitters]]"))
    for tid in joint.transmitters:
        if tid not in configured:
            continue
        k = configured[tid]
        t = transmitters[k]
        assert t is not None  # configured holds only those
        if t.extrinsic_covariance is not None:
            problems.append((
                ("transmitters", k, "extrinsic_covariance"),
                f"given here and in {table} (which holds this transmitter's)",
            ))  # fmt: skip
        block = joint.block(tid)
        name = f"this transmitter's block of {table}"
        stated = disagreements(t, block[:6, :6], name)
        if joint.per_transmitter > 6:
            stated += disagreements(t, block[6:, 6:], name, INTRINSIC_SIGMAS)
        problems += [(("transmitters", k, key), message) for key, message in stated]
    return problems


class StatedAlike(BaseModel):
    """A transmitter table's 1-sigmas checked against its covariance (`stated_problems`),
    beside its other problems: the same rule in the configuration and the calibration
    file."""

    @model_validator(mode="wrap")
    @classmethod
    def _stated_alike(cls, data: Any, handler: ModelWrapValidatorHandler[Self]) -> Self:
        problems = stated_problems(stated_of(cls, data))
        return validated_beside(cls.__name__, lambda: handler(data), problems)


def stated_problems(transmitter: StatedUncertainty | None) -> list[tuple[Loc, str]]:
    """(key path in the transmitter's table, problem) where its 1-sigmas are no variance's
    (`unsquarable`) or are not its covariance's."""
    if transmitter is None:
        return []
    problems = unsquarable(transmitter)
    beyond = {key for key, _ in problems}
    problems += [
        (key, message)
        for key, message in disagreements(transmitter, transmitter.extrinsic_covariance)
        if key not in beyond  # that they are not its roots follows
    ]
    return [((key,), message) for key, message in problems]


def table_problems(
    transmitters: Sequence[StatedUncertainty | None] | None,
    joint: JointCovariance | None,
    table: str = JOINT_TABLE,
    response: IntrinsicResponse | None = None,
) -> list[tuple[Loc, str]]:
    """Where a joint covariance or an intrinsic response and the transmitters disagree
    (none known, their list malformed: nothing to compare)."""
    if transmitters is None:
        return []
    problems = [] if joint is None else joint_problems(transmitters, joint, table)
    if response is not None:
        problems += response_problems(transmitters, joint, response)
    return problems


def raw_table_problems(
    model: type[BaseModel], data: Any, table: str = JOINT_TABLE
) -> list[tuple[Loc, str]]:
    """`table_problems` of the raw tables of a setup or calibration file ``data`` (``model``
    its transmitters' model): the valid joint tables against what each transmitter validly
    states, beside the problems of the rest."""
    if isinstance(data, BaseModel):
        data = dict(data)
    if not isinstance(data, Mapping):
        return []
    raw = data.get("transmitters")
    transmitters = [stated_of(model, t) for t in raw] if isinstance(raw, list | tuple) else None
    joint = valid_or_none(JointCovariance, data.get("extrinsic_covariance"))
    response = valid_or_none(IntrinsicResponse, data.get("intrinsic_response"))
    return table_problems(transmitters, joint, table, response)
