"""The strategy: which pose method answers a cycle, and the one entry point `solve_pose`.

Policy (docs/solvers.md has the table): ``auto`` uses the all-planes
maximum-likelihood estimator, which applies wherever any of the paper's methods
applies (its data requirement is a superset of theirs) and is the most accurate
of them; it reports ``method="all_planes"``. A forced method (``[solver] method``)
answers with that method or an `Insufficient` naming what its data requirement
lacks: never silently with another method.
"""

from __future__ import annotations

from wmps_acq.geometry import FloatArray, PlaneSet
from wmps_acq.solvers.all_planes import solve_all_planes
from wmps_acq.solvers.common import check_inputs
from wmps_acq.solvers.conventional import solve_conventional
from wmps_acq.solvers.model import MAX_CONDITION
from wmps_acq.solvers.result import Insufficient, PoseSolution
from wmps_acq.solvers.robust import LOSSES
from wmps_acq.solvers.six_point import DEFAULT_PENALTY, solve_six_point
from wmps_acq.solvers.three_point import solve_three_point

#: The seed paper's methods: each its own estimator (not a least-squares fit of the planes).
PAPER_METHODS = ("conventional", "three_point", "six_point")
METHODS = ("auto", *PAPER_METHODS, "all_planes")


def solve_pose(
    planes: PlaneSet,
    receivers_obj_mm: FloatArray,
    *,
    method: str = "auto",
    prior: PoseSolution | None = None,
    robust: bool = False,
    loss: str = "soft_l1",
    penalty: float = DEFAULT_PENALTY,
    max_condition: float = MAX_CONDITION,
) -> PoseSolution | Insufficient:
    """The pose of one rigid object from one cycle's plane crossings.

    ``receivers_obj_mm`` (M, 3) are the object-frame receiver positions that
    ``planes.receiver`` indexes. ``prior`` is the previous pose (a start value;
    the three-point method needs it). ``robust`` makes the all-planes estimator
    use a robust loss and exclude (and report) outlier crossings. Raises
    ValueError for an unknown method name (a configuration error, not data).
    """
    if method not in METHODS:
        raise ValueError(f"unknown solver method {method!r}; choose one of {METHODS}")
    bad = check_inputs(method, planes, receivers_obj_mm)
    if bad is not None:
        return bad
    if loss not in LOSSES:
        raise ValueError(f"unknown robust loss {loss!r}; choose one of {LOSSES}")
    if method == "conventional":
        return solve_conventional(planes, receivers_obj_mm, max_condition=max_condition)
    if method == "three_point":
        return solve_three_point(
            planes, receivers_obj_mm, prior=prior, max_condition=max_condition
        )
    if method == "six_point":
        return solve_six_point(
            planes, receivers_obj_mm, penalty=penalty, max_condition=max_condition
        )
    return solve_all_planes(
        planes, receivers_obj_mm, prior=prior, robust=robust, loss=loss,
        max_condition=max_condition,
    )
