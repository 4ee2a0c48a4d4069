"""Rows whose noise is partly shared by a revolution, made independent (whitened).

A crossing's residual error (mm) is its own noise plus its lever times the
error its revolution shares (`geometry.RevolutionJitter`):
``eps_k = p_k n_k + u_k e_g``, ``n_k`` and ``e_g`` standard normal, ``p_k`` the
independent part of its sigma and ``u_k = lever_k * sigma_shared_k``. Within
one revolution g the covariance is ``P (I + v v^T) P`` with ``P = diag(p)`` and
``v = u / p``; revolutions are independent, so the covariance is block diagonal.

Least squares with it is least squares on whitened rows ``W (x / p)``, with
``W = I - beta v v^T`` per block and ``beta = (1 - 1 / sqrt(1 + |v|^2)) / |v|^2``:
then ``W^T W = (I + v v^T)^-1`` (the matrix inversion lemma), so ``|W (r / p)|^2``
is the generalised chi-square ``r^T C^-1 r`` and ``(W J / p)^T (W J / p)`` the
information. A whitened row mixes in its revolution's rows by a rank-one term,
so every estimator on top of it (the LM loop, the covariance, the tracker's
update) stays as it is.

Per-row quantities (a crossing's own gate, a robust weight) keep using the
marginal sigma ``sqrt(p_k^2 + u_k^2)``, which is what ``PlaneSet.sigma_theta_rad``
already holds: marginally a crossing is as noisy as before, only no longer
independent of its revolution's others.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from wmps_acq.geometry import FloatArray, IntArray, RevolutionJitter

#: Below this |v|^2 a block's beta is its limit 1/2 (the formula loses digits there).
_TINY = 1e-12
#: The plain part of a sigma is kept above this share of it (a row all shared noise
#: would divide by zero; no crossing's own noise is that small).
_MIN_PLAIN = 1e-3


@dataclass(frozen=True)
class RowNoise:
    """The noise model of N rows at one pose (or S poses): plain sigmas and the whitening.

    ``plain`` (..., N): the independent part of each row's sigma (mm); ``v``
    (..., N): the shared part over it; ``jitter``: the rows' revolutions.
    """

    plain: FloatArray
    v: FloatArray
    jitter: RevolutionJitter
    _bv: FloatArray  # (..., N): beta of the row's block times v

    @classmethod
    def of(cls, plain: FloatArray, v: FloatArray, jitter: RevolutionJitter) -> RowNoise:
        """From the plain sigmas and the shared parts over them."""
        a = (v * v) @ jitter.membership  # |v|^2 per block
        safe = np.where(a > _TINY, a, 1.0)
        beta = np.where(a > _TINY, (1.0 - 1.0 / np.sqrt(1.0 + safe)) / safe, 0.5)
        return cls(plain, v, jitter, beta[..., jitter.revolution] * v)

    def residuals(self, r: FloatArray) -> FloatArray:
        """Whitened residuals ``W (r / p)``, r (..., N)."""
        x = r / self.plain
        sums = (self.v * x) @ self.jitter.membership  # (..., G)
        out: FloatArray = x - self._bv * sums[..., self.jitter.revolution]
        return out

    def jacobian(self, J: FloatArray) -> FloatArray:
        """Whitened Jacobian ``W (J / p)``, J (..., N, K)."""
        x = J / self.plain[..., None]
        sums = self.jitter.membership.T @ (self.v[..., None] * x)  # (..., G, K)
        out: FloatArray = x - self._bv[..., None] * sums[..., self.jitter.revolution, :]
        return out

    def select(self, rows: IntArray) -> RowNoise:
        """The noise of some rows (one pose): their own blocks."""
        return RowNoise.of(self.plain[rows], self.v[rows], self.jitter.select(rows))


def row_noise(
    sigma_mm: FloatArray, lever: FloatArray, jitter: RevolutionJitter | None
) -> RowNoise | None:
    """The noise of rows with marginal sigmas ``sigma_mm`` (..., N) at levers ``lever``
    (d r / d theta, mm/rad); None when nothing is shared (plain division then)."""
    if jitter is None:
        return None
    u = lever * jitter.sigma_rad
    plain = np.sqrt(np.maximum(sigma_mm * sigma_mm - u * u, (_MIN_PLAIN * sigma_mm) ** 2))
    return RowNoise.of(plain, u / plain, jitter)
