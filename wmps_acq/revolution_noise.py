"""Noise that the crossings of one transmitter revolution share, and its whitening.

A transmitter's scan angle divides a delay by the period of the revolution
before (WSP/1 section 1), so when the spin rate jitters from one revolution
to the next, every crossing of one revolution errs by the same relative
amount: ``theta_k * e`` with one ``e`` for all of them, whichever receiver or
object saw them. A crossing's angular error is then its own noise (1-sigma
``plain_k``) plus that shared part (1-sigma ``shared_k = sigma_e theta_k``);
revolutions are independent of each other.

In residual space (mm, ``lever_k = d r_k / d theta``) one revolution's
covariance is ``P (I + v v^T) P`` with ``P = diag(|lever| plain)`` and
``v_k = sign(lever_k) rho_k``, ``rho = shared / plain``: the ratio is a property
of the crossings, not of the pose. Least squares with it is least squares on
whitened rows ``W P^-1 x``, ``W = I - beta v v^T`` per revolution with
``beta = (1 - 1 / sqrt(1 + |v|^2)) / |v|^2``: then ``W^T W = (I + v v^T)^-1``
(the matrix inversion lemma), so ``|W P^-1 r|^2`` is the generalised chi-square
``r^T C^-1 r`` and ``(W P^-1 J)^T (W P^-1 J)`` the information. A whitened row
mixes in its revolution's rows by a rank-one term, so every estimator on top
(the LM loop, the covariance, the tracker's update) stays as it is. Applying it is a
sum per revolution and one multiply-add per row (the compiled LM loop does exactly
that; `RowNoise` sums through the (N, G) membership matrix, which also serves S poses
at once).

Per-row quantities (a crossing's own gate, a robust weight) keep the
marginal sigma ``hypot(plain, shared)``, which is ``PlaneSet.sigma_theta_rad``:
marginally a crossing is as noisy as before, only no longer independent of
its revolution's others.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import NDArray

_Float = NDArray[np.float64]
_Int = NDArray[np.int64]

#: The plain part of an inflated sigma is kept above this share of it (all shared noise
#: would divide by zero).
_MIN_PLAIN = 1e-3


@dataclass(frozen=True)
class RevolutionJitter:
    """Which crossings share a revolution's error, and how much of their noise it is.

    ``revolution[k]``: dense label (0 .. G-1) of crossing k's revolution; ``shared_rad``
    and ``plain_rad``: the shared and the own 1-sigma of its scan angle.
    """

    revolution: _Int
    shared_rad: _Float
    plain_rad: _Float

    def select(self, mask: NDArray[np.bool_] | _Int) -> RevolutionJitter:
        """The rows selected by a boolean mask or an index array (labels kept dense)."""
        _, dense = np.unique(self.revolution[mask], return_inverse=True)
        return RevolutionJitter(
            dense.astype(np.int64).reshape(-1), self.shared_rad[mask], self.plain_rad[mask]
        )

    @cached_property
    def membership(self) -> _Float:
        """(N, G) one-hot: 1 where row k belongs to revolution g."""
        n_rev = int(self.revolution.max()) + 1 if self.revolution.size else 0
        out: _Float = (self.revolution[:, None] == np.arange(n_rev)).astype(np.float64)
        return out

    @cached_property
    def rank_one(self) -> tuple[_Float, _Float]:
        """``rho`` and ``beta rho`` per row (beta of the row's revolution): pose-independent."""
        rho = self.shared_rad / self.plain_rad
        beta = _beta(np.bincount(self.revolution, weights=rho * rho).astype(np.float64))
        return rho, beta[self.revolution] * rho

    def at(self, lever: _Float) -> RowNoise:
        """The rows' noise at levers ``lever`` (..., N), with the a-priori sigmas.

        The rows are scaled by the *signed* ``1 / (plain lever)``: with
        ``L = diag(plain lever)`` a revolution's covariance is ``L (I + rho rho^T) L``
        (the levers' signs, ``v = sign(lever) rho``, move into L), so the rank-one
        part is the same at every pose and only the scaling is recomputed. A
        whitened row's sign is then the opposite of ``r / sigma``'s on the fan side;
        nothing reads it (chi-square, steps and leverages are sign-blind).
        """
        rho, beta_rho = self.rank_one
        return RowNoise(1.0 / (self.plain_rad * lever), rho, beta_rho, self)

    def inflated(self, sigma_mm: _Float, lever: _Float) -> RowNoise:
        """The rows' noise at ``lever`` with marginal sigmas raised to ``sigma_mm`` (a robust
        loss's weights): the shared part stays, the own part takes the rest."""
        u = lever * self.shared_rad
        inv = 1.0 / np.sqrt(np.maximum(sigma_mm * sigma_mm - u * u, (_MIN_PLAIN * sigma_mm) ** 2))
        v = u * inv
        beta = _beta((v * v) @ self.membership)  # (..., G)
        return RowNoise(inv, v, beta[..., self.revolution] * v, self)


def _beta(a: _Float) -> _Float:
    """``(1 - 1 / sqrt(1 + a)) / a`` per block, ``a = |v|^2``, in the form without
    cancellation: ``1 / (s (1 + s))``, ``s = sqrt(1 + a)`` (1/2 at a = 0)."""
    s = np.sqrt(1.0 + a)
    out: _Float = 1.0 / (s * (1.0 + s))
    return out


@dataclass(frozen=True)
class RowNoise:
    """The whitening ``W S`` of N rows at one pose (or S poses): a row scaling ``S``
    (``1 / sigma``, up to sign) and ``W = I - beta v v^T`` per revolution, held as
    ``v`` and ``beta v`` per row (``beta`` of the row's revolution, `jitter`'s labels)."""

    scale: _Float
    v: _Float
    beta_v: _Float
    jitter: RevolutionJitter

    def residuals(self, r: _Float) -> _Float:
        """Whitened residuals ``W S r``, r (..., N)."""
        x = r * self.scale
        per_rev = (self.v * x) @ self.jitter.membership  # (..., G)
        out: _Float = x - self.beta_v * per_rev[..., self.jitter.revolution]
        return out

    def jacobian(self, J: _Float) -> _Float:
        """Whitened Jacobian ``W S J``, J (..., N, K)."""
        x = J * self.scale[..., None]
        per_rev = self.jitter.membership.T @ (self.v[..., None] * x)  # (..., G, K)
        out: _Float = x - self.beta_v[..., None] * per_rev[..., self.jitter.revolution, :]
        return out

    def factors(self) -> tuple[_Float, _Int, _Float, _Float]:
        """The whitening of one pose as the compiled LM loop takes it, per row (N,): the
        scaling, the revolution label, ``v`` and ``beta v``."""
        n = self.scale.shape[-1]
        v, beta_v = self.v.reshape(n), self.beta_v.reshape(n)  # (N,) or (1, N): one pose
        return self.scale.reshape(n), self.jitter.revolution, v, beta_v


@dataclass(frozen=True)
class IndependentNoise:
    """The weighting of rows whose noise is each its own: division by their sigmas."""

    sigma: _Float

    def residuals(self, r: _Float) -> _Float:
        """Residuals in sigma units, r (..., N)."""
        out: _Float = r / self.sigma
        return out

    def jacobian(self, J: _Float) -> _Float:
        """Jacobian rows in sigma units, J (..., N, K)."""
        out: _Float = J / self.sigma[..., None]
        return out

    def factors(self) -> tuple[_Float, _Int, _Float, _Float]:
        """`RowNoise.factors` of one pose: ``1 / sigma``, and no shared part."""
        n = self.sigma.shape[-1]
        return (1.0 / self.sigma.reshape(n), *_unshared(n))


#: How a least-squares problem weighs its rows: whitened where a revolution's noise is
#: shared, else divided by each row's sigma (both turn residuals and Jacobian alike).
RowWeights = RowNoise | IndependentNoise


def row_noise(
    jitter: RevolutionJitter | None, lever: _Float, sigma_mm: _Float, *, raised: bool = False
) -> RowWeights:
    """The weighting of rows at ``lever`` whose marginal sigmas are ``sigma_mm`` (..., N)
    (``raised``: above the a-priori ones, by a robust loss's weights)."""
    if jitter is None:
        return IndependentNoise(sigma_mm)
    return jitter.inflated(sigma_mm, lever) if raised else jitter.at(lever)


def apriori_weighing(
    jitter: RevolutionJitter | None, sigma_theta_rad: _Float
) -> tuple[_Float, bool, _Int, _Float, _Float]:
    """The a-priori weighing of rows at any pose, as the compiled fit computes it from the
    levers: the angular sigma a lever multiplies, whether the scaling is signed
    (`RevolutionJitter.at`: the shared part's signs move into it), the revolution labels,
    ``v`` and ``beta v`` (pose-independent; zero where no noise is shared)."""
    if jitter is None:
        return (sigma_theta_rad, False, *_unshared(sigma_theta_rad.shape[0]))
    return (jitter.plain_rad, True, jitter.revolution, *jitter.rank_one)


def angle_error_covariance(
    G: _Float, sigma_theta_rad: _Float, jitter: RevolutionJitter | None
) -> _Float:
    """``G C G^T``: the covariance of estimates that move by ``G`` (P, N) per radian of the
    N crossings' scan-angle errors.

    ``C`` is ``diag(sigma^2)`` where each crossing's noise is its own; with ``jitter``
    it is ``plain^2`` on the diagonal plus ``shared_k shared_l`` for two crossings of
    one revolution (one relative error ``e`` moves both, by ``theta_k e``), which is
    what an estimator that weighs the crossings as independent (the seed paper's
    methods) must still answer for: its covariance is its own, under the true noise.
    """
    if jitter is None:
        own: _Float = (G * sigma_theta_rad**2) @ G.T
        return own
    per_revolution = (G * jitter.shared_rad) @ jitter.membership  # (P, revolutions)
    both: _Float = (G * jitter.plain_rad**2) @ G.T + per_revolution @ per_revolution.T
    return both


def _unshared(n: int) -> tuple[_Int, _Float, _Float]:
    """Revolution labels, ``v`` and ``beta v`` of n rows that share no noise: one label,
    v = 0 (the whitening is the identity)."""
    zero = np.zeros(n)
    return np.zeros(n, dtype=np.int64), zero, zero
