"""The reduced Riccati backward pass with Levenberg-Marquardt regularisation.

For the cost J = sum q w |x - g|^2 + r |u|^2 (+ terminal) and the identified
reduced model d_alpha' = A d_alpha + B d_u, the Q-function expansion at step t
(gradients of J, Hessians of J; Taylor's 1/2 is in the expected decrease) is

    Q_a  = l_a + A^T v'        Q_u  = l_u + B^T v'
    Q_aa = l_aa + A^T V' A     Q_uu = l_uu + B^T V' B     Q_ua = B^T V' A

and the gains k = -(Q_uu + mu I)^{-1} Q_u, K = -(Q_uu + mu I)^{-1} Q_ua give the
control update du = eps k + K d_alpha.  With mu = 0 this is the paper's
Eqs. (v_t, V_t, k_t, K_t) up to the sign convention of k and K.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .rollouts import Gains


class NotPositiveDefinite(Exception):
    """Q_uu + mu I is not positive definite at some t: raise mu and sweep again."""


@dataclass(frozen=True)
class BackwardResult:
    gains: Gains
    expected_linear: float  # sum_t k^T Q_u  (< 0 for a descent direction)
    expected_quadratic: float  # sum_t 1/2 k^T Q_uu k

    def expected_decrease(self, step: float | np.ndarray) -> np.ndarray:
        """Predicted J(eps) - J(0) of the quadratic model."""
        return step * self.expected_linear + step * step * self.expected_quadratic


def backward_pass(
    a: np.ndarray,
    b: np.ndarray,
    l_a: np.ndarray,
    l_aa: np.ndarray,
    l_u: np.ndarray,
    l_uu: np.ndarray,
    mu: float,
) -> BackwardResult:
    """Sweep t = T-1 .. 0.

    a [T, p, p], b [T, p, m]; l_a [T+1, p] is the state
    gradient of the cost in reduced coordinates, and l_aa [T+1] the scalar c_t of
    its Hessian c_t I (exact for an orthonormal basis: Phi^T (c_t I) Phi = c_t I,
    and it keeps full-order ILQR from storing T dense n_x x n_x Hessians);
    l_u [T, m] and l_uu [m, m] are the control gradient and Hessian.
    """
    horizon, p, m = b.shape
    v, vv = l_a[horizon].copy(), l_aa[horizon] * np.eye(p)
    k_all = np.empty((horizon, m))
    gain_all = np.empty((horizon, m, p))
    lin = quad = 0.0
    eye = np.eye(m)
    for t in range(horizon - 1, -1, -1):
        at, bt = a[t], b[t]
        vb = vv @ bt
        q_a = l_a[t] + at.T @ v
        q_u = l_u[t] + bt.T @ v
        q_aa = at.T @ vv @ at
        q_aa[np.diag_indices(p)] += l_aa[t]
        q_uu = l_uu + bt.T @ vb
        q_ua = vb.T @ at
        q_uu = 0.5 * (q_uu + q_uu.T)
        try:
            chol = np.linalg.cholesky(q_uu + mu * eye)
        except np.linalg.LinAlgError as exc:
            raise NotPositiveDefinite(f"Q_uu + {mu:g} I is not positive definite at t = {t}") from exc
        solve = lambda rhs: np.linalg.solve(chol.T, np.linalg.solve(chol, rhs))  # noqa: E731
        k = -solve(q_u)
        gain = -solve(q_ua)
        v = q_a + gain.T @ q_uu @ k + gain.T @ q_u + q_ua.T @ k
        vv = q_aa + gain.T @ q_uu @ gain + gain.T @ q_ua + q_ua.T @ gain
        vv = 0.5 * (vv + vv.T)
        k_all[t], gain_all[t] = k, gain
        lin += float(k @ q_u)
        quad += 0.5 * float(k @ q_uu @ k)
    return BackwardResult(Gains(k_all, gain_all), lin, quad)
