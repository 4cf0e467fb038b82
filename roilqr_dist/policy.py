"""The feedback law a run leaves behind, and its evaluation under process noise.

``policy.npz`` (written by ``driver.artifacts``) holds the last accepted
backward pass's gains around the final nominal trajectory::

    u_t = u_bar_t + K_t Phi^T (x_t - x_bar_t)

the solver's sign convention (``rollouts.closed_loop_candidates`` with the
feed-forward step eps = 0: the nominal already includes it).  With
``identity = True`` the basis is the identity (full-order ILQR) and no Phi is
stored.  This module is pure numpy: the Ray fan-out of episodes lives in
``driver/evaluate.py`` and calls :func:`evaluate_chunk` on each worker.

Noise: episode ``e`` adds ``noise * w_t`` to the state after every step, with
``w = stream(seed, NOISE_STREAM, e).standard_normal((T, n_x))``.  The draws of
an episode depend only on (seed, e), every operation is row-wise, so the
costs of an episode are the same in any batch and on any number of workers;
closed and open loop see the same draws.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from .cost import trajectory_cost
from .errors import ConfigError, SimulationError
from .rollouts import NOISE_STREAM, _step, stream

POLICY_FORMAT = "roilqr-policy/1"


@dataclass(frozen=True)
class Rollouts:
    """Trajectories of a batch of episodes."""

    episodes: np.ndarray  # [E] episode indices (the noise keys)
    states: np.ndarray  # [E, T+1, n_x]
    controls: np.ndarray  # [E, T, n_u]
    costs: np.ndarray  # [E]; +inf where the simulation blew up


@dataclass(frozen=True)
class FeedbackPolicy:
    """u_t(x) = u_bar_t + K_t Phi^T (x - x_bar_t), from a run's final nominal and gains."""

    K: np.ndarray  # [T, n_u, p]
    k: np.ndarray  # [T, n_u] feed-forward of the last backward pass (kept for reference; not applied)
    u_bar: np.ndarray  # [T, n_u]
    x_bar: np.ndarray  # [T+1, n_x]
    Phi: np.ndarray | None  # [n_x, p], None for the identity basis
    problem: str = ""
    goal: np.ndarray | None = None  # [n_x], when the file has it

    def __post_init__(self) -> None:
        horizon, n_u = self.u_bar.shape
        n_x = self.x_bar.shape[1]
        p = n_x if self.Phi is None else self.Phi.shape[1]
        if self.x_bar.shape != (horizon + 1, n_x):
            raise ConfigError(f"policy: x_bar has shape {self.x_bar.shape}, expected (T+1, n_x) = {(horizon + 1, n_x)}")
        if self.Phi is not None and self.Phi.shape[0] != n_x:
            raise ConfigError(f"policy: Phi has shape {self.Phi.shape}, expected (n_x, p) with n_x = {n_x}")
        if self.K.shape != (horizon, n_u, p):
            raise ConfigError(f"policy: K has shape {self.K.shape}, expected (T, n_u, p) = {(horizon, n_u, p)}")
        if self.k.shape != (horizon, n_u):
            raise ConfigError(f"policy: k has shape {self.k.shape}, expected (T, n_u) = {(horizon, n_u)}")

    @property
    def horizon(self) -> int:
        return self.u_bar.shape[0]

    @property
    def n_x(self) -> int:
        return self.x_bar.shape[1]

    @property
    def n_u(self) -> int:
        return self.u_bar.shape[1]

    @property
    def identity(self) -> bool:
        return self.Phi is None

    @property
    def p(self) -> int:
        return self.n_x if self.Phi is None else self.Phi.shape[1]

    # ---- files ---------------------------------------------------------------

    @classmethod
    def load(cls, path: str | Path) -> "FeedbackPolicy":
        """Read ``policy.npz`` (no pickles: ``allow_pickle=False``)."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as data:
                return cls.from_arrays({key: data[key] for key in data.files})
        except FileNotFoundError:
            raise ConfigError(f"no policy file {str(path)!r}") from None
        except (OSError, ValueError) as exc:
            raise ConfigError(f"cannot read policy {str(path)!r} ({exc})") from None

    @classmethod
    def from_arrays(cls, data: Mapping[str, Any]) -> "FeedbackPolicy":
        """From the arrays of policy.npz (or :meth:`to_arrays`)."""
        fmt = str(data.get("format", POLICY_FORMAT))
        if fmt != POLICY_FORMAT:
            raise ConfigError(f"policy has format {fmt!r}, expected {POLICY_FORMAT}")
        missing = [key for key in ("K", "k", "u_bar", "x_bar", "identity") if key not in data]
        if missing:
            raise ConfigError(f"policy is missing {', '.join(missing)}")
        identity = bool(np.asarray(data["identity"]))
        if not identity and "Phi" not in data:
            raise ConfigError("policy has identity = False but no Phi")
        goal = data.get("goal")
        return cls(
            K=np.asarray(data["K"], dtype=float),
            k=np.asarray(data["k"], dtype=float),
            u_bar=np.asarray(data["u_bar"], dtype=float),
            x_bar=np.asarray(data["x_bar"], dtype=float),
            Phi=None if identity else np.asarray(data["Phi"], dtype=float),
            problem=str(np.asarray(data.get("problem", ""))),
            goal=None if goal is None else np.asarray(goal, dtype=float),
        )

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Plain arrays (what policy.npz holds): no object dtype, safe for ``allow_pickle=False``."""
        out = {
            "format": np.array(POLICY_FORMAT),
            "problem": np.array(self.problem),
            "identity": np.array(self.identity),
            "K": self.K,
            "k": self.k,
            "u_bar": self.u_bar,
            "x_bar": self.x_bar,
        }
        if self.Phi is not None:
            out["Phi"] = self.Phi
        if self.goal is not None:
            out["goal"] = self.goal
        return out

    # ---- the law -------------------------------------------------------------

    def project(self, dx: np.ndarray) -> np.ndarray:
        """alpha = Phi^T dx for rows dx [B, n_x], computed so that a row's result never depends on B."""
        if self.Phi is None:
            return dx
        alpha = np.empty((dx.shape[0], self.Phi.shape[1]))
        for i in range(dx.shape[0]):
            # Sequential sum over n_x of the elementwise products: a fixed order per entry.
            alpha[i] = (dx[i, :, None] * self.Phi).sum(axis=0)
        return alpha

    def control(self, t: int, x: np.ndarray) -> np.ndarray:
        """u_t for states ``x`` [B, n_x] (or one state [n_x]); returns [B, n_u] (or [n_u])."""
        x = np.asarray(x, dtype=float)
        single = x.ndim == 1
        rows = x[None, :] if single else x
        if rows.shape[1] != self.n_x:
            raise ValueError(f"policy.control: states have {rows.shape[1]} entries, the policy {self.n_x}")
        alpha = self.project(rows - self.x_bar[t])
        gain = self.K[t]
        u = np.empty((rows.shape[0], self.n_u))
        for i in range(rows.shape[0]):
            u[i] = self.u_bar[t] + (gain * alpha[i]).sum(axis=1)
        return u[0] if single else u

    # ---- rollouts ------------------------------------------------------------

    def rollout(
        self,
        problem: Any,
        noise_sigma: float,
        episodes: int | Sequence[int],
        seed: int = 0,
        feedback: bool = True,
    ) -> Rollouts:
        """Episodes against the full-order simulator: closed loop (``feedback``) or the open-loop u_bar.

        ``episodes`` is a count (episodes 0..E-1) or the episode indices.  The
        state gets ``noise_sigma * w_t`` added after each step (see the module
        docstring); with ``noise_sigma = 0`` the closed loop reproduces the
        nominal trajectory exactly.
        """
        self.check_problem(problem)
        indices = np.arange(episodes) if isinstance(episodes, (int, np.integer)) else np.asarray(list(episodes), dtype=np.int64)
        if not (np.isfinite(noise_sigma) and noise_sigma >= 0):
            raise ConfigError(f"noise must be a finite number >= 0, got {noise_sigma!r}")
        e, horizon, n_x = len(indices), self.horizon, self.n_x
        noise = None
        if noise_sigma > 0:
            noise = np.empty((e, horizon, n_x))
            for row, episode in enumerate(indices):
                noise[row] = stream(seed, NOISE_STREAM, int(episode)).standard_normal((horizon, n_x))
            noise *= noise_sigma
        states = np.empty((e, horizon + 1, n_x))
        controls = np.empty((e, horizon, self.n_u))
        x = np.repeat(np.asarray(problem.x0, dtype=float)[None, :], e, axis=0)
        states[:, 0] = x
        alive = np.ones(e, dtype=bool)
        loop = "closed-loop" if feedback else "open-loop"
        with np.errstate(all="ignore"):
            for t in range(horizon):
                u = self.control(t, x) if feedback else np.repeat(self.u_bar[t][None, :], e, axis=0)
                controls[:, t] = u
                x = _step(problem, x, u, f"a {loop} evaluation episode at t = {t}")
                if x.shape != (e, n_x):
                    raise SimulationError(f"{problem.name}: step returned shape {x.shape} during a {loop} evaluation episode at t = {t}, expected {(e, n_x)}")
                if noise is not None:
                    x = x + noise[:, t]
                alive &= np.all(np.isfinite(x), axis=1) & np.all(np.isfinite(u), axis=1)
                x = np.where(alive[:, None], x, problem.x0)  # a blown-up episode stops; keep the others finite
                states[:, t + 1] = x
        costs = trajectory_cost(problem.cost, problem.goal, states, controls)
        costs[~alive] = np.inf
        return Rollouts(indices, states, controls, costs)

    def check_problem(self, problem: Any) -> None:
        dims = (problem.horizon, problem.n_x, problem.n_u)
        if dims != (self.horizon, self.n_x, self.n_u):
            raise ConfigError(
                f"policy{' of ' + self.problem if self.problem else ''} has (T, n_x, n_u) = {(self.horizon, self.n_x, self.n_u)}, "
                f"the problem {problem.name} {dims}"
            )


def evaluate_episodes(
    problem: Any, policy: FeedbackPolicy | Mapping[str, Any], noise: float, seed: int, episode_indices: Sequence[int]
) -> tuple[np.ndarray, np.ndarray]:
    """Costs (closed loop [E], open loop [E]) of the given episodes, both under the same noise draws."""
    if not isinstance(policy, FeedbackPolicy):
        policy = FeedbackPolicy.from_arrays(policy)
    closed = policy.rollout(problem, noise, episode_indices, seed, feedback=True).costs
    opened = policy.rollout(problem, noise, episode_indices, seed, feedback=False).costs
    return closed, opened


def evaluate_chunk(
    run_config: Mapping[str, Any], policy_arrays: Mapping[str, Any], noise: float, seed: int, episode_indices: Sequence[int]
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`evaluate_episodes` on a problem rebuilt from a run-config dict (what a remote worker runs)."""
    from .config import from_dict

    problem = from_dict(run_config).build_problem()
    return evaluate_episodes(problem, policy_arrays, noise, seed, episode_indices)
