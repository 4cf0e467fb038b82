"""The full-order optimality certificate: the gradient of J over the whole control sequence, from rollouts.

Why: a reduced model only predicts what its subspace sees, so no reduced
quantity (relative decrease, trust ratio, predicted decrease) can say that an
answer is optimal.  The controls are few (T n_u, 40-160 on the built-ins) even
when the state is huge, so the full-order gradient g = dJ/dU is cheap to
measure from the black box: a central difference on u_t needs only the steps
t..T-1 from the nominal state x_t.  Row (t, j, +/-) starts at xbar_t, applies
ubar_t +/- h e_j and then ubar_{t+1..T-1}; the costs before t do not change,
the effort term at t is exact (d/du r|u|^2 = 2 r u), so

    g[t, j] = 2 r ubar[t, j] + (S+ - S-) / (2 h),   S = sum_{s > t} w_s |x_s - x_g|^2,

n_u T (T + 1) one-step simulations in all.  The certificate uses the
one-sided difference (S+ - S0) / h instead, S0 from the nominal itself, for
half of that (n_u T (T + 1) / 2): its O(h) truncation, h / 2 times a
curvature, was at most 5e-4 of the gradient's norm at the certified ends of
the default problems and KS (measured against the central stencil), so the
predicted gap moves by ~1e-3 of itself.
L-BFGS-B (:mod:`roilqr_dist.lbfgs`) uses the central stencil, for its tight
gtol.  Rows are independent and the simulators are batch-invariant, so the
gradient has the same bits however its rows are split among workers.

The measure is scale-free: the relative decrease a Gauss-Newton model of J in
control space predicts for the full gradient,

    gap = 1/2 g_F^T H_FF^{-1} g_F / J,   H = 2 r I + 2 sum_s w_s G_s^T G_s,

where G_s maps a control change to the reduced state change at step s under
the identified model, and F are the free controls (under actuator limits the
projected gradient: a component pushing out of the box at an active limit is
zero).  The reduced responses are projections of the full ones, so H
underestimates the Gauss-Newton curvature in directions the basis misses:
a model that misses a descent direction makes ``gap`` larger, not smaller.
The same quadratic gives the step the loop takes when the check fails,
dU = -H_FF^{-1} g_F (see :mod:`roilqr_dist.solver`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from .blas import single_threaded
from .cost import state_weights
from .limits import Limits
from .problems.base import Problem
from .rollouts import _checked, _step, pairs_per_call

FD_STEP = 1e-6  # difference step on a control (the controls of the built-ins are O(1))

Row = tuple[int, int]  # (t, j): the difference on control j at step t


@dataclass(frozen=True)
class Stencil:
    """How dJ/du is differenced: central (+/- h) or one-sided (+h against the nominal)."""

    step: float = FD_STEP
    central: bool = False

    @property
    def signs(self) -> tuple[float, ...]:
        return (1.0, -1.0) if self.central else (1.0,)


CHECK = Stencil(FD_STEP, central=False)  # the certificate's
CENTRAL = Stencil(FD_STEP, central=True)  # L-BFGS-B's


@dataclass(frozen=True)
class Gradient:
    """dJ/dU [T, n_u] and the one-step simulations it took."""

    gradient: np.ndarray
    simulations: int


@dataclass(frozen=True)
class Certificate:
    """One optimality check at the end of an iteration (kept in the checkpoint)."""

    iteration: int  # the iteration whose final controls were checked
    cost: float  # J there
    measure: float  # predicted relative gap 1/2 g_F^T H_FF^-1 g_F / J (inf: no curvature model)
    gtol: float
    gradient_norm: float  # |g_F|, the projected gradient's norm
    simulations: int  # one-step simulations of the gradient
    gradient: np.ndarray  # g_F [T, n_u]
    controls: np.ndarray | None = None  # the controls checked [T, n_u] (the next check's secant starts here)
    curvature_scale: float = 1.0  # rho: the least measured / model curvature along the run's secants (<= 1)

    @property
    def certified(self) -> bool:
        return bool(self.measure <= self.gtol)

    def describe(self) -> str:
        op = "<=" if self.certified else ">"
        scaled = f", curvature x {self.curvature_scale:.2g}" if self.curvature_scale < 1.0 else ""
        return f"predicted gap {self.measure:.2e} {op} gtol {self.gtol:.0e}, |g| = {self.gradient_norm:.3g}{scaled}"


def gradient_rows(horizon: int, n_u: int) -> list[Row]:
    """Every (t, j), ordered by t (a row at t costs 2 (T - t) one-step simulations)."""
    return [(t, j) for t in range(horizon) for j in range(n_u)]


def row_simulations(rows: Sequence[Row], horizon: int, stencil: Stencil = CHECK) -> int:
    return int(sum(len(stencil.signs) * (horizon - t) for t, _ in rows))


def balanced_chunks(rows: Sequence[Row], horizon: int, parts: int) -> list[list[Row]]:
    """``rows`` (ordered by t) as at most ``parts`` contiguous runs of nearly equal simulations (work units)."""
    rows = list(rows)
    parts = max(1, min(parts, len(rows)))
    cumulative = np.cumsum([horizon - t for t, _ in rows])
    targets = cumulative[-1] * np.arange(1, parts) / parts
    cuts = sorted(set(int(i) + 1 for i in np.searchsorted(cumulative, targets)))
    bounds = [0] + [c for c in cuts if 0 < c < len(rows)] + [len(rows)]
    return [rows[a:b] for a, b in zip(bounds[:-1], bounds[1:], strict=True) if b > a]


def tail_sums(
    problem: Problem, states: np.ndarray, controls: np.ndarray, rows: Sequence[Row], stencil: Stencil = CHECK
) -> np.ndarray:
    """S+ (and S-) [len(rows), len(stencil.signs)] of the difference rows (module docstring), as batched rollouts.

    A row at t joins at step t from xbar_t; the rows go in batches of at most
    the perturbation rollouts' rows a simulator call (:func:`pairs_per_call`), so
    that at 512² a batch stays in cache and no step copies the whole set.  Each
    row's numbers are the same in any batch, on any worker.
    """
    signs = np.asarray(stencil.signs)
    horizon, n_u = controls.shape
    weights = state_weights(problem.cost, horizon)
    rows = list(rows)
    starts = np.array([t for t, _ in rows], dtype=int)
    out = np.zeros((len(rows), signs.size))
    cap = 2 * pairs_per_call(problem.n_x)
    batches: list[list[np.ndarray]] = []  # [states, row index of each batch row, its sign]
    what = "the certificate's gradient rollouts"
    from .rowwise import squared_distances  # compiled (numba), imported where rollouts run

    for s in range(int(starts.min(initial=horizon)), horizon):
        joined = np.flatnonzero(starts == s)
        new, new_signs = np.repeat(joined, signs.size), np.tile(signs, joined.size)  # two per row: + then -
        for first in range(0, new.size, cap):
            index, sign = new[first : first + cap], new_signs[first : first + cap]
            x = np.repeat(states[s][None, :], index.size, axis=0)
            if batches and batches[-1][1].size + index.size <= cap:
                last = batches[-1]
                batches[-1] = [
                    np.vstack([last[0], x]),
                    np.concatenate([last[1], index]),
                    np.concatenate([last[2], sign]),
                ]
            else:
                batches.append([x, index, sign])
        for batch in batches:
            x, active, sign = batch
            u = np.repeat(controls[s][None, :], active.size, axis=0)
            joining = starts[active] == s
            cols = np.array([rows[i][1] for i in active[joining]], dtype=int)
            u[np.flatnonzero(joining), cols] += sign[joining] * stencil.step
            step = f"{what} at t = {s}"
            batch[0] = x = _checked(problem, _step(problem, x, u, step), step, active.size, finite=False)
            distances = squared_distances(x, problem.goal)  # a lone row sums as in any batch
            if not np.isfinite(distances).all():  # a NaN or inf entry makes its sum one; else an overflow
                _checked(problem, x, step, active.size)
            sq = weights[s + 1] * distances
            np.add.at(out, (active, (sign < 0).astype(int)), sq)
    return out


def nominal_tails(problem: Problem, states: np.ndarray) -> np.ndarray:
    """S0 [T] of the nominal: sum_{s > t} w_s |xbar_s - x_g|^2, the base of the one-sided difference."""
    err = states - problem.goal
    sq = state_weights(problem.cost, states.shape[0] - 1) * np.einsum("ij,ij->i", err, err)
    return np.array([float(np.sum(sq[t + 1 :])) for t in range(states.shape[0] - 1)])


def assemble(
    problem: Problem, states: np.ndarray, controls: np.ndarray, rows: Sequence[Row], sums: np.ndarray, stencil: Stencil
) -> np.ndarray:
    """g [T, n_u] from the rows' S+ (and S-) (module docstring)."""
    g = 2.0 * problem.cost.r * np.asarray(controls, dtype=float)
    base = None if stencil.central else nominal_tails(problem, states)
    for (t, j), row in zip(rows, sums, strict=True):
        g[t, j] += (row[0] - row[1]) / (2.0 * stencil.step) if stencil.central else (row[0] - base[t]) / stencil.step
    return g


def gradient(problem: Problem, states: np.ndarray, controls: np.ndarray, stencil: Stencil = CHECK) -> Gradient:
    """dJ/dU at (states, controls) in this process, every row in one batched rollout."""
    rows = gradient_rows(*controls.shape)
    sums = tail_sums(problem, states, controls, rows, stencil)
    grad = assemble(problem, states, controls, rows, sums, stencil)
    return Gradient(grad, row_simulations(rows, controls.shape[0], stencil))


def gradient_by_forward(
    problem: Problem,
    forward: Callable[[np.ndarray], np.ndarray],
    states: np.ndarray,
    controls: np.ndarray,
    stencil: Stencil = CHECK,
) -> Gradient:
    """dJ/dU through whole forward passes only (T n_u of them, twice that central): what any backend can do."""
    horizon, n_u = controls.shape
    weights = state_weights(problem.cost, horizon)
    rows = gradient_rows(horizon, n_u)
    sums = np.zeros((len(rows), len(stencil.signs)))
    for i, (t, j) in enumerate(rows):
        for k, sign in enumerate(stencil.signs):
            bumped = np.array(controls, dtype=float)
            bumped[t, j] += sign * stencil.step
            err = forward(bumped)[t + 1 :] - problem.goal
            sums[i, k] = float(np.sum(weights[t + 1 :] * np.einsum("ij,ij->i", err, err)))
    grad = assemble(problem, states, controls, rows, sums, stencil)
    return Gradient(grad, len(stencil.signs) * horizon * len(rows))


def projected(g: np.ndarray, controls: np.ndarray, limits: Limits | None) -> tuple[np.ndarray, np.ndarray]:
    """(g_F, free mask): a component pushing out of the box at an active limit is not free (and zero)."""
    free = np.ones(g.shape, dtype=bool)
    if limits is not None and limits.bounded:
        lower = np.broadcast_to(limits.lower_array, g.shape)
        upper = np.broadcast_to(limits.upper_array, g.shape)
        free &= ~((controls <= lower) & (g > 0)) & ~((controls >= upper) & (g < 0))
    return np.where(free, g, 0.0), free


@single_threaded
def model_hessian(a: np.ndarray, b: np.ndarray, weights: np.ndarray, r: float) -> np.ndarray:
    """H [T n_u, T n_u] = 2 r I + 2 sum_s w_s G_s^T G_s of the reduced LTV model d_alpha' = A d_alpha + B d_u."""
    horizon, p, n_u = b.shape
    sens = np.zeros((p, horizon * n_u))  # d alpha_s / d U, propagated forward
    h = 2.0 * r * np.eye(horizon * n_u)
    for t in range(horizon):
        sens = a[t] @ sens
        sens[:, t * n_u : (t + 1) * n_u] += b[t]
        h += 2.0 * weights[t + 1] * (sens.T @ sens)
    return h


@single_threaded
def newton_step(g_free: np.ndarray, free: np.ndarray, hessian: np.ndarray) -> tuple[np.ndarray, float]:
    """(dU = -H_FF^{-1} g_F [T, n_u], 1/2 g_F^T H_FF^{-1} g_F): the model's step and the decrease it predicts."""
    from scipy.linalg import LinAlgError, cho_factor, cho_solve  # here: scipy.linalg costs 0.5 s to import

    idx = np.flatnonzero(free.ravel())
    step = np.zeros(g_free.size)
    if idx.size:
        rhs = g_free.ravel()[idx]
        try:
            sol = cho_solve(cho_factor(hessian[np.ix_(idx, idx)]), rhs)
        except LinAlgError:  # r = 0 and a rank-deficient model: no curvature to trust
            return np.zeros_like(g_free), float("inf")
        step[idx] = -sol
        return step.reshape(g_free.shape), 0.5 * float(rhs @ sol)
    return step.reshape(g_free.shape), 0.0


SCALE_FLOOR = 1e-3  # rho below this (or a negative secant curvature) counts as 1e-3: the gap x 1000, still finite
SECANT_SIGNAL = 1e-2  # |y| below this share of |g| is finite-difference noise (~5e-4 |g|), not curvature


def secant_scale(previous: Certificate | None, controls: np.ndarray, g_free: np.ndarray, hessian: np.ndarray) -> float:
    """rho = min(1, s^T y / s^T H s, the previous check's rho) (Oren-Luenberger self-scaling).

    s = U - U_prev, y = g - g_prev: the curvature the full-order gradients
    measured along the way the loop went, against the Gauss-Newton model's.
    The model leaves out the second-order term of the dynamics, which in a
    nonconvex valley is negative: there it overstates the curvature, and a
    predicted gap 1/2 g^T H^-1 g is too small by as much (measured on KS with
    8 box actuators: rho = 0.036-0.13 where the model's gap was 8-50x too small).
    rho only ever enlarges the gap; it keeps the previous check's where this
    secant is not informative, and is 1 at a run's first check.
    """
    if previous is None or previous.controls is None or previous.gradient.shape != g_free.shape:
        return 1.0
    s = (np.asarray(controls, dtype=float) - previous.controls).ravel()
    y = (g_free - previous.gradient).ravel()
    if not np.any(s) or np.linalg.norm(y) < SECANT_SIGNAL * max(np.linalg.norm(g_free), previous.gradient_norm):
        return previous.curvature_scale
    model = float(s @ hessian @ s)
    if model <= 0.0:
        return previous.curvature_scale
    # The least scale seen along the run: one secant measures one direction, and the valley's flattest one is
    # not the last step's (the 30-step KS certified 2.3e-3 above its basin on the last secant's rho alone).
    return float(min(np.clip((s @ y) / model, SCALE_FLOOR, 1.0), previous.curvature_scale))


def check(
    iteration: int,
    cost: float,
    grad: Gradient,
    controls: np.ndarray,
    limits: Limits | None,
    hessian: np.ndarray,
    gtol: float,
    previous: Certificate | None = None,
) -> tuple[Certificate, np.ndarray]:
    """The certificate at (controls, cost) and the model's full-order step dU [T, n_u].

    The model is H rho (:func:`secant_scale` against the ``previous`` check):
    its gap 1/2 g^T H^-1 g / rho and its step -H^-1 g / rho.
    """
    g_free, free = projected(grad.gradient, controls, limits)
    rho = secant_scale(previous, controls, g_free, hessian)
    step, decrease = newton_step(g_free, free, hessian)
    step, decrease = step / rho, decrease / rho
    measure = decrease / cost if cost > 0 else (0.0 if decrease == 0 else float("inf"))
    cert = Certificate(
        iteration=iteration,
        cost=float(cost),
        measure=float(measure),
        gtol=float(gtol),
        gradient_norm=float(np.linalg.norm(g_free)),
        simulations=grad.simulations,
        gradient=g_free,
        controls=np.array(controls, dtype=float),
        curvature_scale=rho,
    )
    return cert, step
