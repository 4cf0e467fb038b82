"""Allen-Cahn and Cahn-Hilliard phase-field models on a periodic N x N (dim = 2) or N x N x N (dim = 3) grid.

Free energy F = phi^4 + T phi^2 + h phi, so dF/dphi = 4 phi^3 + 2 T phi + h.
The four controls (T_A, h_A, T_B, h_B) act on region A (cells whose goal is
+1) and region B (goal -1).  Grid spacing 1, periodic 5-point (2-D) or
7-point (3-D) Laplacian, states flattened row-major from the grid indexed
(i, j) or (i, j, k).  Goals: ``bands`` (stripes of constant j in 2-D, slabs
of constant k in 3-D, width floor(N / 10) for Allen-Cahn and floor(N / 4) for
Cahn-Hilliard) or ``checkerboard`` (squares / cubes of width floor(N / 5)).

Stability limits (explicit Euler, linearised about phi = 0 with T = h = 0).
With h = 1 the d-dimensional periodic Laplacian has eigenvalues
s = -sum_{a=1..d} 4 sin^2(pi k_a / N), so s lies in [-4d, 0] and reaches
-4d at the checkerboard mode (-1)^(i+j[+k]) when N is even.  Allen-Cahn:
phi_t = M gamma lap(phi), one substep multiplies a mode by 1 + dt M gamma s,
and |1 + dt M gamma s| <= 1 for all s in [-4d, 0] iff dt <= 2 / (4d M gamma)
= 1 / (2d M gamma): 1 / (4 M gamma) in 2-D, 1 / (6 M gamma) in 3-D.
Cahn-Hilliard: phi_t = -M gamma lap^2(phi), factor 1 - dt M gamma s^2 with
s^2 <= 16 d^2, stable iff dt <= 2 / (16 d^2 M gamma) = 1 / (8 d^2 M gamma):
1 / (32 M gamma) in 2-D, 1 / (72 M gamma) in 3-D.  A larger dt is refused.

Kernels: ``kernel = "numba"`` (default) steps with :mod:`.kernels` (compiled,
one fused pass per substep); ``kernel = "numpy"`` with ``step_numpy``, the
numpy formulas kept as the oracle (2-D below, 3-D in :mod:`.kernels_numpy`);
the two agree bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from .. import validation as v
from ..errors import ConfigError
from .base import Problem, QuadraticCost

GOALS = ("bands", "checkerboard")
DIMS = (2, 3)
KERNELS = ("numba", "numpy")


def goal_pattern(kind: str, n: int, width: int, dim: int = 2) -> np.ndarray:
    """+1/-1 goal field [N]*dim: bands of ``width`` along the last axis, or blocks (squares, cubes) of side
    ``width``."""
    index = np.indices((n,) * dim)
    if kind == "bands":
        plus = (index[-1] // width) % 2 == 0
    elif kind == "checkerboard":
        plus = sum(ix // width for ix in index) % 2 == 0
    else:  # pragma: no cover - configs validate first
        raise ConfigError(f"goal must be one of {', '.join(GOALS)}; got {kind!r}")
    return np.where(plus, 1.0, -1.0)


def goal_width(kind: str, n: int, bands_divisor: int, dim: int = 2) -> int:
    """Band width floor(N / bands_divisor) or block width floor(N / 5); refuse a 2-D grid too small for it.

    In 3-D the width is at least 1 (slabs or cubes of one cell on grids below
    the divisor), so that small cubes such as the quality test's N = 8 are valid.
    """
    divisor = bands_divisor if kind == "bands" else 5
    if dim == 3:
        return max(1, n // divisor)
    if n // divisor < 1:
        raise ConfigError(f"N must be >= {divisor} for goal = {kind} (width floor(N/{divisor}) >= 1), got {n}")
    return n // divisor


# Entries of one block of batch rows.  The kernels run all K substeps of a
# block before moving to the next, so that its buffers (about six padded grids
# per row, ~0.8 MB) stay in the L2 cache instead of streaming the whole batch
# from memory K times.  Rows never interact, so blocking changes no result.
BLOCK_ENTRIES = 1 << 14


class PhaseField(Problem):
    """Shared grid, regions, controls and chemical potential of both models.

    Kernel layout (see :class:`_Block`): each row of a block lives in a padded
    grid [N + 2, N + 2] whose ghost rows, columns and corners hold periodic
    copies; the block's grids lie one after the other in one flat array, and
    every operation of a substep is one numpy call over one contiguous run of
    it, each stencil term (i-1, i+1, j-1, j+1) a slice at offset -W, +W, -1,
    +1 (W = N + 2).  (Numpy pays ~0.3-0.5 us per row of a 2-D strided view, so
    flat runs are several times faster for small grids.)  Values computed at
    ghost cells are junk, may mix neighbouring grids of the block, and are
    overwritten by the next ghost fill: an interior cell reads only interior
    cells and freshly filled ghosts of its own grid.

    Arithmetic: every interior cell sees exactly the floating-point operations
    of the chemical potential c = ((4 phi^2 + 2T) phi + h) - gamma lap(phi), lap summed as
    (-4 phi + phi_{i-1}) + phi_{i+1} + phi_{j-1} + phi_{j+1}, in that order.
    The kernels carry -c instead of c: -4 phi (the Laplacian's first term)
    times phi is -(4 phi^2) exactly, and negation commutes with rounding, so
    the results are bit-identical to the plain formula while saving the
    multiplication by 4.  All operations are elementwise (no reductions, no
    BLAS), so a row's result does not depend on its batch.
    """

    control_names = ("T_A", "h_A", "T_B", "h_B")

    X0_VALUE: float = 0.0  # the uniform initial field

    def __init__(self, config: PhaseFieldConfig) -> None:
        self.config = config
        n, dim = config.N, config.dim
        self.grid_shape = (n,) * dim
        goal = goal_pattern(config.goal, n, goal_width(config.goal, n, config.BANDS_DIVISOR, dim), dim)
        self.goal = goal.reshape(-1)
        self.region_a = (self.goal > 0).astype(float)
        self.region_b = 1.0 - self.region_a
        self.n_x, self.n_u, self.horizon = n**dim, 4, config.T
        self.x0 = np.full(self.n_x, self.X0_VALUE)
        self.cost = QuadraticCost(config.q, config.qT, config.r, 1.0)
        mask = (goal > 0).astype(np.uint8)  # region A, for the compiled kernels: 3-D ones step padded grids
        self._mask = np.pad(mask, 1) if dim == 3 else mask  # (kernels._periodic_ghosts), the shell unused
        if dim == 3:
            return  # the 3-D numpy oracle (kernels_numpy) needs none of the 2-D block layout below
        padded_a = np.zeros((n + 2, n + 2), dtype=bool)  # region A in a padded grid; ghosts count as B
        padded_a[1:-1, 1:-1] = goal > 0
        self._padded_a = padded_a.reshape(-1)
        self._block_rows = max(1, BLOCK_ENTRIES // ((n + 2) * (n + 2)))
        self._gamma = np.array(config.gamma)

    def stability_limit(self) -> float:
        return self.config.dt_limit()[0]

    def step(self, states: np.ndarray, controls: np.ndarray) -> np.ndarray:
        cfg = self.config
        if cfg.kernel == "numpy":
            return self.step_numpy(states, controls)
        from . import kernels  # numba is imported only when a compiled kernel runs

        states = np.ascontiguousarray(states, dtype=float)
        controls = np.ascontiguousarray(controls, dtype=float)
        return kernels.phase_field(states, controls, *self.kernel_arguments())

    def kernel_arguments(self) -> tuple:
        """What ``kernels.phase_field`` takes after the batch: region mask, Cahn-Hilliard?, K, gamma, rate.

        One place for them, so that a benchmark timing other builds of the kernel calls them as ``step`` does.
        """
        cfg = self.config
        ch = isinstance(self, CahnHilliard)
        rate = -(cfg.M * cfg.dt) if ch else cfg.M * cfg.dt
        return self._mask, ch, cfg.K, float(cfg.gamma), rate

    def step_numpy(self, states: np.ndarray, controls: np.ndarray) -> np.ndarray:
        """The numpy formulas (the oracle of the compiled kernels)."""
        if self.config.dim == 3:
            from .kernels_numpy import phase_field_3d

            return phase_field_3d(self, states, controls)
        states = np.asarray(states, dtype=float)
        controls = np.asarray(controls, dtype=float)
        rows = states.shape[0]
        n = self.config.N
        out = np.empty((rows, n * n))
        block = _Block(n, max(1, min(rows, self._block_rows)))
        for start in range(0, rows, block.rows):
            stop = min(start + block.rows, rows)
            if stop - start < block.rows:  # the last, shorter block: views on the same buffers
                block = block.prefix(stop - start)
            block.load(states[start:stop])
            self._neg_fields(controls[start:stop], block)
            self._substeps(block)
            block.store(out[start:stop])
        return out

    def _neg_fields(self, controls: np.ndarray, block: _Block) -> None:
        """-2T and -h per cell of the block's span (T_A, h_A in region A, T_B, h_B elsewhere).

        Bit-identical to 2 (T_A a + T_B b) and h_A a + h_B b with 0/1 masks
        (x * 1 + y * 0 = x exactly), negated.
        """
        for out, col_a, col_b, scale in ((block.neg_two_t, 0, 2, -2.0), (block.neg_h, 1, 3, -1.0)):
            full = np.where(
                self._padded_a, scale * controls[:, col_a : col_a + 1], scale * controls[:, col_b : col_b + 1]
            )
            out[...] = full.reshape(-1)[block.span]

    def _neg_potential(self, block: _Block, out: np.ndarray) -> None:
        """-c = -(4 phi^3 + 2 T phi + h) + gamma lap(phi) on the span, into ``out``.

        Fills phi's ghost cells first.  Numpy calls take their output
        positionally and constants as 0-d arrays: on grids of a few hundred
        cells the call overhead is most of the cost, and this halves it.
        """
        add, mul = np.add, np.multiply
        phi, lap = block.phi, block.lap
        for dst, src in block.ghosts[0]:
            dst[...] = src
        mul(phi, _MINUS_FOUR, lap)
        mul(lap, phi, out)  # -(4 phi^2), exactly
        add(out, block.neg_two_t, out)
        mul(out, phi, out)
        add(out, block.neg_h, out)
        for term in block.neighbours[0]:
            add(lap, term, lap)
        mul(lap, self._gamma, lap)
        add(out, lap, out)


_MINUS_FOUR = np.array(-4.0)


class _Block:
    """Buffers and views of one block of ``rows`` batch rows (see :class:`PhaseField`).

    ``grids`` are phi and -c (minus the chemical potential), each a flat array of ``rows`` padded grids of
    W^2 entries; the span is their entries W .. rows W^2 - W (all interior
    cells of all grids, and the ghosts between them), and the work arrays
    (Laplacian, -2T, -h) have the span's length.  ``neighbours[g]`` are the
    four stencil terms of grid g over the span and ``ghosts[g]`` the
    (destination, source) views of its periodic ghost fill.
    """

    def __init__(self, n: int, rows: int, _buffers: tuple | None = None) -> None:
        width = n + 2
        length, span = rows * width * width, rows * width * width - 2 * width
        self.n, self.rows = n, rows
        self.span = slice(width, width + span)
        if _buffers is None:  # every entry is written (loaded, computed or ghost-filled) before it is read
            _buffers = tuple(np.empty(length) for _ in range(2)), tuple(np.empty(span) for _ in range(3))
        self._buffers = _buffers
        self.grids = tuple(buf[:length] for buf in _buffers[0])
        self.lap, self.neg_two_t, self.neg_h = (buf[:span] for buf in _buffers[1])
        self.phi, self.neg_chem = (g[self.span] for g in self.grids)
        self.cells = self.grids[0].reshape(rows, width, width)
        self.neighbours = [tuple(g[o : o + span] for o in (0, 2 * width, width - 1, width + 1)) for g in self.grids]
        self.ghosts = []
        for g in self.grids:
            grid = g.reshape(rows, width, width)
            self.ghosts.append(
                (  # columns first (interior rows), then whole rows, so the corners get their periodic copies too
                    (grid[:, 1:-1, 0], grid[:, 1:-1, n]),
                    (grid[:, 1:-1, n + 1], grid[:, 1:-1, 1]),
                    (grid[:, :: n + 1, :], grid[:, n : 0 : -(n - 1), :]),  # rows 0, N+1 <- N, 1
                )
            )

    def prefix(self, rows: int) -> _Block:
        return _Block(self.n, rows, self._buffers)

    def load(self, states: np.ndarray) -> None:
        self.cells[:, 1:-1, 1:-1] = states.reshape(self.rows, self.n, self.n)

    def store(self, out: np.ndarray) -> None:
        out.reshape(self.rows, self.n, self.n)[...] = self.cells[:, 1:-1, 1:-1]


def _validate(cfg: PhaseFieldConfig, r_scale: float, r_base: int, bands_divisor: int) -> None:
    """Checks shared by both phase-field configs; resolves the size-dependent default of r.

    r defaults to r_scale (N / r_base)^2 in 2-D, and to r_scale N^3 / r_base^2
    in 3-D: in both, proportional to the number of cells, so that a 3-D grid
    weighs the controls against the state as a 2-D grid of as many cells does.
    """
    v.positive_int("N", cfg.N, 2)
    for name in ("M", "gamma", "dt"):
        v.positive(name, getattr(cfg, name))
    v.one_of("goal", cfg.goal, GOALS)
    v.one_of("dim", cfg.dim, DIMS)
    v.one_of("kernel", cfg.kernel, KERNELS)
    goal_width(cfg.goal, cfg.N, bands_divisor, cfg.dim)
    if cfg.r is None:
        r_default = r_scale * (cfg.N / r_base) ** 2 if cfg.dim == 2 else r_scale * cfg.N**3 / r_base**2
        object.__setattr__(cfg, "r", r_default)
    v.step_and_cost(cfg)
    v.stable_dt(cfg.dt, *cfg.dt_limit())


@dataclass(frozen=True)
class PhaseFieldConfig:
    """Fields both phase-field models share; each model's config sets its own defaults of the first four."""

    N: int = 50
    M: float = 1.0
    gamma: float = 0.5
    dt: float = 0.01
    K: int = 20
    T: int = 10
    q: float = 1.0
    qT: float = 10.0
    r: float | None = None  # size-dependent default, resolved in __post_init__ (see _validate)
    goal: str = "bands"
    dim: int = 2  # 2: N x N grid; 3: N x N x N
    kernel: str = "numba"  # numba: compiled (default); numpy: the oracle formulas

    # r = R_SCALE (N / R_BASE)^2 in 2-D; band width N // BANDS_DIVISOR
    R_SCALE: ClassVar[float] = 10.0
    R_BASE: ClassVar[int] = 50
    BANDS_DIVISOR: ClassVar[int] = 10
    LAPLACIAN_POWER: ClassVar[int] = 1  # of the linear part's operator, for the stability limit

    def __post_init__(self) -> None:
        _validate(self, r_scale=self.R_SCALE, r_base=self.R_BASE, bands_divisor=self.BANDS_DIVISOR)

    def state_size(self) -> int:
        """n_x = N^dim, known before building (the memory check uses it)."""
        return self.N**self.dim

    def dt_limit(self) -> tuple[float, str]:
        """Linear stability of explicit Euler for M gamma (-lap)^p: dt <= 2 / (M gamma (4 dim)^p) (module docstring).

        p = 1 (Allen-Cahn): 1 / (2 dim M gamma); p = 2 (Cahn-Hilliard): 1 / (8 dim^2 M gamma).
        """
        p, dim = self.LAPLACIAN_POWER, self.dim
        d = (4 * dim) ** p // 2
        what = "Laplacian" if p == 1 else "biharmonic"
        return 1.0 / (
            d * self.M * self.gamma
        ), f"{what} ({dim}-D): 1 / ({d} M gamma) with M = {self.M:g}, gamma = {self.gamma:g}"


@dataclass(frozen=True)
class AllenCahnConfig(PhaseFieldConfig):
    """Allen-Cahn: r defaults to 10 (N/50)^2 (3-D: 10 N^3 / 50^2); bands N // 10 wide."""

    def build(self) -> AllenCahn:
        return AllenCahn(self)


class AllenCahn(PhaseField):
    """phi_t = -M (4 phi^3 + 2 T phi + h - gamma lap phi)."""

    Config = AllenCahnConfig
    name = "allen_cahn"

    X0_VALUE = -1.0

    def _substeps(self, block: _Block) -> None:
        """K substeps phi += -M dt c, written as phi += (M dt) (-c)."""
        add, mul = np.add, np.multiply
        phi, neg_chem = block.phi, block.neg_chem
        rate = np.array(self.config.M * self.config.dt)
        for _ in range(self.config.K):
            self._neg_potential(block, neg_chem)
            mul(neg_chem, rate, neg_chem)
            add(phi, neg_chem, phi)


@dataclass(frozen=True)
class CahnHilliardConfig(PhaseFieldConfig):
    """Cahn-Hilliard: r defaults to 3 (N/20)^2 (3-D: 3 N^3 / 20^2); bands N // 4 wide."""

    N: int = 20
    gamma: float = 1.0
    dt: float = 0.0025
    K: int = 100
    R_SCALE: ClassVar[float] = 3.0
    R_BASE: ClassVar[int] = 20
    BANDS_DIVISOR: ClassVar[int] = 4
    LAPLACIAN_POWER: ClassVar[int] = 2

    def build(self) -> CahnHilliard:
        return CahnHilliard(self)


class CahnHilliard(PhaseField):
    """phi_t = M lap(4 phi^3 + 2 T phi + h - gamma lap phi); conserves the mean of phi."""

    Config = CahnHilliardConfig
    name = "cahn_hilliard"

    X0_VALUE = 0.0

    def _substeps(self, block: _Block) -> None:
        """K substeps phi += M dt lap(c), written as phi += (-M dt) lap(-c)."""
        add, mul = np.add, np.multiply
        phi, lap, neg_chem = block.phi, block.lap, block.neg_chem
        rate = np.array(-(self.config.M * self.config.dt))
        for _ in range(self.config.K):
            self._neg_potential(block, neg_chem)
            for dst, src in block.ghosts[1]:
                dst[...] = src
            mul(neg_chem, _MINUS_FOUR, lap)  # lap(-c) = -lap(c), exactly
            for term in block.neighbours[1]:
                add(lap, term, lap)
            mul(lap, rate, lap)
            add(phi, lap, phi)
