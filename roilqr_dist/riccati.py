"""The reduced Riccati backward pass with Levenberg-Marquardt regularisation.

For the cost J = sum q w |x - g|^2 + r |u|^2 (+ terminal) and the identified
reduced model d_alpha' = A d_alpha + B d_u, the Q-function expansion at step t
(gradients of J, Hessians of J; Taylor's 1/2 is in the expected decrease) is

    Q_a  = l_a + A^T v'        Q_u  = l_u + B^T v'
    Q_aa = l_aa + A^T V' A     Q_uu = l_uu + B^T V' B     Q_ua = B^T V' A

and the gains k = -(Q_uu + mu I)^{-1} Q_u, K = -(Q_uu + mu I)^{-1} Q_ua give the
control update du = eps k + K d_alpha.  With mu = 0 this is the paper's
Eqs. (v_t, V_t, k_t, K_t) up to the sign convention of k and K.

With actuator limits (Tassa, Mansard & Todorov 2014) k is instead the
minimiser of 1/2 k^T (Q_uu + mu I) k + k^T Q_u over the box
[u_min - ubar_t, u_max - ubar_t] (:func:`roilqr_dist.boxqp.box_qp`, warm
started from the previous iteration's k), and K has rows only for the free
controls, K_f = -(H_ff)^{-1} Q_ua[f] with the factor of H_ff the box QP
returns, zero rows for the clamped ones: a control held at its limit does not
respond to a state deviation.  The value function is updated by the same
expressions with these k and K (their Eq. for V_x, V_xx).  Without finite
limits the unconstrained code path runs, bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .blas import single_threaded
from .boxqp import box_qp, chol_solve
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


@single_threaded
def backward_pass(
    a: np.ndarray,
    b: np.ndarray,
    l_a: np.ndarray,
    l_aa: np.ndarray,
    l_u: np.ndarray,
    l_uu: np.ndarray,
    mu: float,
    lower: np.ndarray | None = None,
    upper: np.ndarray | None = None,
    warm_start: np.ndarray | None = None,
) -> BackwardResult:
    """Sweep t = T-1 .. 0.

    a [T, p, p], b [T, p, m]; l_a [T+1, p] is the state
    gradient of the cost in reduced coordinates, and l_aa [T+1] the scalar c_t of
    its Hessian c_t I (exact for an orthonormal basis: Phi^T (c_t I) Phi = c_t I,
    and it keeps full-order ILQR from storing T dense n_x x n_x Hessians);
    l_u [T, m] and l_uu [m, m] are the control gradient and Hessian.
    ``lower``, ``upper`` [T, m] (or broadcastable) bound the control update
    du_t: u_min - ubar_t, u_max - ubar_t, +-inf where unbounded.  ``warm_start``
    [T, m] (the last feed-forward k) starts the box QPs.  Without a finite
    bound none of the three is used.
    """
    horizon, p, m = b.shape
    box = _finite_box((horizon, m), lower, upper)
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
        if box is None:
            k, gain = _newton_gains(q_uu + mu * eye, q_u, q_ua, mu, t)
        else:
            start = None if warm_start is None else warm_start[t]
            k, gain = _box_gains(q_uu + mu * eye, q_u, q_ua, box[0][t], box[1][t], start, mu, t)
        v = q_a + gain.T @ q_uu @ k + gain.T @ q_u + q_ua.T @ k
        vv = q_aa + gain.T @ q_uu @ gain + gain.T @ q_ua + q_ua.T @ gain
        vv = 0.5 * (vv + vv.T)
        k_all[t], gain_all[t] = k, gain
        lin += float(k @ q_u)
        quad += 0.5 * float(k @ q_uu @ k)
    return BackwardResult(Gains(k_all, gain_all), lin, quad)


def _finite_box(shape, lower, upper) -> tuple[np.ndarray, np.ndarray] | None:
    """The bounds on du broadcast to [T, m], or None when every bound is infinite (the unconstrained pass)."""
    if lower is None and upper is None:
        return None
    lo = np.broadcast_to(-np.inf if lower is None else np.asarray(lower, dtype=float), shape)
    hi = np.broadcast_to(np.inf if upper is None else np.asarray(upper, dtype=float), shape)
    if not (np.isfinite(lo).any() or np.isfinite(hi).any()):
        return None
    return lo, hi


def _newton_gains(h: np.ndarray, q_u: np.ndarray, q_ua: np.ndarray, mu: float, t: int) -> tuple[np.ndarray, np.ndarray]:
    """k = -H^{-1} Q_u, K = -H^{-1} Q_ua with H = Q_uu + mu I."""
    try:
        chol = np.linalg.cholesky(h)
    except np.linalg.LinAlgError as exc:
        raise NotPositiveDefinite(f"Q_uu + {mu:g} I is not positive definite at t = {t}") from exc
    return -chol_solve(chol, q_u), -chol_solve(chol, q_ua)


def _box_gains(h, q_u, q_ua, lower, upper, start, mu: float, t: int) -> tuple[np.ndarray, np.ndarray]:
    """k from the box QP; K on the free controls from its factor of H_ff, zero rows for the clamped ones."""
    qp = box_qp(h, q_u, lower, upper, start)
    if not qp.ok:
        raise NotPositiveDefinite(f"Q_uu + {mu:g} I is not positive definite on the free controls at t = {t}")
    gain = np.zeros_like(q_ua)
    if qp.chol is not None:
        gain[qp.free] = -chol_solve(qp.chol, q_ua[qp.free])
    return qp.x, gain
