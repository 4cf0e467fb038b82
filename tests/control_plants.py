"""Plants for tests/test_control*.py and tests/test_estimate.py: one fails on purpose (raises or returns NaN),
one drifts (a user's model with a negative dynamics field)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from roilqr_dist.problems.burgers import Burgers, BurgersConfig


@dataclass(frozen=True)
class FailingConfig(BurgersConfig):
    fail_after: int = 2  # steps that work before the plant fails
    how: str = "raise"  # raise | nonfinite (return NaN)

    def build(self):
        return FailingBurgers(self)


class FailingBurgers(Burgers):
    Config = FailingConfig
    name = "failing_burgers"

    def __init__(self, config) -> None:
        super().__init__(config)
        self.calls = 0

    def step(self, states, controls):
        self.calls += 1
        out = super().step(states, controls)
        if self.calls <= self.config.fail_after:
            return out
        if self.config.how == "raise":
            raise RuntimeError("the rig tripped")
        return np.full_like(out, np.nan)


@dataclass(frozen=True)
class DriftingConfig(BurgersConfig):
    drift: float = -0.02  # added to every state entry each step: a negative field of the dynamics

    def build(self):
        return DriftingBurgers(self)


class DriftingBurgers(Burgers):
    """Burgers with a constant drift of every state entry: a user's model whose field is negative."""

    Config = DriftingConfig
    name = "drifting_burgers"

    def step(self, states, controls):
        return super().step(states, controls) + self.config.drift


@dataclass(frozen=True)
class RecordingConfig(BurgersConfig):
    def build(self):
        return RecordingBurgers(self)


class RecordingBurgers(Burgers):
    """Burgers that records the viscosity of every step it takes (class-wide: a fit builds one model per trial)."""

    Config = RecordingConfig
    name = "recording_burgers"
    stepped_nu: list[float] = []

    def step(self, states, controls):
        RecordingBurgers.stepped_nu.append(float(self.config.nu))
        return super().step(states, controls)
