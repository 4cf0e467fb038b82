"""Deprecated alias of :mod:`roilqr_dist.ram` (the RAM budget check), for code that imported it by this name.

``memory`` in the solver means the basis adaptation's remembered trajectories
(``SolverConfig.memory``); the RAM estimate and budget live in ``ram``.  This
module is that one: ``roilqr_dist.memory is roilqr_dist.ram``.
"""

import sys

from . import ram

sys.modules[__name__] = ram
