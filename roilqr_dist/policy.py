"""The feedback law a run leaves behind, and its evaluation under process noise.

``policy.npz`` holds the last accepted backward pass's gains around the final
nominal trajectory::

    u_t = u_bar_t + K_t Phi^T (x_t - x_bar_t)

the solver's sign convention (the line search's closed loop with the
feed-forward step eps = 0: the nominal already includes it), clamped to the
run's actuator limits: ``u_min``, ``u_max`` [n_u] (-inf / inf where a side is
open; absent for a run without limits, and in files older than them).  With
``identity = True`` the basis is the identity (full-order ILQR) and no Phi is
stored.  ``has_feedback`` is False when the run left no usable gains (K = 0);
files written before it was named so call that flag ``feedback``, and are read
the same.  This module owns the npz encoding (:meth:`FeedbackPolicy.to_bytes`,
:meth:`FeedbackPolicy.from_bytes`); ``driver.formats`` owns where the bytes go.
It is pure numpy: on a Ray pool each rollout worker runs
:func:`evaluate_episodes` on its share of the episodes (``driver/evaluate.py``).

Noise: episode ``e`` adds ``noise * w_t`` to the state after every step, with
``w = stream(seed, NOISE_STREAM, e).standard_normal((T, n_x))``.  The draws of
an episode depend only on (seed, e), every operation is row-wise, so the
costs of an episode are the same in any batch and on any number of workers;
closed and open loop see the same draws.
"""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .closed_loop import closed_loop, feedback_law
from .errors import ConfigError
from .limits import Limits
from .rollouts import NOISE_STREAM, Nominal, stream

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

    feedback: np.ndarray  # [T, n_u, p] K_t
    feedforward: np.ndarray  # [T, n_u] k_t of the last backward pass (kept for reference; not applied)
    u_bar: np.ndarray  # [T, n_u]
    x_bar: np.ndarray  # [T+1, n_x]
    Phi: np.ndarray | None  # [n_x, p], None for the identity basis
    problem: str = ""
    goal: np.ndarray | None = None  # [n_x], when the file has it
    has_feedback: bool = True  # False when the run accepted no iteration (K = 0)
    limits: Limits | None = None  # actuator limits the law is clamped to (None: unbounded)

    def __post_init__(self) -> None:
        horizon, n_u = self.u_bar.shape
        n_x = self.x_bar.shape[1]
        p = n_x if self.Phi is None else self.Phi.shape[1]
        if self.x_bar.shape != (horizon + 1, n_x):
            raise ConfigError(f"policy: x_bar has shape {self.x_bar.shape}, expected (T+1, n_x) = {(horizon + 1, n_x)}")
        if self.Phi is not None and self.Phi.shape[0] != n_x:
            raise ConfigError(f"policy: Phi has shape {self.Phi.shape}, expected (n_x, p) with n_x = {n_x}")
        if self.feedback.shape != (horizon, n_u, p):
            raise ConfigError(f"policy: K has shape {self.feedback.shape}, expected (T, n_u, p) = {(horizon, n_u, p)}")
        if self.feedforward.shape != (horizon, n_u):
            raise ConfigError(f"policy: k has shape {self.feedforward.shape}, expected (T, n_u) = {(horizon, n_u)}")
        if self.limits is not None and self.limits.n_u != n_u:
            raise ConfigError(f"policy: u_min / u_max have {self.limits.n_u} entries, expected n_u = {n_u}")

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

    @property
    def nominal(self) -> Nominal:
        bounded = self.limits is not None and self.limits.bounded
        return Nominal(self.x_bar, self.u_bar, self.Phi, self.limits if bounded else None)

    # ---- the npz encoding ------------------------------------------------------

    @classmethod
    def from_arrays(cls, data: Mapping[str, Any]) -> FeedbackPolicy:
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
        limits = None
        if "u_min" in data or "u_max" in data:
            lower = np.broadcast_to(np.asarray(data.get("u_min", -np.inf), dtype=float), np.shape(data["u_bar"])[1:])
            upper = np.broadcast_to(np.asarray(data.get("u_max", np.inf), dtype=float), np.shape(data["u_bar"])[1:])
            if np.isnan(lower).any() or np.isnan(upper).any() or not np.all(lower < upper):
                raise ConfigError("policy: u_min / u_max hold NaN or u_min >= u_max")
            limits = Limits(tuple(float(x) for x in lower), tuple(float(x) for x in upper))
        return cls(
            feedback=np.asarray(data["K"], dtype=float),
            feedforward=np.asarray(data["k"], dtype=float),
            u_bar=np.asarray(data["u_bar"], dtype=float),
            x_bar=np.asarray(data["x_bar"], dtype=float),
            Phi=None if identity else np.asarray(data["Phi"], dtype=float),
            problem=str(np.asarray(data.get("problem", ""))),
            goal=None if goal is None else np.asarray(goal, dtype=float),
            has_feedback=bool(np.asarray(data.get("has_feedback", data.get("feedback", True)))),
            limits=limits,
        )

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Plain arrays (what policy.npz holds): no object dtype, safe for ``allow_pickle=False``."""
        out = {
            "format": np.array(POLICY_FORMAT),
            "problem": np.array(self.problem),
            "identity": np.array(self.identity),
            "has_feedback": np.array(self.has_feedback),
            "K": self.feedback,
            "k": self.feedforward,
            "u_bar": self.u_bar,
            "x_bar": self.x_bar,
        }
        if self.Phi is not None:
            out["Phi"] = self.Phi
        if self.goal is not None:
            out["goal"] = self.goal
        if self.limits is not None:
            out["u_min"], out["u_max"] = self.limits.lower_array, self.limits.upper_array
        return out

    def to_bytes(self) -> bytes:
        """policy.npz as bytes (a file or an object-store object is written whole from them)."""
        buffer = io.BytesIO()
        np.savez(buffer, **self.to_arrays())
        return buffer.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes, where: str = "policy.npz") -> FeedbackPolicy:
        """Read policy.npz bytes (no pickles: ``allow_pickle=False``); ``where`` names it in errors."""
        try:
            with np.load(io.BytesIO(data), allow_pickle=False) as arrays:
                return cls.from_arrays({key: arrays[key] for key in arrays.files})
        except (OSError, ValueError) as exc:
            if isinstance(exc, ConfigError):
                raise ConfigError(f"{where}: {exc}") from None
            raise ConfigError(f"cannot read policy {where} ({exc})") from None

    # ---- the law -------------------------------------------------------------

    def control(self, t: int, x: np.ndarray) -> np.ndarray:
        """u_t for states ``x`` [B, n_x] (or one state [n_x]); returns [B, n_u] (or [n_u]).

        :func:`~roilqr_dist.closed_loop.feedback_law`, as in the closed-loop rollouts.
        """
        x = np.asarray(x, dtype=float)
        single = x.ndim == 1
        rows = x[None, :] if single else x
        if rows.shape[1] != self.n_x:
            raise ValueError(f"policy.control: states have {rows.shape[1]} entries, the policy {self.n_x}")
        u_open = self.u_bar[t] + np.zeros((rows.shape[0], self.n_u))
        u = feedback_law(u_open, self.feedback[t], self.Phi, rows, self.x_bar[t], self.limits)
        return u[0] if single else u

    # ---- rollouts ------------------------------------------------------------

    def rollout(
        self, problem: Any, noise_sigma: float, episodes: int | Sequence[int], seed: int = 0, loop: str = "closed"
    ) -> Rollouts:
        """Episodes against the full-order simulator: ``loop = "closed"`` (feedback) or ``"open"`` (u_bar).

        ``episodes`` is a count (episodes 0..E-1) or the episode indices.  The
        state gets ``noise_sigma * w_t`` added after each step (see the module
        docstring); with ``noise_sigma = 0`` the closed loop reproduces the
        nominal trajectory exactly.  Both loops clamp the controls to the
        policy's actuator limits.
        """
        self.check_problem(problem)
        if loop not in ("closed", "open"):
            raise ConfigError(f"loop must be closed or open, got {loop!r}")
        indices = (
            np.arange(episodes)
            if isinstance(episodes, (int, np.integer))
            else np.asarray(list(episodes), dtype=np.int64)
        )
        if not (np.isfinite(noise_sigma) and noise_sigma >= 0):
            raise ConfigError(f"noise must be a finite number >= 0, got {noise_sigma!r}")
        e, horizon, n_x = len(indices), self.horizon, self.n_x
        noise = None
        if noise_sigma > 0:
            noise = np.empty((e, horizon, n_x))
            for row, episode in enumerate(indices):
                noise[row] = noise_draws(noise_sigma, seed, int(episode), horizon, n_x)
        offsets = np.zeros((e, horizon, self.n_u))
        feedback = self.feedback if loop == "closed" else None
        costs, controls, states = closed_loop(
            problem, self.nominal, feedback, offsets, noise, what=f"a {loop}-loop evaluation episode"
        )
        return Rollouts(indices, states, controls, costs)

    def check_problem(self, problem: Any) -> None:
        dims = (problem.horizon, problem.n_x, problem.n_u)
        if dims != (self.horizon, self.n_x, self.n_u):
            raise ConfigError(
                f"policy{' of ' + self.problem if self.problem else ''} has (T, n_x, n_u) = "
                f"{(self.horizon, self.n_x, self.n_u)}, "
                f"the problem {problem.name} {dims}"
            )


def noise_draws(sigma: float, seed: int, episode: int, steps: int, n_x: int) -> np.ndarray | None:
    """Process noise of one episode [steps, n_x] (None for sigma = 0): ``evaluate`` and ``control`` draw the same."""
    if sigma == 0:
        return None
    return stream(seed, NOISE_STREAM, episode).standard_normal((steps, n_x)) * sigma


def evaluate_episodes(
    problem: Any, policy: FeedbackPolicy | Mapping[str, Any], noise: float, seed: int, episode_indices: Sequence[int]
) -> tuple[np.ndarray, np.ndarray]:
    """Costs (closed loop [E], open loop [E]) of the given episodes, both under the same noise draws."""
    if not isinstance(policy, FeedbackPolicy):
        policy = FeedbackPolicy.from_arrays(policy)
    closed = policy.rollout(problem, noise, episode_indices, seed, loop="closed").costs
    opened = policy.rollout(problem, noise, episode_indices, seed, loop="open").costs
    return closed, opened
