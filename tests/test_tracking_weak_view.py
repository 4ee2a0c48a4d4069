"""A still body seen only through a near-critical minimal geometry: the track's poses
must stay within their stated covariance or not be published.

Receivers 1, 3, 5 each by one transmitter (6 planes, `seed_setup` "three_by_one") at the
tracking tests' start pose, 3.4-3.6 m from both transmitters: the planes fix the pose
only non-linearly (1-sigma about z ~2.8 deg at the truth, much less at the estimates).
The static solver refuses such cycles (not determined to first order); the track's own
update, stated at its estimate and fed back as the next prior, drifted 1-3 mm at a
stated 0.35-0.5 mm (NEES mean 50) before the update got the same check.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from tests.seed_setup import PATTERNS
from tests.tracking_scenes import moves, scenario, simulate, track
from wmps_acq.geometry import FloatArray, IntArray
from wmps_acq.solvers import Insufficient, PoseSolution

CHI2_6_999 = 22.46
SEEN_UNTIL = 0.5
_WEAK = set(PATTERNS["three_by_one"])


def _weak_view(t: FloatArray, receiver: IntArray, tx: int, plane: int) -> NDArray[np.bool_]:
    """Everything until `SEEN_UNTIL`, then receivers 1, 3, 5 by one transmitter each."""
    late = np.array([(int(r), tx, plane) in _WEAK for r in receiver], dtype=bool)
    out: NDArray[np.bool_] = (t < SEEN_UNTIL) | late
    return out


def test_a_still_body_on_six_near_critical_planes_is_tracked_honestly_or_refused() -> None:
    records = track(simulate(scenario(moves(0.0), 2.0), seed=3, visibility=_weak_view),
                    robust=True)  # fmt: skip
    weak = [r for r in records if r.t > SEEN_UNTIL + 0.05]
    assert len(weak) > 40
    published = [r for r in weak if r.error is not None]
    nees = np.array([r.nees for r in published])
    # Within the stated covariance: none beyond chi2(6) 99.9 % (the old track published
    # all 43 cycles, NEES mean 8.7, 5 beyond it, up to 31.5).
    assert nees.size == 0 or float(nees.max()) <= CHI2_6_999, nees
    for r in weak:  # a cycle without a pose says why
        s = r.result.solution
        if not isinstance(s, PoseSolution):
            assert isinstance(s, Insufficient)
            assert s.reason
    reasons = [r.result.solution.reason for r in weak
               if isinstance(r.result.solution, Insufficient)]  # fmt: skip
    assert any("not determined to first order" in why for why in reasons)
