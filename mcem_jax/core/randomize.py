"""Models drawn per rollout (domain randomisation): an environment's traced parameters, some
of them drawn from distributions, each rollout its own model.

A config's ``[env.randomize]`` table gives, per parameter, one distribution as an inline table:

    wind_north = { uniform = [-5.0, 5.0] }                     # lo + (hi - lo) U
    body_mass = { normal = [1.8, 0.1], bounds = [1.5, 2.1] }   # N(mu, sd^2) cut to the bounds
    R_m = { loguniform = [1.8, 2.6] }                          # exp(U(log lo, log hi))
    counts = { choice = [32.0, 64.0] }                         # one of the values, alike
    models = "winds.csv"        # one row of a table of models, alike (its columns together)

A table of models (a CSV file with a header of parameter names, a TOML file with ``[models]``
lists or a ``[grid]`` of axes: :func:`read_models`) is also what ``mcem-jax test RUN --models
FILE`` flies the learned controllers on (:mod:`mcem_jax.experiments.testset`).

The environment's parameters become a :class:`Randomized` pytree: the nominal parameters and
the distributions, whose numbers are traced (a sweep over a bound is one compiled program)
and whose kinds are static. The rollout loop (:mod:`mcem_jax.core.rollout`) draws rollout ``i``'s
model from ``model_key(keys[i])`` (a key the rollout's other draws never use, so the
nominal model's numbers are those of a run without randomisation), and ``ask``'s plan carries
the draws (``Plan.models``) for a simulator outside JAX to fly. An environment needs nothing
beyond its params NamedTuple.
"""

from __future__ import annotations

import csv
import dataclasses
import itertools
import math
import tomllib
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

KINDS = ("uniform", "normal", "loguniform", "choice")
# the tag folded into a rollout's key for its model (any constant the other draws never use)
MODEL_TAG = 0x6D6F6465   # "mode"
ROWS_TAG = 0x726F7773    # "rows": the key of the row of a table of models


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Dist:
    """One parameter's distribution: ``kind`` static, its numbers traced (``a``, ``b``: the
    two numbers of the kind, or for ``choice`` ``a`` the values; ``lo``, ``hi``: a normal's
    bounds)."""

    a: Any
    b: Any = 0.0
    lo: Any = -math.inf
    hi: Any = math.inf
    kind: str = dataclasses.field(default="uniform", metadata=dict(static=True))

    def sample(self, key, dtype):
        """One draw (thesis-free: the sim-to-real practice of domain randomisation)."""
        a, b = jnp.asarray(self.a, dtype), jnp.asarray(self.b, dtype)
        if self.kind == "uniform":
            return a + (b - a) * jax.random.uniform(key, (), dtype)
        if self.kind == "loguniform":
            return jnp.exp(jnp.log(a) + (jnp.log(b) - jnp.log(a))
                           * jax.random.uniform(key, (), dtype))
        if self.kind == "normal":
            lo = (jnp.asarray(self.lo, dtype) - a) / b
            hi = (jnp.asarray(self.hi, dtype) - a) / b
            return a + b * jax.random.truncated_normal(key, lo, hi, (), dtype)
        if self.kind == "choice":
            return a[jax.random.randint(key, (), 0, a.shape[0])]
        raise ValueError(f"distribution must be one of {KINDS}, got {self.kind!r}")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Randomized:
    """An environment's parameters with some drawn per rollout: ``nominal`` (the params
    NamedTuple), ``dists`` (field name -> :class:`Dist`) and ``rows`` (field name -> ``(k,)``
    values: a table of ``k`` models, one row drawn per rollout, its fields together); and how
    rollouts share them (``scenarios``, ``fixed``, ``seed``, ``cvar``:
    :mod:`mcem_jax.core.scenarios`)."""

    nominal: Any
    dists: dict
    rows: dict = dataclasses.field(default_factory=dict)
    # shared scenarios (mcem_jax.core.scenarios): K models with their noise per iteration
    # (0: a model per rollout), kept for the whole run (``fixed``, drawn from ``seed``); the
    # objective's CVaR level over them (1: the mean)
    scenarios: int = dataclasses.field(default=0, metadata=dict(static=True))
    fixed: bool = dataclasses.field(default=False, metadata=dict(static=True))
    seed: Any = 0
    cvar: Any = None


def is_randomized(params) -> bool:
    return isinstance(params, Randomized)


def nominal(params):
    """The nominal model of ``params`` (``params`` itself when nothing is randomised)."""
    return params.nominal if isinstance(params, Randomized) else params


def model_key(key):
    """The key of a rollout's model, from the rollout's key."""
    return jax.random.fold_in(key, MODEL_TAG)


def draw(key, params):
    """One model: the nominal parameters with each randomised field drawn from its
    distribution (field ``j`` of the sorted names with ``fold_in(key, j)``), and the fields
    of ``rows`` from one row, alike (``randint(fold_in(key, ROWS_TAG), 0, k)``)."""
    if not isinstance(params, Randomized):
        return params
    values = {}
    if params.rows:
        k = next(iter(params.rows.values())).shape[0]
        row = jax.random.randint(jax.random.fold_in(key, ROWS_TAG), (), 0, k)
        for name, column in params.rows.items():
            like = jnp.asarray(getattr(params.nominal, name))
            values[name] = jnp.asarray(column)[row].astype(like.dtype)
    for j, name in enumerate(sorted(params.dists)):
        like = jnp.asarray(getattr(params.nominal, name))
        value = params.dists[name].sample(jax.random.fold_in(key, j),
                                          jnp.result_type(like.dtype, float))
        values[name] = value.astype(like.dtype)      # an integer or boolean field stays one
    return params.nominal._replace(**values)


def models(keys, params):
    """The models of the rollouts with these ``keys`` (``(m,)``), stacked, as the rollout
    loop draws them; ``None`` when nothing is randomised (a plan's ``models``)."""
    if not isinstance(params, Randomized):
        return None
    return jax.vmap(lambda k: draw(model_key(k), params))(keys)


def kinds(params) -> tuple:
    """The static part: ``((field, kind), ...)`` (a table of models: ``(field, "rows k")``),
    or ``()`` (runs batch together only with the same kinds)."""
    if not isinstance(params, Randomized):
        return ()
    rows = tuple((name, f"rows {np.shape(v)[0]}") for name, v in sorted(params.rows.items()))
    shared = ((("scenarios", f"{params.scenarios}{' fixed' if params.fixed else ''}"),)
              if params.scenarios else ())
    return (tuple((name, params.dists[name].kind) for name in sorted(params.dists)) + rows
            + shared)


# ---------------------------------------------------------------------------------------------
# From a config table


F32_MAX = float(np.finfo(np.float32).max)


class RandomizeError(ValueError):
    """A bad ``[env.randomize]`` entry (the message names it)."""


def _numbers(path: str, value, n: int | None, booleans: bool = False) -> list[float]:
    """``value`` as floats: a list of ``n`` (``None``: any, not none) finite numbers, and
    with ``booleans`` true/false among them (as 1/0)."""
    ok = (isinstance(value, list) and (n is None or len(value) == n) and value
          and all(isinstance(v, (int, float)) and (booleans or not isinstance(v, bool))
                  and math.isfinite(v) for v in value))
    if not ok:
        want = f"a list of {n} finite numbers" if n else "a non-empty list of finite numbers"
        raise RandomizeError(f"{path} must be {want}, got {value!r}")
    big = [v for v in value if abs(v) > F32_MAX]
    if big:                              # the models are drawn and flown in float32
        raise RandomizeError(f"{path}: {big[0]:g} does not fit in float32 (|x| <= "
                             f"{F32_MAX:.4g}), in which models are drawn and flown")
    return [float(v) for v in value]


def parse(table: dict, env, nominal_params) -> Randomized:
    """``[env.randomize]`` -> :class:`Randomized` over ``nominal_params``. One error line per
    bad entry: an unknown parameter or one that is not traced, an unknown or malformed
    distribution, an empty or reversed range, a range outside the parameter's valid range
    (``env.check_params`` at its ends), a distribution an integer or boolean field cannot
    take."""
    if not isinstance(table, dict):
        raise RandomizeError(f"env.randomize must be a table of parameters, got {table!r}")
    fields = env.params_type._fields
    layout = {k: table[k] for k in LAYOUT if k in table and k not in fields}
    if env.external is not None:
        if "scenarios" in layout:
            raise RandomizeError(f"env.randomize.scenarios: environment '{env.name}' runs "
                                 "outside JAX without model support: shared scenarios need its "
                                 "models and noise drawn in JAX")
        raise RandomizeError(f"env.randomize: environment '{env.name}' runs outside JAX; its "
                             "parameters are not traced, so they cannot be drawn per rollout")
    shared = _layout(layout)
    table = {k: v for k, v in table.items() if k not in layout}
    dists, rows = {}, {}
    if "models" in table and "models" not in fields:     # a table of models, one row each
        rows = read_models(table["models"], env, nominal_params, what="env.randomize.models")
    for name, spec in table.items():
        path = f"env.randomize.{name}"
        if rows and name == "models":
            continue
        if name in rows:
            raise RandomizeError(f"{path}: drawn both from a distribution and from "
                                 "env.randomize.models; give it one of them")
        if name not in fields:
            hint = (" (a brax environment keeps its parameters to itself: none is traced)"
                    if env.name.startswith("brax:") else f"; known: {list(fields)}")
            raise RandomizeError(f"{path}: environment '{env.name}' has no parameter "
                                 f"{name!r}{hint}")
        if not isinstance(spec, dict):
            raise RandomizeError(f"{path} must be an inline table such as "
                                 f"{{ uniform = [lo, hi] }}, got {spec!r}")
        given = [k for k in spec if k in KINDS]
        extra = sorted(set(spec) - set(KINDS) - {"bounds"})
        if len(given) != 1 or extra:
            raise RandomizeError(f"{path} must give one of {list(KINDS)} (and bounds for "
                                 f"normal), got keys {sorted(spec)}")
        kind = given[0]
        default = getattr(nominal_params, name)
        if isinstance(default, bool) and kind != "choice":
            raise RandomizeError(f"{path}: a boolean parameter takes choice = [false, true] "
                                 f"only, not {kind}")
        if isinstance(default, int) and not isinstance(default, bool) and kind != "choice":
            raise RandomizeError(f"{path}: an integer parameter takes choice = [...] of "
                                 f"integers only, not {kind}")
        if np.ndim(default) != 0:
            raise RandomizeError(f"{path}: only scalar parameters can be drawn, "
                                 f"{name!r} has shape {np.shape(default)}")
        if kind == "choice":
            raw = spec["choice"]
            if isinstance(default, bool):
                if not (isinstance(raw, list) and raw and all(isinstance(v, bool) for v in raw)):
                    raise RandomizeError(f"{path}.choice must be a list of true/false, got "
                                         f"{raw!r}")
                values = [float(v) for v in raw]
            elif isinstance(default, int):
                if not (isinstance(raw, list) and raw and all(
                        isinstance(v, int) and not isinstance(v, bool) for v in raw)):
                    raise RandomizeError(f"{path}.choice must be a list of integers, got "
                                         f"{raw!r}")
                values = [float(v) for v in raw]
            else:
                values = _numbers(f"{path}.choice", raw, None)
            ends = [min(values), max(values)]
            dist = Dist(np.asarray(values), kind="choice")
        else:
            a, b = _numbers(f"{path}.{kind}", spec[kind], 2)
            if kind == "normal":
                if "bounds" not in spec:
                    raise RandomizeError(f"{path}: a normal needs bounds = [lo, hi] (a model "
                                         "outside them may be no model at all)")
                lo, hi = _numbers(f"{path}.bounds", spec["bounds"], 2)
                if b <= 0:
                    raise RandomizeError(f"{path}.normal: the std must be > 0, got {b}")
                if not lo < hi:
                    raise RandomizeError(f"{path}.bounds must be [lo, hi] with lo < hi, got "
                                         f"{[lo, hi]}")
                ends, dist = [lo, hi], Dist(a, b, lo, hi, kind="normal")
            else:
                if "bounds" in spec:
                    raise RandomizeError(f"{path}: bounds apply to normal only")
                if not a < b:
                    raise RandomizeError(f"{path}.{kind} must be [lo, hi] with lo < hi, got "
                                         f"{[a, b]}")
                if kind == "loguniform" and a <= 0:
                    raise RandomizeError(f"{path}.loguniform needs lo > 0, got {a}")
                ends, dist = [a, b], Dist(a, b, kind=kind)
        for end in ends:
            value = bool(end) if isinstance(default, bool) else (
                int(end) if isinstance(default, int) else end)
            try:
                env.check_params(nominal_params._replace(**{name: value}))
            except ValueError as e:
                raise RandomizeError(f"{path} reaches {end:g}, outside the parameter's valid "
                                     f"range ({e})") from None
        dists[name] = dist
    return Randomized(nominal_params, dists, rows, **shared)


# the [env.randomize] keys that say how rollouts share models, not which parameter is drawn
LAYOUT = ("scenarios", "fixed", "seed")


def _layout(table: dict) -> dict:
    """``scenarios``, ``fixed`` and ``seed`` checked: ``Randomized``'s fields."""
    k = table.get("scenarios", 0)
    if "scenarios" in table and (isinstance(k, bool) or not isinstance(k, int) or k < 1):
        raise RandomizeError(f"env.randomize.scenarios must be an integer >= 1 (the models "
                             f"each iteration's rollouts share), got {k!r}")
    fixed = table.get("fixed", False)
    if not isinstance(fixed, bool):
        raise RandomizeError(f"env.randomize.fixed must be true or false, got {fixed!r}")
    if fixed and not k:
        raise RandomizeError("env.randomize.fixed needs env.randomize.scenarios = K (the K "
                             "models to keep for the whole run)")
    seed = table.get("seed", 0)
    if "seed" in table and not fixed:
        raise RandomizeError("env.randomize.seed draws the fixed scenarios: it needs "
                             "env.randomize.fixed = true")
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2 ** 31:
        raise RandomizeError(f"env.randomize.seed must be an integer in 0..2^31-1, got "
                             f"{seed!r}")
    return dict(scenarios=k, fixed=fixed, seed=np.int32(seed))


def table(params) -> dict:
    """A :class:`Randomized`'s distributions as a config table (``config.toml``)."""
    out = {}
    for name in sorted(params.dists):
        d = params.dists[name]
        if d.kind == "choice":
            out[name] = {"choice": np.asarray(d.a).tolist()}
        elif d.kind == "normal":
            out[name] = {"normal": [float(d.a), float(d.b)], "bounds": [float(d.lo), float(d.hi)]}
        else:
            out[name] = {d.kind: [float(d.a), float(d.b)]}
    if params.rows:
        out["models"] = {name: np.asarray(v).tolist() for name, v in params.rows.items()}
    if params.scenarios:
        out["scenarios"] = params.scenarios
    if params.fixed:
        out.update(fixed=True, seed=int(params.seed))
    return out


# ---------------------------------------------------------------------------------------------
# Tables of models (a test set, or env.randomize.models)


def read_models(source, env, nominal_params, what: str = "--models") -> dict[str, np.ndarray]:
    """A table of models: ``{field: (k,) values}``, one column per parameter given. ``source``
    is a file, or a table as a TOML file's content:

    - ``.csv``: a header of parameter names, then one model per row;
    - ``.toml``: ``[models]`` (parameter = list, all of one length: model ``i`` is entry ``i``
      of each) or ``[grid]`` (parameter = list: every combination, the first parameter
      slowest);
    - a dict: a ``[models]`` table itself, or ``{"models": ...}`` / ``{"grid": ...}``.

    Every model is checked as the environment checks its parameters; one
    :class:`RandomizeError` line names the file, the column or the model that is wrong."""
    if env.external is not None:
        raise RandomizeError(f"{what}: environment '{env.name}' runs outside JAX; its "
                             "parameters are not traced, so it cannot fly a table of models")
    where = what
    if isinstance(source, (str, Path)):
        path = Path(source)
        where = f"{what} {path}"
        if path.is_dir():
            raise RandomizeError(f"{where} is a folder: give a file of models (.csv or .toml)")
        if not path.is_file():
            raise RandomizeError(f"{where}: no such file (looked for {path.absolute()}; a path "
                                 "given with --set is relative to the working directory, one "
                                 "in a config to the config's folder)")
        try:
            text = path.read_text(encoding="utf-8-sig")      # a spreadsheet's BOM is no name
        except (OSError, UnicodeDecodeError) as e:
            raise RandomizeError(f"{where}: cannot be read ({e})") from None
        if path.suffix == ".csv":
            raw = _csv_columns(text, where)
        elif path.suffix == ".toml":
            try:
                source = tomllib.loads(text)
            except tomllib.TOMLDecodeError as e:
                raise RandomizeError(f"{where}: not valid TOML: {e}") from None
        else:
            raise RandomizeError(f"{where}: a table of models is a .csv or a .toml file")
    if isinstance(source, dict):
        raw = _toml_columns(source, where)
    elif not isinstance(source, (str, Path)):
        raise RandomizeError(f"{where} must be a file (.csv or .toml) or a table of "
                             f"parameter = [values], got {source!r}")
    fields = env.params_type._fields
    columns = {}
    for name, values in raw.items():
        if name not in fields:
            raise RandomizeError(f"{where}: environment '{env.name}' has no parameter {name!r}; "
                                 f"known: {list(fields)}")
        default = getattr(nominal_params, name)
        if np.ndim(default) != 0:
            raise RandomizeError(f"{where}: only scalar parameters can be listed, {name!r} "
                                 f"has shape {np.shape(default)}")
        if isinstance(default, (bool, int)) and any(v != round(v) for v in values):
            raise RandomizeError(f"{where}: {name!r} is an integer or boolean parameter, its "
                                 "values must be whole numbers")
        if isinstance(default, bool) and any(v not in (0.0, 1.0) for v in values):
            raise RandomizeError(f"{where}: {name!r} is a boolean parameter, its values must "
                                 "be true/false (1/0)")
        columns[name] = np.asarray(values, np.float64)
    if not columns:
        raise RandomizeError(f"{where}: no parameters given")
    for i in range(len(next(iter(columns.values())))):
        row = {}
        for name, column in columns.items():
            default = getattr(nominal_params, name)
            row[name] = (bool(column[i]) if isinstance(default, bool) else
                         int(column[i]) if isinstance(default, int) else float(column[i]))
        try:
            env.check_params(nominal_params._replace(**row))
        except ValueError as e:
            raise RandomizeError(f"{where}: model {i} ({row}) is outside the parameters' "
                                 f"valid range ({e})") from None
    return columns


def _toml_columns(table: dict, where: str) -> dict[str, list[float]]:
    if set(table) in ({"models"}, {"grid"}):
        (kind, body), = table.items()
    else:
        kind, body = "models", table
    if not isinstance(body, dict) or not body:
        raise RandomizeError(f"{where}: [{kind}] must be a table of parameter = [values]")
    columns = {name: _numbers(f"{where}: {kind}.{name}", v, None, booleans=True)
               for name, v in body.items()}
    if kind == "grid":
        combos = list(itertools.product(*columns.values()))
        return {name: [c[j] for c in combos] for j, name in enumerate(columns)}
    lengths = {len(v) for v in columns.values()}
    if len(lengths) != 1:
        raise RandomizeError(f"{where}: the [models] lists must be of one length (model i is "
                             f"entry i of each), got lengths "
                             f"{ {n: len(v) for n, v in columns.items()} }")
    return columns


def _csv_columns(text: str, where: str) -> dict[str, list[float]]:
    rows = [r for r in csv.reader(line for line in text.splitlines()
                                  if line.strip() and not line.lstrip().startswith("#"))]
    if len(rows) < 2:
        raise RandomizeError(f"{where}: a header of parameter names and at least one model "
                             "are needed")
    header = [h.strip() for h in rows[0]]
    if len(set(header)) != len(header) or not all(header):
        raise RandomizeError(f"{where}: the header must name each parameter once, got {header}")
    columns = {name: [] for name in header}
    for line, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            raise RandomizeError(f"{where}: model row {line - 1} has {len(row)} values, the "
                                 f"header {len(header)}")
        for name, cell in zip(header, row):
            try:
                value = float(cell)
            except ValueError:
                value = math.nan
            if not math.isfinite(value):
                raise RandomizeError(f"{where}: model row {line - 1}, {name}: not a finite "
                                     f"number: {cell.strip()!r}")
            if abs(value) > F32_MAX:
                raise RandomizeError(f"{where}: model row {line - 1}, {name}: {value:g} does "
                                     f"not fit in float32 (|x| <= {F32_MAX:.4g}), in which "
                                     "models are flown")
            columns[name].append(value)
    return columns
