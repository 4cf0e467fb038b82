"""A plant for tests/test_control*.py that fails on purpose after a few steps: it raises, or returns NaN."""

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
