"""What a sweep runs: the grid of fields, the seeds, one name per solve; all checked before anything is written.

A sweep is the product of the grid's values (in the order the keys were given)
and the seeds, the seed varying fastest.  Every solve gets the fields of
``set`` (the base) with its grid point on top, and its seed: exactly the
arguments ``driver.api.run`` would get for that solve alone.  Grid values from
the command line parse as TOML, like ``--set`` values; ``seed`` is not a grid
key (``--seeds`` takes inclusive ranges and lists, ``0-99``, ``0,3,7``).
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from roilqr_dist.config import parse_value
from roilqr_dist.errors import ConfigError

SWEEP_FORMAT = "roilqr-sweep/1"


def split_values(text: str) -> list[str]:
    """``a,b,[1,2],"x,y"`` -> ``["a", "b", "[1,2]", '"x,y"']``: commas inside brackets or quotes do not split."""
    parts, depth, quote, start = [], 0, "", 0
    for i, ch in enumerate(text):
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            parts.append(text[start:i])
            start = i + 1
    parts.append(text[start:])
    return [p.strip() for p in parts]


def parse_grid(pairs: Iterable[str]) -> dict[str, list[Any]]:
    """``--grid KEY=V1,V2`` options -> ``{KEY: [values]}`` (values parsed as TOML, like ``--set``)."""
    grid: dict[str, list[Any]] = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError(f"--grid takes KEY=V1,V2,..., got {pair!r}")
        if key in grid:
            raise ConfigError(f"--grid {key} is given twice; list all its values in one --grid {key}=V1,V2")
        values = split_values(text)
        if any(not v for v in values):
            raise ConfigError(f"--grid {key}: empty value in {text!r} (give {key}=V1,V2,... with no empty entries)")
        grid[key] = [_parse_toml(key, v) for v in values]
    return grid


def _parse_toml(key: str, text: str) -> Any:
    """A grid value as TOML; a bare word is a string (as for --set), but broken brackets or quotes are an error."""
    value = parse_value(text)
    if isinstance(value, str) and value == text and re.search(r"[\[\]{}\"']", text):
        raise ConfigError(f"--grid {key}: cannot parse {text!r} as a TOML value")
    return value


def parse_seeds(seeds: Any) -> tuple[int, ...]:
    """``"0-99"``, ``"0,3,7"``, ``"0-4,10"``, an int, or integers -> the seeds, in order, each once."""
    if seeds is None:
        return (0,)
    if isinstance(seeds, str):
        out: list[int] = []
        for part in (p.strip() for p in seeds.split(",")):
            first, dash, last = part.partition("-")
            if not (first.isdigit() and (not dash or last.isdigit())):
                raise ConfigError(
                    f"seeds: {part!r} is not a seed or an inclusive range (give integers >= 0: 0-99, 0,3,7)"
                )
            lo, hi = int(first), int(last) if dash else int(first)
            if hi < lo:
                raise ConfigError(f"seeds: range {part!r} ends before it starts (write it as {hi}-{lo})")
            out.extend(range(lo, hi + 1))
    elif isinstance(seeds, int) and not isinstance(seeds, bool):
        out = [seeds]
    else:
        try:
            out = list(seeds)
        except TypeError:
            raise ConfigError(f"seeds must be a range string like '0-99', an int or integers, got {seeds!r}") from None
    bad = [s for s in out if isinstance(s, bool) or not isinstance(s, int) or s < 0]
    if bad or not out:
        raise ConfigError(f"seeds must be one or more integers >= 0, got {bad[0] if bad else 'none'}")
    dup = next((s for i, s in enumerate(out) if s in out[:i]), None)
    if dup is not None:
        raise ConfigError(f"seeds: {dup} is given twice")
    return tuple(out)


def _slug(value: Any) -> str:
    """A value as part of a directory name: letters, digits, '.', '+', '-'; anything else becomes '_'."""
    text = "_".join(map(str, value)) if isinstance(value, (list, tuple)) else str(value)
    return re.sub(r"[^A-Za-z0-9.+-]", "_", text)[:40]


@dataclass(frozen=True)
class Solve:
    """One solve of a sweep: its place, its grid point, its seed and its directory's name."""

    index: int
    point: tuple[tuple[str, Any], ...]
    seed: int
    name: str

    def fields(self, base: Mapping[str, Any]) -> dict[str, Any]:
        """The ``set=`` of ``run`` for this solve: the base fields with the grid point on top."""
        return {**base, **dict(self.point)}


@dataclass(frozen=True)
class SweepSpec:
    """A sweep's settings as sweep.json keeps them, so that ``resume`` runs the very same solves."""

    problem: str
    grid: tuple[tuple[str, tuple[Any, ...]], ...]
    seeds: tuple[int, ...]
    base: tuple[tuple[str, Any], ...]  # the fields every solve shares (set, config file, preset, basis)
    workers_per_run: int

    @classmethod
    def build(
        cls, problem: Any, grid: Mapping[str, Any] | None, seeds: Any, base: Mapping[str, Any], workers_per_run: Any
    ) -> SweepSpec:
        """Check the shape of a sweep (types, empty lists, seed, clashes); the values are checked by :meth:`check`."""
        if not isinstance(problem, str) or not problem:
            raise ConfigError(
                f"sweep: problem must be a built-in name or 'pkg.module:Class' (sweep.json names it), got {problem!r}"
            )
        if isinstance(workers_per_run, bool) or not isinstance(workers_per_run, int) or workers_per_run < 0:
            raise ConfigError(
                f"workers_per_run must be an integer >= 0 (0: serial in each solve), got {workers_per_run!r}"
            )
        items = []
        for key, values in (grid or {}).items():
            if key == "seed":
                raise ConfigError("grid: seed is not a grid key; give the seeds with --seeds (seeds=) as 0-99 or 0,3,7")
            if key in base:
                raise ConfigError(f"grid: {key} is both a grid key and a --set field; give it in one place")
            if isinstance(values, (str, bytes)) or not isinstance(values, Iterable):
                raise ConfigError(f"grid: {key} needs a list of values, got {values!r}")
            values = tuple(values)
            if not values:
                raise ConfigError(f"grid: {key} has an empty list of values; give at least one")
            items.append((str(key), values))
        if "seed" in base and seeds is not None:
            raise ConfigError("sweep: give the seeds with --seeds (seeds=), not also as the field seed")
        seeds = parse_seeds(base.get("seed") if seeds is None else seeds)
        rest = tuple((k, v) for k, v in base.items() if k != "seed")
        return cls(problem, tuple(items), seeds, rest, workers_per_run)

    def points(self) -> list[tuple[tuple[str, Any], ...]]:
        """The grid's points, the last key varying fastest."""
        out: list[tuple[tuple[str, Any], ...]] = [()]
        for key, values in self.grid:
            out = [(*p, (key, v)) for p in out for v in values]
        return out

    def solves(self) -> list[Solve]:
        points = self.points()
        width = max(3, len(str(len(points) * len(self.seeds) - 1)))
        out = []
        for point in points:
            for seed in self.seeds:
                i = len(out)
                name = "-".join([f"{i:0{width}d}", *(f"{k}={_slug(v)}" for k, v in point), f"seed={seed}"])
                out.append(Solve(i, point, seed, name))
        return out

    def check(self, backend: str) -> None:
        """Resolve every grid point's config now, so that a bad value fails before any file or cluster exists."""
        from .api import resolve_run

        base = dict(self.base)
        for point in self.points():
            try:
                resolve_run(self.problem, set={**base, **dict(point)}, seed=self.seeds[0], backend=backend)
            except ConfigError as exc:
                where = ", ".join(f"{k}={v!r}" for k, v in point)
                raise ConfigError(f"grid {where}: {exc}" if where else str(exc)) from None

    def to_json(self) -> dict[str, Any]:
        return {
            "format": SWEEP_FORMAT,
            "problem": self.problem,
            "grid": {k: list(v) for k, v in self.grid},
            "seeds": list(self.seeds),
            "set": dict(self.base),
            "workers_per_run": self.workers_per_run,
        }

    @classmethod
    def from_json(cls, data: Mapping[str, Any], where: str) -> SweepSpec:
        if data.get("format") != SWEEP_FORMAT:
            raise ConfigError(f"resume: {where} has format {data.get('format')!r}, expected {SWEEP_FORMAT}")
        try:
            grid = tuple((k, tuple(v)) for k, v in data["grid"].items())
            return cls(data["problem"], grid, tuple(data["seeds"]), tuple(data["set"].items()), data["workers_per_run"])
        except (KeyError, AttributeError, TypeError) as exc:
            raise ConfigError(f"resume: {where} is incomplete or damaged ({type(exc).__name__}: {exc})") from None


__all__ = ["SWEEP_FORMAT", "Solve", "SweepSpec", "parse_grid", "parse_seeds", "split_values"]
