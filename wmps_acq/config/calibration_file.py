"""The calibration file: transmitter extrinsics estimated by `wmps-acq calibrate`.

Format ``wmps-calibration/1`` (documented in docs/configuration.md)::

    [calibration]
    format = "wmps-calibration/1"
    created = 2026-12-12T06:30:00+00:00
    software_version = "0.1.0"
    recording = "bar-session.wmpsrec"
    bar_positions = 150
    reference_transmitter = 1
    rms_residual_mm = 0.0041
    bar_receivers = ["1:1", "1:2"]            # optional: the session's bar, as given
    bar_length_mm = 1200.0                    # optional
    bar_sigma_mm = 0.005                      # optional
    bar_length_std_mm = 0.0                   # optional
    control_points = "control.csv"            # optional, instead of reference_transmitter

    [[transmitters]]
    id = 1
    rotation = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    translation_mm = [0.0, 0.0, 0.0]
    rotation_std_deg = [0.0, 0.0, 0.0]        # optional, about global x, y, z
    translation_std_mm = [0.0, 0.0, 0.0]      # optional
    extrinsic_covariance = [[...], ...]       # optional, 6x6: rotation (rad), T (mm)
    n1 = [...]; n2 = [...]; delta_d_mm = ...  # optional refined intrinsics
    normal_std_deg = [...]; delta_d_std_mm = ...  # optional, their 1-sigma

    [extrinsic_covariance]                    # optional: all transmitters' joint one
    transmitters = [1, 2]
    parameters = "extrinsics"                 # or "extrinsics+intrinsics" (refined here)
    matrix = [[...], ...]                     # 12 x 12, six per transmitter as above
                                              # (20 x 20: then the four intrinsics each)

    [intrinsic_response]                      # optional: intrinsics held, not refined
    transmitters = [1, 2]
    matrix = [[...], ...]                     # 12 x 8: d extrinsics / d intrinsics

Frames as everywhere: ``x_glob = R x_tx + T``. A configuration names the file
with ``calibration = "PATH"``; `wmps_acq.config.loading` merges it.
"""

from __future__ import annotations

import contextlib
import os
import secrets
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Any, Self

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ModelWrapValidatorHandler,
    ValidationError,
    field_validator,
    model_validator,
)

from wmps_acq.config.extrinsic_uncertainty import (
    IntrinsicResponse,
    JointCovariance,
    StatedAlike,
    raw_table_problems,
)
from wmps_acq.config.fields import (
    Covariance6,
    Id8,
    Integer,
    Normal,
    Real,
    Rotation,
    Std3,
    Timestamp,
    Vector3,
    check_unique,
    validated_beside,
)
from wmps_acq.config.problems import ConfigFileError, format_loc, located_messages
from wmps_acq.config.toml_file import read_toml, toml_table

FORMAT = "wmps-calibration/1"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


#: A receiver as "processor:channel".
ReceiverId = Annotated[str, Field(pattern=r"^[0-9]+:[0-9]+$")]


class CalibrationHeader(_Strict):
    """``[calibration]``: what produced the file, from which data, how well."""

    format: str = FORMAT
    created: Timestamp
    software_version: str
    recording: str = Field(description="name of the recording the estimate used")
    bar_positions: Integer = Field(ge=0, description="number of scale-bar positions used")
    reference_transmitter: Integer | None = Field(
        None, description="transmitter fixing the gauge; None when control points fix it"
    )
    rms_residual_mm: Real = Field(ge=0)
    #: The session's scale bar as the command was given it (absent in files written before
    #: it was recorded): a calibration is traceable to its bar's certificate only if the
    #: file says which bar, which length and which uncertainties it assumed.
    bar_receivers: tuple[ReceiverId, ReceiverId] | None = Field(
        None, description='the bar\'s two receivers, "processor:channel"'
    )
    bar_length_mm: Annotated[Real, Field(gt=0)] | None = None
    bar_sigma_mm: Annotated[Real, Field(gt=0)] | None = Field(
        None, description="1-sigma of one position's bar length (centring, flexing)"
    )
    bar_length_std_mm: Annotated[Real, Field(ge=0)] | None = Field(
        None, description="1-sigma of the bar length itself (its certificate)"
    )
    control_points: str | None = Field(
        None, description="name of the control-point file that fixed the gauge"
    )

    @field_validator("format")
    @classmethod
    def _known_format(cls, value: str) -> str:
        if value != FORMAT:
            raise ValueError(f"unsupported format {value!r}: this version reads {FORMAT!r}")
        return value


class CalibratedTransmitter(_Strict, StatedAlike):
    """One transmitter's extrinsics, their 1-sigma uncertainty, refined intrinsics."""

    id: Id8
    rotation: Rotation
    translation_mm: Vector3
    rotation_std_deg: Std3 | None = None
    translation_std_mm: Std3 | None = None
    extrinsic_covariance: Covariance6 | None = None
    normal_std_deg: Std3 | None = None  # the refined intrinsics' (with n1, n2, delta_d_mm)
    delta_d_std_mm: Real | None = Field(None, ge=0)
    rms_residual_mm: Real | None = Field(None, ge=0)
    n1: Normal | None = None
    n2: Normal | None = None
    delta_d_mm: Real | None = None


class CalibrationFile(_Strict):
    """A whole calibration file."""

    calibration: CalibrationHeader
    transmitters: tuple[CalibratedTransmitter, ...] = Field(min_length=1)
    extrinsic_covariance: JointCovariance | None = None
    intrinsic_response: IntrinsicResponse | None = None

    @model_validator(mode="wrap")
    @classmethod
    def _joint_agrees(
        cls, data: Any, handler: ModelWrapValidatorHandler[Self]
    ) -> Self:
        # on the raw input, beside the other problems of the file (not after: skipped
        # on any of them)
        problems = raw_table_problems(CalibratedTransmitter, data)
        return validated_beside(cls.__name__, lambda: handler(data), problems)

    @field_validator("transmitters")
    @classmethod
    def _unique(
        cls, transmitters: tuple[CalibratedTransmitter, ...]
    ) -> tuple[CalibratedTransmitter, ...]:
        check_unique([t.id for t in transmitters], "transmitter")
        return transmitters

    def by_id(self) -> dict[int, CalibratedTransmitter]:
        """Transmitters keyed by id."""
        return {t.id: t for t in self.transmitters}


def read_calibration(path: str | Path) -> CalibrationFile:
    """Read and validate a calibration file; ConfigFileError lists every problem."""
    data = read_toml(path)
    try:
        return CalibrationFile.model_validate(data)
    except ValidationError as exc:
        problems = [
            (format_loc(loc), msg) for loc, msg in located_messages(exc, model=CalibrationFile)
        ]
        raise ConfigFileError(str(path), problems) from None


def write_calibration(
    path: str | Path,
    header: CalibrationHeader,
    transmitters: Sequence[CalibratedTransmitter],
    extrinsic_covariance: JointCovariance | None = None,
    intrinsic_response: IntrinsicResponse | None = None,
) -> None:
    """Write a calibration file that `read_calibration` reads back exactly.

    Validated first (a file we write must be one we accept), then written to a
    temporary name and renamed, so that a crash never leaves half a file.
    """
    checked = CalibrationFile(
        calibration=header,
        transmitters=tuple(transmitters),
        extrinsic_covariance=extrinsic_covariance,
        intrinsic_response=intrinsic_response,
    )
    parts = [
        f"# wMPS transmitter calibration ({FORMAT}), written by wmps-acq calibrate.\n",
        toml_table("[calibration]", checked.calibration.model_dump()),
    ]
    parts += [toml_table("[[transmitters]]", t.model_dump()) for t in checked.transmitters]
    if checked.extrinsic_covariance is not None:
        parts.append(
            toml_table("[extrinsic_covariance]", checked.extrinsic_covariance.model_dump())
        )
    if checked.intrinsic_response is not None:
        parts.append(
            toml_table("[intrinsic_response]", checked.intrinsic_response.model_dump())
        )
    target = Path(path)
    # a name of its own beside the target: two runs writing one output no longer write
    # into each other's temporary file (created as any file is: the umask's mode, which
    # the service's user must be able to read)
    tmp = target.with_name(f".{target.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    try:
        with tmp.open("x", encoding="utf-8") as file:
            file.write("\n".join(parts))
        tmp.replace(target)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
