"""Pose and point solvers: plane crossings (a `PlaneSet`) in, poses with covariance out.

Pure maths, no I/O. Entry points: `solve_pose` (the strategy, ``method="auto"``
by default) and `locate_point`. Every solver answers with a `PoseSolution` /
`PointSolution` or an explicit `Insufficient` saying what is missing; none
guesses. Conventions (frames, covariance order, noise model): `result` and
docs/solvers.md.
"""

from wmps_acq.solvers.locate import locate_point
from wmps_acq.solvers.result import Insufficient, PointSolution, PoseSolution
from wmps_acq.solvers.strategy import METHODS, PAPER_METHODS, solve_pose

__all__ = [
    "METHODS",
    "PAPER_METHODS",
    "Insufficient",
    "PointSolution",
    "PoseSolution",
    "locate_point",
    "solve_pose",
]
