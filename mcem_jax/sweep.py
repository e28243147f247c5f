"""Sweeps: a grid over config values, times seeds, as the fewest compiled programs.

``--grid algo.gamma=0.85,0.95 --grid env.noise=0.003,0.01`` is the Cartesian
product of its axes, crossed with the config's variants. Every point is a
validated :class:`~mcem_jax.config.Run` (a bad axis or value is a
:class:`~mcem_jax.config.ConfigError` before anything compiles). Points that
differ only in traced values (``gamma``, ``delta``, ``sigma``, noise, wind,
``theta0``) share one compiled program, a ``vmap`` over points of the
``vmap`` over seeds (:func:`mcem_jax.train.train_grouped`); axes that change
shapes or the algorithm split the sweep into separate programs. Finished
points go to the store (:mod:`mcem_jax.store`), so a rerun resumes.
"""

from __future__ import annotations

import dataclasses
import itertools

from mcem_jax.config import ConfigError, load_runs, parse_value
from mcem_jax.experiment import Run
from mcem_jax.train import group_runs


def split_values(text: str) -> list[str]:
    """``"0.85,0.95"`` -> two items; commas inside ``[...]`` do not split."""
    items, depth, cur = [], 0, ""
    for ch in text:
        depth += ch == "["
        depth -= ch == "]"
        if ch == "," and depth == 0:
            items.append(cur)
            cur = ""
        else:
            cur += ch
    items.append(cur)
    return [i.strip() for i in items]


def parse_grid(items: list[str]) -> dict[str, list]:
    """``["algo.gamma=0.85,0.95", ...]`` -> ``{"algo.gamma": [0.85, 0.95], ...}``."""
    grid: dict[str, list] = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"--grid expects section.key=v1,v2,..., got {item!r}")
        path, text = (s.strip() for s in item.split("=", 1))
        if path.count(".") < 1 or not all(path.split(".")):
            raise ConfigError(f"--grid expects section.key=v1,v2,..., got {item!r}")
        if path in grid:
            raise ConfigError(f"--grid {path} is given twice")
        values = [v for v in split_values(text) if v != ""]
        if not values:
            raise ConfigError(f"--grid {path} has no values")
        grid[path] = [parse_value(v) for v in values]
    return grid


def points(grid: dict[str, list]) -> list[dict]:
    """The Cartesian product of the axes, in order (the last axis fastest)."""
    axes = list(grid)
    return [dict(zip(axes, combo)) for combo in itertools.product(*(grid[a] for a in axes))]


def _toml(value) -> str:
    if isinstance(value, str):
        return '"' + value.replace('"', '\\"') + '"'
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    return repr(value)


def point_label(point: dict) -> str:
    return ", ".join(f"{k.split('.')[-1]}={v}" for k, v in point.items())


def expand(config, grid: dict[str, list], overrides: list[str] = ()) -> list[tuple[dict, Run]]:
    """Every (point, run): each variant of ``config`` at each grid point, validated."""
    out = []
    for point in points(grid) or [{}]:
        sets = list(overrides) + [f"{k}={_toml(v)}" for k, v in point.items()]
        try:
            runs = load_runs(config, sets)
        except ConfigError as e:
            where = f" at grid point {point_label(point)}" if point else ""
            raise ConfigError(f"{e}{where}") from None
        for run in runs:
            label = f"{run.label} [{point_label(point)}]" if point else run.label
            out.append((point, dataclasses.replace(run, label=label)))
    return out


def count_programs(runs: list[Run]) -> int:
    return len(group_runs(runs))


MAX_CONCURRENT_ROLLOUTS = 2 ** 20


def chunk_size(chunk, run: Run, n_points: int) -> int:
    """Points per compiled call: ``chunk`` (a positive int), or for ``"auto"`` the most points
    whose rollouts (points x seeds x rollouts) stay within :data:`MAX_CONCURRENT_ROLLOUTS`."""
    if str(chunk) == "auto":
        per_point = run.seeds * max(getattr(run.config, "rollouts", 1), run.eval_rollouts)
        return max(1, min(n_points, MAX_CONCURRENT_ROLLOUTS // per_point))
    try:
        size = int(chunk)
    except (TypeError, ValueError):
        size = 0
    if size < 1 or str(size) != str(chunk).strip():
        raise ConfigError(f"--chunk must be 'auto' or a positive number of points, got {chunk!r}")
    return min(size, n_points)


def chunks(group: list, chunk, run_of=lambda x: x):
    """Split one program's points into pieces: ``[(piece, size)]``, every piece trained
    padded to ``size`` so all pieces share one compiled program."""
    if not group:
        return []
    size = chunk_size(chunk, run_of(group[0]), len(group))
    return [(group[i:i + size], size) for i in range(0, len(group), size)]
