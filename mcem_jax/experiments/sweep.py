"""Sweeps: a grid over config values, times seeds, as the fewest compiled programs.

``--grid algo.gamma=0.85,0.95 --grid env.noise=0.003,0.01`` is the Cartesian
product of its axes, crossed with the config's variants. Every point is a
validated :class:`~mcem_jax.experiments.config.Run` (a bad axis or value is a
:class:`~mcem_jax.experiments.config.ConfigError` before anything compiles). Points that
differ only in traced values (``gamma``, ``delta``, ``sigma``, noise, wind,
``theta0``) share one compiled program, a ``vmap`` over points of the
``vmap`` over seeds (:func:`mcem_jax.training.loop.train_grouped`); axes that change
shapes or the algorithm split the sweep into separate programs. Finished
points go to the store (:mod:`mcem_jax.experiments.store`), so a rerun resumes.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
from pathlib import Path

import numpy as np

from mcem_jax.experiments.config import ConfigError, load_runs, parse_value
from mcem_jax.training.files import folder_lock, printable
from mcem_jax.training.loop import group_runs
from mcem_jax.training.run import Run, identity, plain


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


def labelled(run: Run, point: dict) -> str:
    """``run``'s label with its grid point (as :func:`expand` makes it; a pair built by hand
    has the run's own label)."""
    tag = f"[{point_label(point)}]" if point else ""
    return run.label if not tag or run.label.endswith(tag) else f"{run.label} {tag}"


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
            out.append((point, dataclasses.replace(run, label=labelled(run, point))))
    return out


def count_programs(runs: list[Run]) -> int:
    return len(group_runs(runs))


MAX_CONCURRENT_ROLLOUTS = 2 ** 20
MAX_PIECE_POINTS = 8      # "auto": the first piece (it times a point)
PIECE_SECONDS = 60.0      # "auto": the pieces after it take about this long each


def memory_points(run: Run) -> int:
    """The most points a piece holds: their rollouts (points x seeds x rollouts) within
    :data:`MAX_CONCURRENT_ROLLOUTS`."""
    per_point = run.seeds * max(getattr(run.config, "rollouts", 1), run.eval_rollouts)
    return max(1, MAX_CONCURRENT_ROLLOUTS // per_point)


def next_size(seconds_per_point: float, limit: int, left: int) -> int:
    """``--chunk auto`` after a piece: the points of about :data:`PIECE_SECONDS`, as a power
    of two (few sizes, so few programs to compile), within ``limit`` and the points ``left``
    (rounded up to a power of two, so the last piece pads rather than compiles anew)."""
    want = PIECE_SECONDS / max(seconds_per_point, 1e-9)
    size = 2 ** max(0, int(np.floor(np.log2(max(want, 1.0)))))
    left_pow2 = 2 ** int(np.ceil(np.log2(max(left, 1))))
    limit_pow2 = 2 ** int(np.floor(np.log2(max(limit, 1))))
    return int(max(1, min(size, limit_pow2, left_pow2)))


def chunk_size(chunk, run: Run, n_points: int) -> int:
    """Points per compiled call: ``chunk`` (a positive int), or for ``"auto"`` the first
    piece's: at most :data:`MAX_PIECE_POINTS` and :func:`memory_points`; the sweep then sizes
    the next pieces by the time a point took (:func:`next_size`). Each piece is stored when
    done."""
    if str(chunk) == "auto":
        return max(1, min(n_points, MAX_PIECE_POINTS, memory_points(run)))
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


# ---------------------------------------------------------------------------------------------
# Running a sweep: the store, pieces, several processes, and the exports

class AutoPieces:
    """``--chunk auto``'s pieces, ``(program, piece, size)``: the first of each program at
    :func:`chunk_size`, the next ones sized by the time a point of the last piece took in
    steady state (:meth:`took`; its first iteration, which compiles, left out). Every process
    of a multi-process sweep takes process 0's size."""

    def __init__(self, groups, chunk):
        self.groups, self.chunk, self._last = groups, chunk, None

    def took(self, points: int, seconds: float, first_iteration_s: float,
             iterations: int) -> None:
        steady = max(seconds - first_iteration_s, 0.0) * iterations / max(iterations - 1, 1)
        self._last = steady / max(points, 1)

    def __iter__(self):
        from mcem_jax.training.program import same_on_every_process

        for n, group in enumerate(self.groups, 1):
            run = group[0][2]
            size, i = chunk_size(self.chunk, run, len(group)), 0
            while i < len(group):
                piece = group[i:i + size]
                self._last = None
                yield n, piece, size
                i += len(piece)
                if self._last is not None and i < len(group):
                    size = same_on_every_process(
                        next_size(self._last, memory_points(run), len(group) - i))


@dataclasses.dataclass
class SweepResult:
    """A finished sweep: every ``(key, point, run)`` in grid order, the stored rows by key
    (``row["result"]`` as :func:`mcem_jax.training.loop.train`'s arrays), and what this call did."""

    out: Path
    name: str
    axes: list
    grid: dict
    keyed: list
    rows: dict
    trained: int
    programs: int

    def points(self):
        """``(row, point, run)`` of every point that is in the store."""
        return [(self.rows[k], p, run) for k, p, run in self.keyed if k in self.rows]


def point_key(run: Run) -> str:
    """The store's fingerprint of a run: its resolved config, name and the package version
    (two points that resolve alike are one run, trained once)."""
    from mcem_jax._version import __version__
    from mcem_jax.experiments.store import fingerprint

    return fingerprint({"name": run.name, **plain(identity(run.resolved))}, __version__)


def run_sweep(config, grid: dict | None = None, overrides=(), *, out, chunk="auto",
              devices=None, progress: bool = True, log=print) -> SweepResult:
    """Every variant of ``config`` (a path or dict) at every point of ``grid`` (``{}``: the
    config's own ``[sweep] grid``; a given axis replaces the config's of that name), trained
    as the fewest compiled programs and stored in ``out/sweep.sqlite`` (a rerun resumes)."""
    from mcem_jax.experiments.config import load_sweep_grid

    axes = {**load_sweep_grid(config), **(grid or {})}
    pairs = expand(config, axes, list(overrides))
    name = printable(Path(config).stem) if not isinstance(config, dict) else "sweep"
    return sweep_runs(pairs, out=out, name=name, grid=axes, chunk=chunk, devices=devices,
                      progress=progress, log=log)


def sweep_runs(pairs: list[tuple[dict, Run]], *, out, name: str = "sweep",
               grid: dict | None = None, chunk="auto", devices=None, progress: bool = True,
               log=print) -> SweepResult:
    """The sweep of ``(point, run)`` pairs built by hand (``make_run``) or by :func:`expand`:
    what is not in ``out/sweep.sqlite`` yet is trained, piece by piece, each piece stored when
    done. With several processes (``jax.distributed``) every process trains, process 0 writes.
    With the runs' ``train.log = "tensorboard"``, each stored piece's points
    are written as event files under ``out/tb/POINT/`` (:mod:`mcem_jax.experiments.tracking`)."""
    import time

    import jax
    from tqdm.auto import tqdm

    from mcem_jax.experiments.store import Store
    from mcem_jax.experiments.tracking import tracker
    from mcem_jax.training.checkpoint import Checkpoints
    from mcem_jax.training.distributed import is_main
    from mcem_jax.training.loop import checkpoint_name, padded, train_batch

    if not pairs:
        raise ConfigError("the sweep has no points")
    chunk_size(chunk, pairs[0][1], 1)                       # a bad chunk fails here
    out = Path(out)
    grid = grid if grid is not None else {a: sorted({json_value(p[a]) for p, _ in pairs})
                                          for a in pairs[0][0]}
    main = is_main()
    keyed = [(point_key(run), point, run) for point, run in pairs]
    lock = (folder_lock(out / "sweep.lock", log, "another sweep") if main
            else contextlib.nullcontext())
    with lock, Store(out / "sweep.sqlite") if main else _NoStore() as store:
        seen, todo = set(), []
        for k in keyed:                     # one training per distinct key
            if k[0] not in seen and not store.has(k[0]):
                todo.append(k)
            seen.add(k[0])
        todo = _agree(todo, keyed)
        n_grid = max(1, len({json_value(p) for _, p, _ in keyed}))
        groups = [[todo[i] for i in idx] for idx in group_runs([run for _, _, run in todo])]
        auto = str(chunk) == "auto"
        pieces = [] if auto else [(n, piece, size) for n, group in enumerate(groups, 1)
                                  for piece, size in chunks(group, chunk, lambda k: k[2])]
        distinct = len({k for k, _, _ in keyed})
        done_before = distinct - len(todo)
        same = len(keyed) - distinct
        if main:
            # a point that resolves as another does (a grid key its method does not read,
            # e.g. PoWER's gamma) is that point's training, stored once
            log(f"sweep {name}: {len(keyed)} points ({n_grid} grid point(s) x "
                f"{len(keyed) // n_grid} variant(s)), {keyed[0][2].seeds} seeds each, in "
                f"{count_programs([r for _, _, r in keyed])} compiled program(s) on "
                f"{len(devices) if devices is not None else 'all'} device(s); "
                + (f"{same} of them the same training as another point (a grid key their "
                   f"method does not read), so {distinct} to train; " if same else "")
                + f"{done_before} already in {out / 'sweep.sqlite'}, {len(todo)} to run in "
                + ("pieces of about a minute (--chunk auto)" if auto else
                   f"{len(pieces)} piece(s)"))
        t0 = time.perf_counter()
        tb = tracker(pairs[0][1].log, out) if main else None
        # a long point checkpoints as a run does (one process only: the others would not
        # resume with it)
        ckpt = (Checkpoints(out / "checkpoints", every=pairs[0][1].checkpoint_every)
                if jax.process_count() == 1 else None)
        bar = tqdm(total=len(todo), desc="points", unit="pt",
                   disable=None if (main and progress) else True)
        order = AutoPieces(groups, chunk) if auto else None
        for n, piece, size in (order if auto else pieces):
            t_piece = time.perf_counter()
            piece_runs = [run for _, _, run in piece]
            results = train_batch(piece_runs, progress=main and progress,
                                  devices=devices, pad_to=size, checkpoint=ckpt)
            store.put_many([(key, name, run.name, point, plain(run.resolved), res)
                            for (key, point, run), res in zip(piece, results)])
            if ckpt is not None:
                ckpt.forget(checkpoint_name(padded(piece_runs, size)))
            if tb is not None:
                for (key, point, run), res in zip(piece, results):
                    where = (point_label(point) or "point",)
                    tb.result(run, res, where)
                    tb.point(run, point, res, where)
            bar.update(len(piece))
            took = time.perf_counter() - t_piece
            if order is not None:
                order.took(len(piece), took, results[0]["first_iteration_s"],
                           piece[0][2].iterations)
            if main:
                bar.write(f"program {n}/{len(groups)}: {len(piece)} point(s) in "
                          f"{took:.1f} s (first iteration, compile included: "
                          f"{results[0]['first_iteration_s']:.1f} s); stored")
        bar.close()
        if tb is not None:
            tb.close()
        if todo and main:
            log(f"trained {len(todo)} point(s) in {time.perf_counter() - t0:.1f} s, "
                f"{len(groups)} program(s) compiled (or read from the compilation cache)")
        rows = {r["key"]: r for r in store.rows(name)} if main else {}
    return SweepResult(out=out, name=name, axes=list(grid), grid=grid, keyed=keyed, rows=rows,
                       trained=len(todo), programs=len(groups))


def json_value(value) -> str:
    import json

    return json.dumps(value, sort_keys=True)


class _NoStore:
    """What a process other than 0 holds instead of the store: it writes nothing."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return None

    def has(self, key: str) -> bool:
        return False

    def put_many(self, rows) -> None:
        return None

    def rows(self, name=None):
        return []


def _agree(todo, keyed):
    """With several processes, every process trains what process 0's store lacks."""
    import jax
    import numpy as np

    if jax.process_count() == 1:
        return todo
    from jax.experimental import multihost_utils

    keys = {k[0] for k in todo}
    first = {}
    for k in keyed:
        first.setdefault(k[0], k)
    order = list(first.values())
    mask = np.array([k[0] in keys for k in order], np.int32)
    mask = np.asarray(multihost_utils.broadcast_one_to_all(mask))
    return [k for k, m in zip(order, mask) if m]


MAX_PANELS, MAX_CURVES = 8, 8      # curves.png of a large grid: a sample, said so


def _even(values: list, n: int) -> list:
    """At most ``n`` of ``values``, evenly spaced, the first and the last among them."""
    if len(values) <= n:
        return list(values)
    return [values[i] for i in np.unique(np.linspace(0, len(values) - 1, n).round().astype(int))]


def capped(items, panel_axis):
    """``items`` (``(point, result)``) as ``curves.png`` draws them: at most
    :data:`MAX_PANELS` values of ``panel_axis`` and :data:`MAX_CURVES` curves a panel."""
    values = list(dict.fromkeys(p.get(panel_axis) for p, _ in items)) if panel_axis else [None]
    out = []
    for v in _even(values, MAX_PANELS):
        out += _even([it for it in items if panel_axis is None or it[0].get(panel_axis) == v],
                     MAX_CURVES)
    return out


def export(result: SweepResult, log=print) -> list[str]:
    """``points.csv`` (one row per point), ``metrics.csv`` (every iteration), ``heatmap.png``
    and ``curves.png`` in ``result.out``; returns the names written."""
    import csv

    from mcem_jax.experiments.records import header, result_rows
    from mcem_jax.training.files import atomic

    done = result.points()
    axes, grid, out = result.axes, result.grid, result.out
    with atomic(out / "points.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["variant", *axes, "seeds", "final_return_mean", "final_return_sd",
                    "rollouts", "key"])
        for row, point, run in done:
            y = row["result"]["eval_return"][:, -1]
            w.writerow([run.name, *[point[a] for a in axes], len(y), f"{y.mean():.6g}",
                        f"{y.std():.6g}", int(row["result"]["rollouts"][:, -1].mean()), row["key"]])
            log(f"{labelled(run, point):<44s} return {y.mean():9.3f} +- {y.std():.3f}")
    with atomic(out / "metrics.csv", "w", newline="") as f:
        # the schema of mcem_jax.experiments.records, the axes after the variant (no per-update columns:
        # the store keeps the curves, not each update's sigma and step)
        w = csv.writer(f)
        d = done[0][0]["result"]["theta"].shape[-1] if done else 0
        w.writerow(header(d, axes, per_update=False))
        for row, point, run in done:
            w.writerows(result_rows(run.name, run.seed, row["result"],
                                    [point[a] for a in axes], per_update=False))
    written = ["sweep.sqlite", "points.csv", "metrics.csv"]
    # a list value of an axis ([lo, hi] of a distribution) as a tuple: the plots group by value
    done = [(row, {a: tuple(v) if isinstance(v, list) else v for a, v in point.items()}, run)
            for row, point, run in done]
    if done:
        from mcem_jax.experiments.plots import heatmap, sweep_curves

        # the two axes with the most values span the map; the other axes (and variants) panel it
        multi = sorted((a for a in axes if len(grid[a]) > 1), key=lambda a: -len(grid[a]))
        x_axis = multi[0] if multi else None
        y_axis = multi[1] if len(multi) > 1 else None
        multi_variant = len({run.name for _, _, run in done}) > 1
        panel_axes = ["variant"] * multi_variant + [
            a for a in axes if a not in (x_axis, y_axis) and len(grid[a]) > 1]
        if x_axis:
            cells = [({**point, "variant": run.name}, row["result"]["eval_return"][:, -1])
                     for row, point, run in done]
            heatmap(cells, x_axis, y_axis, out / "heatmap.png", title=f"sweep {result.name}",
                    panel_axes=panel_axes)
            written.append("heatmap.png")
        elif (out / "heatmap.png").exists():
            (out / "heatmap.png").unlink()     # an earlier grid's map, not this sweep's
        items = [({**({"variant": run.name} if multi_variant else {}), **point},
                  row["result"]) for row, point, run in done]
        shown = capped(items, x_axis)
        title = f"sweep {result.name}: mean and sd over seeds"
        if len(shown) < len(items):
            log(f"curves.png shows {len(shown)} of the {len(items)} points' curves (at most "
                f"{MAX_PANELS} panels of {MAX_CURVES} curves, evenly spaced); points.csv and "
                "metrics.csv hold them all")
            title += f" ({len(shown)} of {len(items)} points)"
        sweep_curves(shown, x_axis, out / "curves.png", title=title)
        written.append("curves.png")
    return written
