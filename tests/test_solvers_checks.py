"""`check_inputs` (a compiled scan of the rows) refuses exactly the rows no solver can
use, whatever array, row and value is bad, and whatever dtype the caller's arrays have;
rows of another dtype are solved as their float64 values."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tests.exact_crossings import exact_planes, full_visibility
from tests.seed_setup import load_seed_setup, seed_pose
from wmps_acq.geometry import PlaneSet
from wmps_acq.solvers import Insufficient, PoseSolution, solve_pose
from wmps_acq.solvers.common import check_inputs

SETUP = load_seed_setup()
R_TRUE, T_TRUE = seed_pose()
PLANES = exact_planes(
    SETUP.array, SETUP.receivers_obj_mm @ R_TRUE.T + T_TRUE, full_visibility(6, [1, 2])
)
FLOAT_FIELDS = ["normals", "offsets", "tangents", "pivots", "sigma_theta_rad"]


def verdict(planes: PlaneSet, m: int = 6) -> str | None:
    out = check_inputs("m", planes, SETUP.receivers_obj_mm[:m])
    return None if out is None else out.reason


def test_good_rows_pass_in_any_dtype() -> None:
    assert verdict(PLANES) is None
    assert verdict(dataclasses.replace(PLANES, receiver=PLANES.receiver.astype(np.int32))) is None
    assert verdict(dataclasses.replace(PLANES, normals=PLANES.normals.astype(np.float32))) is None
    assert verdict(dataclasses.replace(PLANES, pivots=np.asfortranarray(PLANES.pivots))) is None


@pytest.mark.parametrize("name", FLOAT_FIELDS)
@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_a_non_finite_number_anywhere_is_refused(name: str, value: float) -> None:
    rng = np.random.default_rng(FLOAT_FIELDS.index(name))
    for _ in range(5):
        array = getattr(PLANES, name).copy()
        array.flat[rng.integers(array.size)] = value
        reason = verdict(dataclasses.replace(PLANES, **{name: array}))
        assert reason == "non-finite plane data or sigma <= 0"


@pytest.mark.parametrize("sigma", [0.0, -1e-6])
def test_a_sigma_that_is_not_positive_is_refused(sigma: float) -> None:
    s = PLANES.sigma_theta_rad.copy()
    s[-1] = sigma
    reason = verdict(dataclasses.replace(PLANES, sigma_theta_rad=s))
    assert reason == "non-finite plane data or sigma <= 0"


@pytest.mark.parametrize("index", [-1, 6, 100])
def test_a_receiver_outside_the_list_is_refused(index: int) -> None:
    receiver = PLANES.receiver.copy()
    receiver[3] = index
    reason = verdict(dataclasses.replace(PLANES, receiver=receiver))
    assert reason == "a plane names a receiver outside the object's receiver list"
    short = verdict(PLANES, m=int(PLANES.receiver.max()))  # one receiver short
    assert short == "a plane names a receiver outside the object's receiver list"


def test_malformed_rows_are_refused_not_raised() -> None:
    short = dataclasses.replace(PLANES, offsets=PLANES.offsets[:-1])
    flat = dataclasses.replace(PLANES, normals=PLANES.normals[:, :2])
    for planes in (short, flat):
        reason = verdict(planes)
        assert reason is not None
        assert reason.startswith("malformed plane data")
    assert isinstance(check_inputs("m", PLANES, SETUP.receivers_obj_mm[:, :2]), Insufficient)


@pytest.mark.parametrize("method", ["all_planes", "conventional", "auto"])
def test_rows_of_other_dtypes_solve_as_their_float64_values(method: str) -> None:
    """A caller's float32 / int32 arrays reach the compiled loops converted by `PlaneSet`:
    the pose is the one of the same values in the documented dtypes, to the last bit."""
    narrow = dataclasses.replace(
        PLANES, **{name: getattr(PLANES, name).astype(np.float32) for name in FLOAT_FIELDS},
        receiver=PLANES.receiver.astype(np.int32),
    )  # fmt: skip
    assert narrow.normals.dtype == np.float64
    assert narrow.receiver.dtype == np.int64
    widened = dataclasses.replace(
        PLANES, **{name: getattr(narrow, name).copy() for name in FLOAT_FIELDS}
    )
    got = solve_pose(narrow, SETUP.receivers_obj_mm, method=method)
    want = solve_pose(widened, SETUP.receivers_obj_mm, method=method)
    assert isinstance(got, PoseSolution)
    assert isinstance(want, PoseSolution)
    assert np.array_equal(got.R_obj2glob, want.R_obj2glob)
    assert np.array_equal(got.T_obj2glob_mm, want.T_obj2glob_mm)
    assert np.allclose(got.T_obj2glob_mm, T_TRUE, atol=0.05)  # float32 planes: ~um rounding
