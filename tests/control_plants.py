"""Plants for tests/test_control*.py that fail on purpose: one raises, one returns NaN, after a few steps."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from roilqr_dist.problems.burgers import Burgers, BurgersConfig


@dataclass(frozen=True)
class FailingConfig(BurgersConfig):
    fail_after: int = 2  # steps that work before the plant fails

    def build(self):
        return self.plant(self)


class _Failing(Burgers):
    def __init__(self, config) -> None:
        super().__init__(config)
        self.calls = 0

    def step(self, states, controls):
        self.calls += 1
        out = super().step(states, controls)
        return self.fail(out) if self.calls > self.config.fail_after else out


@dataclass(frozen=True)
class RaisingConfig(FailingConfig):
    plant = None


class RaisingBurgers(_Failing):
    Config = RaisingConfig
    name = "raising_burgers"

    def fail(self, out):
        raise RuntimeError("the rig tripped")


@dataclass(frozen=True)
class NanConfig(FailingConfig):
    plant = None


class NanBurgers(_Failing):
    Config = NanConfig
    name = "nan_burgers"

    def fail(self, out):
        return np.full_like(out, np.nan)


RaisingConfig.plant = RaisingBurgers
NanConfig.plant = NanBurgers
