"""Pure Kalman filter core: ``predict(x, P, F, Q) -> (x, P)`` and
``update(x, P, z, H, R, ...) -> (x, P, UpdateStatus)``.

No state is held here; :class:`fusion.error_model.ErrorModelFilter` wraps these functions.
The covariance update uses the Joseph form

    P+ = (I - K H) P (I - K H)^T + K R K^T,

which keeps P symmetric positive semi-definite for any gain, not only the optimal one
(the plain ``(I - K H) P`` loses symmetry to rounding within a few thousand steps at
100 Hz). Every update returns an :class:`UpdateStatus` record, which posd logs to
``/fusion/status/<source>``: the observation, the innovation ``nu = z - H x``, its
variance ``S = H P H^T + R``, the normalised innovation squared ``NIS = nu^T S^-1 nu`` and
the test ratio ``NIS / chi2_quantile(gate, dof)``; a ratio above 1 fails the gate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.stats import chi2

from fusion.errors import InvalidInputError, NumericalError

Array = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class UpdateStatus:
    """What one measurement update saw and did (one record per update, logged).

    source: the aid's name, e.g. ``"odometry_gyro_heading"`` (Eq. 11).
    observation: the measurement vector z (units of the source).
    innovation: nu = z - H x (before the update).
    innovation_variance: the diagonal of S = H P H^T + R.
    nis: normalised innovation squared nu^T S^-1 nu (chi-square with len(z) dof).
    test_ratio: nis / chi2.ppf(gate_probability, dof); > 1 fails the gate.
    rejected: the innovation failed the gate at nominal weighting.
    fused: the measurement was applied to the state (possibly de-weighted).
    deweighted: the measurement (or the sensor it checks) was applied with inflated noise.
    """

    source: str
    t_ns: int
    observation: tuple[float, ...]
    innovation: tuple[float, ...]
    innovation_variance: tuple[float, ...]
    nis: float
    test_ratio: float
    rejected: bool
    fused: bool
    deweighted: bool = False

    def to_dict(self) -> dict[str, Any]:
        return {
            "source": self.source,
            "t_ns": self.t_ns,
            "observation": list(self.observation),
            "innovation": list(self.innovation),
            "innovation_variance": list(self.innovation_variance),
            "nis": self.nis,
            "test_ratio": self.test_ratio,
            "rejected": self.rejected,
            "fused": self.fused,
            "deweighted": self.deweighted,
        }


@lru_cache(maxsize=64)
def chi2_quantile(probability: float, dof: int) -> float:
    """The ``probability`` quantile of a chi-square distribution with ``dof`` degrees."""
    return float(chi2.ppf(probability, dof))


def predict(x: Array, P: Array, F: Array, Q: Array) -> tuple[Array, Array]:
    """Time update of a linear(ised) model: x+ = F x, P+ = F P F^T + Q.

    In posd's error-state filter x is reset to zero after every feedback, so F x is
    usually zero; it is still computed so that the core is a general Kalman filter.
    """
    x_new: Array = F.dot(x)
    return x_new, predict_covariance(P, F, Q)


def predict_covariance(P: Array, F: Array, Q: Array) -> Array:
    """The covariance half of :func:`predict`: F P F^T + Q (for an error-state filter,
    whose state is zero between updates, the state half is zero work)."""
    P_new: Array = F.dot(P).dot(F.T)
    P_new += Q  # symmetric to rounding; every update re-symmetrises exactly
    return P_new


def normalised_innovation_squared(nu: Array, S: Array) -> float:
    """nu^T S^-1 nu, via a Cholesky solve (raises NumericalError if S is not PD)."""
    try:
        L = np.linalg.cholesky(S)
    except np.linalg.LinAlgError as exc:
        raise NumericalError(f"innovation covariance is not positive definite: {S!r}") from exc
    w = np.linalg.solve(L, nu)
    return float(w @ w)


def update(
    x: Array,
    P: Array,
    z: Array,
    H: Array,
    R: Array,
    *,
    source: str = "",
    t_ns: int = 0,
    gate_probability: float | None = None,
    apply_when_rejected: bool = False,
    consider: NDArray[np.bool_] | None = None,
) -> tuple[Array, Array, UpdateStatus]:
    """Measurement update in Joseph form, with an optional chi-square gate.

    gate_probability: if given, the update is rejected (state and covariance unchanged)
        when NIS exceeds the chi-square quantile of this probability for len(z) degrees
        of freedom, unless ``apply_when_rejected``.
    consider: mask of "consider" states (Schmidt-Kalman): their rows of the gain are
        zeroed, so they are never updated, while their uncertainty still enters S and the
        other states' covariance. The Joseph form is exact for such a suboptimal gain.
    Returns the new (x, P) and the :class:`UpdateStatus` of this update.

    Cost: on these small arrays every numpy call costs its overhead (~0.5 us), whatever
    its size, so the products use ``ndarray.dot`` (cheaper to call than ``@``, the same
    BLAS routines) and the scalar aid (m = 1) skips the 1 x 1 S and its inverse
    (K = P H^T / s: the same rounding, one product per entry). m > 2 keeps numpy's
    cholesky + inv (~8 us of wrappers on a 4 x 4): LAPACK called directly (scipy's
    dpotrf/dtrtri, ~2 us) changes the last bits, and ``posd replay`` requires the
    estimates of a recorded log to be bit-identical.
    """
    m = z.shape[0]
    if H.shape != (m, x.shape[0]) or R.shape != (m, m):
        raise InvalidInputError(
            f"update({source!r}): H {H.shape} / R {R.shape} do not fit z ({m},) and x {x.shape}"
        )
    observation = tuple(z.tolist())
    if not all(map(math.isfinite, observation)):
        raise InvalidInputError(f"update({source!r}): observation is not finite: {z!r}")
    nu: Array = z - H.dot(x)
    PHt: Array = P.dot(H.T)
    HPHt: Array = H.dot(PHt)
    S_inv: Array | None = None
    if m == 1:  # scalar aid: no factorisation needed (nor a 1 x 1 S)
        s = HPHt.item() + R.item()
        if not s > 0.0:
            raise NumericalError(f"update({source!r}): innovation variance {s!r} is not > 0")
        nu0 = nu.item()
        nis = nu0**2 / s
        innovation: tuple[float, ...] = (nu0,)
        innovation_variance: tuple[float, ...] = (s,)
    elif m == 2:  # closed form; PD iff the leading minors are positive
        S: Array = HPHt + R
        (a, s01), (s10, d) = S.tolist()
        b = 0.5 * (s01 + s10)
        det = a * d - b * b
        if not (a > 0.0 and det > 0.0):
            raise NumericalError(
                f"update({source!r}): innovation covariance is not positive definite: {S!r}"
            )
        S_inv = np.array([[d / det, -b / det], [-b / det, a / det]])
        n0, n1 = innovation = tuple(nu.tolist())
        nis = (d * n0 * n0 - 2.0 * b * n0 * n1 + a * n1 * n1) / det
        innovation_variance = (a, d)
    else:
        S = HPHt + R
        try:
            L_inv = np.linalg.inv(np.linalg.cholesky(S))
        except np.linalg.LinAlgError as exc:
            raise NumericalError(
                f"update({source!r}): innovation covariance is not positive definite: {S!r}"
            ) from exc
        S_inv = L_inv.T.dot(L_inv)
        w = L_inv.dot(nu)
        nis = float(w.dot(w))
        if not math.isfinite(nis):
            raise NumericalError(f"update({source!r}): innovation covariance is not finite: {S!r}")
        innovation = tuple(nu.tolist())
        innovation_variance = tuple(S.diagonal().tolist())
    if gate_probability is None:
        test_ratio = 0.0
        rejected = False
    else:
        test_ratio = nis / chi2_quantile(gate_probability, m)
        rejected = test_ratio > 1.0
    fused = not rejected or apply_when_rejected
    if fused:
        # m == 1: K = P H^T / s, and K H, K R K^T are outer products (one product each)
        K = PHt * (1.0 / s) if S_inv is None else PHt.dot(S_inv)
        if consider is not None:
            np.copyto(K, 0.0, where=consider[:, None])
        x = x + K.dot(nu)
        A = _identity(x.shape[0]) - K.dot(H)
        P = A.dot(P).dot(A.T) + K.dot(R).dot(K.T)
        P = P + P.T
        P *= 0.5
    status = UpdateStatus(
        source,
        t_ns,
        observation,
        innovation,
        innovation_variance,
        nis,
        test_ratio,
        rejected,
        fused,
    )
    return x, P, status


@lru_cache(maxsize=8)
def _identity(n: int) -> Array:
    eye = np.eye(n)
    eye.flags.writeable = False
    return eye


def is_symmetric_positive_definite(P: Array, tol: float = 1e-9) -> bool:
    """True when P is symmetric to ``tol`` (relative) and its Cholesky factor exists."""
    scale = max(1.0, float(np.max(np.abs(P))))
    if not np.allclose(P, P.T, atol=tol * scale, rtol=0.0):
        return False
    try:
        np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        return False
    return bool(np.all(np.isfinite(P)))


def nees(error: Array, P: Array) -> float:
    """Normalised estimation error squared e^T P^-1 e of a true estimation error."""
    return normalised_innovation_squared(error, P)


def chi2_band(dof: int, runs: int, probability: float = 0.95) -> tuple[float, float]:
    """Two-sided ``probability`` band of the average NEES of ``runs`` independent runs
    for a ``dof``-dimensional error: chi2(dof*runs) quantiles divided by runs."""
    lo = float(chi2.ppf(0.5 * (1.0 - probability), dof * runs)) / runs
    hi = float(chi2.ppf(0.5 * (1.0 + probability), dof * runs)) / runs
    return lo, hi
