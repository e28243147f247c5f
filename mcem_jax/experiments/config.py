"""Experiment configs: TOML -> validated :class:`~mcem_jax.training.run.Run` objects.

A config has four tables, every key optional, plus optional variants run side by side and
drawn on one plot::

    title = "..."
    [env]      name = a registered name | "brax:NAME" | "package.module:ENV"; the other keys
               are the environment's parameters (traced), and for brax ``backend``
    [policy]   name = "default" | a family ("linear", ...) | "package.module:POLICY";
               theta0 = [...] (a number is broadcast); the other keys: the family's options
    [algo]     name = a registered method | "package.module:METHOD"; normalize_obs = true
               (any method: observations normalised, mcem_jax.core.normalize); the other keys are
               that method's (each method declares them, with defaults and checks:
               mcem_jax.core.base)
    [train]    iterations, seeds, seed, eval_rollouts, eval_steps, on_nonfinite, prng,
               eval_randomized, env_steps (a budget of environment steps); and
               log ("none" | "tensorboard" | ...), progress_every and checkpoint_every
               (seconds), which change no number
    [variants.NAME]                            a partial config merged over the base;
               label = "..."                  its ``label`` names the curve

This module knows no method's keys: it reads ``[algo]`` through the registered
:class:`~mcem_jax.core.base.Method`. Import paths resolve with the config file's folder importable,
so ``my_env.py`` beside ``my.toml`` works from any working directory. Errors are
:class:`ConfigError` naming the field (``algo.gamma``), raised before anything is compiled.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import math
import sys
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from mcem_jax.core import randomize, scenarios
from mcem_jax.core.base import BuildContext, Method, NameError_, get_method, registered_methods
from mcem_jax.core.environment import Env, ParamError
from mcem_jax.experiments.registry import get_env, get_policy
from mcem_jax.training.driver import normalizing
from mcem_jax.training.flights import Flights
from mcem_jax.training.run import LOGS, ON_NONFINITE, PRNGS, Run, check_policy, make_run


class ConfigError(ValueError):
    """A config is malformed: unknown key, wrong type, value out of range."""


# field -> (kind, default). Kinds: int, float, str, floats (number or list of numbers), bool.
SCHEMA: dict[str, dict[str, tuple[str, Any]]] = {
    "train": {
        "iterations": ("int", 100),
        "seeds": ("int", 10),
        "seed": ("int", 0),
        "eval_rollouts": ("int", 10),
        "eval_steps": ("int", 100),
        "on_nonfinite": ("str", "error"),
        "prng": ("str", "hash"),     # or "threefry": JAX's default (mcem_jax/core/prng.py)
        # how a run is watched; they change no number (not in the store's fingerprint)
        "log": ("str", "none"),      # or "tensorboard": event files under OUT/tb/
        "progress_every": ("float", 30.0),   # seconds between progress lines off a terminal
        "checkpoint_every": ("float", 60.0), # seconds between checkpoints of `run`
        # evaluate on models drawn as [env.randomize] draws them (default: the nominal model)
        "eval_randomized": ("bool", False),
        # a budget of environment steps: each seed trains until it has used this many
        # (evaluation not counted), then holds its theta (mcem_jax/training/budget.py); 0: none
        "env_steps": ("int", 0),
    },
}
# keys whose default is the environment's own when it declares one (Env.episode_length)
ENV_DEFAULTS = {"train.eval_steps": "episode_length"}
TOP_LEVEL = {"title", "description", "env", "policy", "algo", "train", "variants", "landscape",
             "sweep", "from_env", "flights"}
# [flights] (mcem_jax/training/flights.py): where rollouts flown outside JAX are flown; they
# change no number (not in the store's fingerprint). workers None: env.workers, else 1.
FLIGHTS = {"backend": ("str", "local"), "workers": ("int", None), "address": ("str", None)}
# ``from_env``: written into a resolved config.toml, the keys whose values the environment gave
# (its episode length); read back, it is ignored
# [sweep] (read by `mcem-jax sweep`): grid = {"algo.gamma" = [0.85, 0.95], ...}, the axes
# the command line's --grid adds to (a --grid axis replaces the config's axis of that name).
SWEEP = {"grid"}
# [landscape] (read by `mcem-jax landscape`): J(theta) on a grid over two parameters, and the
# learning paths of runs from several starts. field -> (kind, default); None: must be given.
LANDSCAPE = {
    "params": ("ints", [0, 1]),       # which two entries of theta span the plane
    "x": ("floats", None),            # [lo, hi] of the first
    "y": ("floats", None),            # [lo, hi] of the second
    "grid": ("ints", [41, 41]),       # points along x and y
    "rollouts": ("int", 10),          # evaluation rollouts per grid point
    "steps": ("int", 0),              # steps per rollout (0: train.eval_steps)
    "starts": ("points", []),         # theta0 of each learning path ([] : policy.theta0 only)
}
CHOICES = {"train.on_nonfinite": ON_NONFINITE, "train.prng": PRNGS, "train.log": LOGS}


def _unknown(key: str, known, where: str) -> ConfigError:
    hint = difflib.get_close_matches(key, list(known), n=1)
    more = f" (did you mean '{hint[0]}'?)" if hint else ""
    return ConfigError(f"unknown key '{where}{key}'{more}; known: {sorted(known)}")


def _check_type(path: str, kind: str, value):
    def is_num(v):
        return isinstance(v, (int, float)) and not isinstance(v, bool)
    def finite(v):
        return not isinstance(v, float) or math.isfinite(v)
    ok = {
        "bool": isinstance(value, bool),
        "int": isinstance(value, int) and not isinstance(value, bool),
        "float": is_num(value),
        "str": isinstance(value, str),
        "floats": is_num(value) or (isinstance(value, list) and value and all(map(is_num, value))),
        "ints": isinstance(value, list) and value and all(
            isinstance(v, int) and not isinstance(v, bool) for v in value),
        "points": isinstance(value, list) and all(
            isinstance(p, list) and p and all(map(is_num, p)) for p in value),
    }[kind]
    if not ok:
        want = {"int": "an integer", "float": "a number", "str": "a string", "bool": "true or false",
                "floats": "a number or a non-empty list of numbers",
                "ints": "a non-empty list of integers",
                "points": "a list of lists of numbers"}[kind]
        raise ConfigError(f"{path} must be {want}, got {value!r} ({type(value).__name__})")
    if kind in ("float", "floats", "points") and not all(
            finite(v) for v in np.ravel(np.asarray(value, dtype=object))):
        raise ConfigError(f"{path} must be finite, got {value!r}")
    if kind == "int" and path == "train.seed" and not -2 ** 63 <= value < 2 ** 63:
        raise ConfigError(f"{path} must fit in 64 bits, got {value!r}")
    # sizes and counts become JAX's int32 (shapes, horizons, iteration numbers)
    if kind in ("int", "ints") and path != "train.seed" and not all(
            -2 ** 31 <= v < 2 ** 31 for v in (value if isinstance(value, list) else [value])):
        raise ConfigError(f"{path} must fit in 32 bits (at most {2 ** 31 - 1}), got {value!r}")
    if kind == "float":
        return float(value)
    if kind == "floats":
        return [float(v) for v in value] if isinstance(value, list) else float(value)
    if kind == "points":
        return [[float(v) for v in p] for p in value]
    return value


def parse_value(text: str):
    """A ``--set`` value: TOML syntax (``0.85``, ``[1, 2]``, ``true``), else a bare string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_overrides(raw: dict, overrides: list[str]) -> dict:
    """Apply ``section.key=value`` strings to a raw config dict."""
    raw = copy.deepcopy(raw)
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"--set expects section.key=value, got {item!r}")
        path, text = item.split("=", 1)
        parts = path.strip().split(".")
        if len(parts) < 2 or not all(parts):
            raise ConfigError(f"--set expects section.key=value, got {item!r}")
        node = raw
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ConfigError(f"--set {path}: '{p}' is not a table")
        node[parts[-1]] = parse_value(text.strip())
    return raw


def _deep_merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


@dataclasses.dataclass(frozen=True)
class Landscape:
    """The ``[landscape]`` table, validated against the policy's parameter count."""

    params: tuple[int, int]
    x: tuple[float, float]
    y: tuple[float, float]
    grid: tuple[int, int]
    rollouts: int
    steps: int
    starts: tuple[tuple[float, ...], ...]


def resolve_landscape(raw: dict, run: "Run") -> Landscape:
    """Validate ``raw['landscape']`` for ``run`` (its policy size and eval steps)."""
    table = raw.get("landscape")
    if not isinstance(table, dict):
        raise ConfigError("this command needs a [landscape] table with at least x = [lo, hi] and "
                          "y = [lo, hi] (the ranges of the two parameters)")
    for key in table:
        if key not in LANDSCAPE:
            raise _unknown(key, LANDSCAPE, "landscape.")
    v = {}
    for key, (kind, default) in LANDSCAPE.items():
        if key not in table and default is None:
            raise ConfigError(f"landscape.{key} is required ([lo, hi])")
        v[key] = _check_type(f"landscape.{key}", kind, table.get(key, default))
    d = run.policy.n_params
    if len(v["params"]) != 2 or len(set(v["params"])) != 2 or not all(0 <= i < d for i in v["params"]):
        raise ConfigError(f"landscape.params must be two different indices in 0..{d - 1}, "
                          f"got {v['params']!r}")
    for key in ("x", "y"):
        r = v[key]
        if not isinstance(r, list) or len(r) != 2 or not r[0] < r[1]:
            raise ConfigError(f"landscape.{key} must be [lo, hi] with lo < hi, got {r!r}")
    if len(v["grid"]) != 2 or min(v["grid"]) < 2:
        raise ConfigError(f"landscape.grid must be [nx, ny], each >= 2, got {v['grid']!r}")
    if v["rollouts"] < 1 or v["steps"] < 0:
        raise ConfigError("landscape.rollouts must be >= 1 and landscape.steps >= 0")
    for p in v["starts"]:
        if len(p) != d:
            raise ConfigError(f"landscape.starts: each start is a theta0 of {d} numbers, got {p!r}")
    return Landscape(tuple(v["params"]), tuple(v["x"]), tuple(v["y"]), tuple(v["grid"]),
                     v["rollouts"], v["steps"] or run.eval_steps,
                     tuple(tuple(p) for p in v["starts"]) or (tuple(run.theta0.tolist()),))


def resolve(raw: dict, name: str = "main", label: str | None = None) -> Run:
    """Validate a raw (variant-free) config table and build a :class:`Run`."""
    for key in raw:
        if key not in TOP_LEVEL - {"variants"} | {"label"}:
            raise _unknown(key, TOP_LEVEL - {"variants"}, "")
    for section in ("env", "policy", "algo", "train", "flights"):
        if not isinstance(raw.get(section, {}), dict):
            raise ConfigError(f"[{section}] must be a table, got {raw[section]!r}")
    train = _table("train", raw.get("train", {}), SCHEMA["train"])
    for path, choices in CHOICES.items():
        sec, key = path.split(".")
        if train[key] not in choices:
            raise ConfigError(f"{path} must be one of {list(choices)}, got {train[key]!r}")
    for key in ("progress_every", "checkpoint_every"):
        if not train[key] > 0:
            raise ConfigError(f"train.{key} must be > 0 seconds, got {train[key]!r}")

    env, env_params, env_resolved = resolve_env(dict(raw.get("env", {})))
    from_env = []
    for path, attr in ENV_DEFAULTS.items():
        key = path.split(".")[1]
        if key not in raw.get("train", {}) and getattr(env, attr, None) is not None:
            train[key] = getattr(env, attr)
            from_env.append(path)
    policy, policy_resolved = resolve_policy(dict(raw.get("policy", {})), env)
    try:
        check_policy(env, policy)
    except ValueError as e:
        raise ConfigError(f"policy.name: {e}") from None
    algo_name, method, values, algo_from_env = resolve_algo(dict(raw.get("algo", {})), env)
    from_env += [f"algo.{k}" for k in algo_from_env]
    env_params = shared_scenarios(method, values, env_params)
    flights = resolve_flights(raw)
    ctx = BuildContext(env=env, policy=policy, env_params=env_params, n_params=policy.n_params)
    try:
        config, hparams = method.build({k: v for k, v in values.items()
                                        if k not in SHARED_KEYS}, ctx)
        theta0 = policy_resolved["theta0"]
        run = make_run(env, policy, config, hparams, theta0=theta0, method=method,
                       name=name, label=label, resolved={}, flights=Flights(**flights), **train)
    except ConfigError:
        raise
    except ValueError as e:
        raise ConfigError(str(e)) from None
    policy_resolved["theta0"] = run.theta0.tolist()
    resolved = {"title": raw.get("title", ""), "env": env_resolved, "policy": policy_resolved,
                # an option left at None (a default only the method computes) is omitted
                "algo": {"name": algo_name, **{k: v for k, v in values.items() if v is not None}},
                "train": train,
                **({"flights": {k: v for k, v in flights.items() if v is not None}}
                   if "flights" in raw else {})}
    return dataclasses.replace(run, resolved=resolved, from_env=tuple(from_env))


def resolve_flights(raw: dict) -> dict:
    """``[flights]``'s keys, ``workers`` from ``env.workers`` (its older spelling) when not
    given; the two given differently is an error (``make_run`` checks the values)."""
    flights = _table("flights", raw.get("flights", {}), FLIGHTS)
    given = raw.get("env", {}).get("workers")
    if flights["workers"] is None:
        flights["workers"] = int(given) if given is not None else 1
    elif given is not None and int(given) != flights["workers"]:
        raise ConfigError(f"env.workers = {given} and flights.workers = {flights['workers']} "
                          "are one setting (env.workers its older spelling): give "
                          "flights.workers")
    return flights


def _table(section: str, table: dict, fields: dict) -> dict:
    for key in table:
        if key not in fields:
            raise _unknown(key, fields, f"{section}.")
    return {k: _check_type(f"{section}.{k}", kind, table[k]) if k in table else default
            for k, (kind, default) in fields.items()}


def resolve_env(table: dict) -> tuple[Env, Any, dict]:
    """``[env]`` -> ``(env, params, resolved table)``: the name, then its parameters."""
    name = table.pop("name", "synthetic")
    backend = table.pop("backend", None)
    drawn = table.pop("randomize", None)
    if not isinstance(name, str):
        raise ConfigError(f"env.name must be a string, got {name!r}")
    if backend is not None and not isinstance(backend, str):
        raise ConfigError(f"env.backend must be a string, got {backend!r}")
    try:
        env = get_env(name, backend)
    except NameError_ as e:
        raise ConfigError(str(e)) from None
    fields = env.params_type._fields
    for key in table:
        if key not in fields:
            known = list(fields) + (["backend"] if name.startswith("brax:") else [])
            raise _unknown(key, ["name", *known], "env.")
    try:
        params = env.make_params(**table)
    except (ParamError, ValueError, TypeError) as e:
        raise ConfigError(str(e) if isinstance(e, ParamError) else f"env: {e}") from None
    plain = {k: (np.asarray(v).tolist() if isinstance(v, np.ndarray) else v)
             for k, v in params._asdict().items()}
    if drawn is not None:               # models drawn per rollout (mcem_jax/core/randomize.py)
        try:
            params = randomize.parse(drawn, env, params)
        except randomize.RandomizeError as e:
            raise ConfigError(str(e)) from None
        plain["randomize"] = randomize.table(params)
    return env, params, {"name": name, **({"backend": backend} if backend else {}), **plain}


def resolve_policy(table: dict, env: Env):
    """``[policy]`` -> ``(policy, resolved table)`` (``theta0`` still as given)."""
    name = table.pop("name", "default")
    theta0 = table.pop("theta0", None)
    if not isinstance(name, str):
        raise ConfigError(f"policy.name must be a string, got {name!r}")
    try:
        policy = get_policy(env, name, **table)
    except NameError_ as e:
        raise ConfigError(str(e)) from None
    if theta0 is not None:
        theta0 = _check_type("policy.theta0", "floats", theta0)
        v = np.atleast_1d(np.asarray(theta0, np.float64))
        if v.shape not in ((1,), (policy.n_params,)):
            raise ConfigError(f"policy.theta0 must be a number or a list of {policy.n_params} "
                              f"numbers, got {theta0!r}")
    resolved = {"name": name, **table, "theta0": theta0}
    if name == "default":
        resolved.pop("name")
    return policy, resolved


def _foreign_defaults(method: Method) -> dict[str, list]:
    """Keys other registered methods declare (not ``method``), with their defaults."""
    out: dict[str, list] = {}
    for other in registered_methods().values():
        if other.name != method.name:
            for key, opt in other.options.items():
                if key not in method.options:
                    out.setdefault(key, []).append(opt.default)
    return out


def resolve_algo(table: dict, env: Env | None = None) -> tuple[str, Method, dict, list]:
    """``[algo]`` -> ``(name as given, method, values, keys the environment gave)``: every
    option of the method, typed and checked; an option with an ``env_default`` that ``env``
    declares defaults to that value.

    A key another method declares is accepted at that method's default (one config can hold
    several methods' variants) or when the method lists it in ``accepts``; set to anything else
    it is an error, as is a key no method knows."""
    name = table.pop("name", "mcem")
    normalize_obs = table.pop("normalize_obs", False)
    cvar = table.pop("cvar", None)
    if cvar is not None and (isinstance(cvar, bool) or not isinstance(cvar, (int, float))
                             or not 0 < cvar <= 1):
        raise ConfigError(f"algo.cvar must be a number in (0, 1] (the fraction of the worst "
                          f"scenarios learned from; 1: the mean), got {cvar!r}")
    if not isinstance(name, str):
        raise ConfigError(f"algo.name must be a string, got {name!r}")
    if not isinstance(normalize_obs, bool):
        raise ConfigError(f"algo.normalize_obs must be true or false, got {normalize_obs!r}")
    try:
        method = get_method(name)
    except NameError_ as e:
        raise ConfigError(str(e)) from None
    foreign = _foreign_defaults(method)
    values = {}
    for key, value in table.items():
        if key in method.options:
            continue
        if key in method.accepts:
            continue
        if key in foreign:
            if any(value == d for d in foreign[key]):
                continue
            raise ConfigError(f"algo.{key} does not apply to algo.name = {method.name!r} "
                              f"(its keys: {sorted(method.options)})")
        raise _unknown(key, ["name", *method.options], "algo.")
    from_env = []
    for key, opt in method.options.items():
        default = opt.default
        if opt.env_default and getattr(env, opt.env_default, None) is not None:
            default = getattr(env, opt.env_default)
            if key not in table:
                from_env.append(key)
        v = _check_type(f"algo.{key}", opt.kind, table[key]) if key in table else default
        if opt.choices is not None and v not in opt.choices:
            raise ConfigError(f"algo.{key} must be one of {list(opt.choices)}, got {v!r}")
        if opt.check is not None:
            try:
                opt.check(v)
            except ValueError as e:
                raise ConfigError(str(e)) from None
        values[key] = v
    if normalize_obs:                   # any method, on normalised observations (ARS V2)
        method = normalizing(method)
        values["normalize_obs"] = True
    if cvar is not None:                # any method that shares scenarios (core/scenarios.py)
        values["cvar"] = float(cvar)
    return name, method, values, from_env


SHARED_KEYS = ("normalize_obs", "cvar")     # [algo] keys every method takes, read here


def shared_scenarios(method: Method, values: dict, env_params):
    """``env_params`` with ``algo.cvar`` set on it (:mod:`mcem_jax.core.scenarios`), after
    checking that ``method`` can share ``env.randomize.scenarios`` and take the CVaR."""
    cvar = values.get("cvar")
    K = scenarios.count(env_params)
    if not K and cvar is None:
        return env_params
    what = "env.randomize.scenarios" if K else "algo.cvar"
    if method.scenarios is None:
        able = sorted(m.name for m in registered_methods().values() if m.scenarios)
        raise ConfigError(f"{what}: method {method.name!r} does not compare its rollouts on "
                          f"shared scenarios (methods that do: {', '.join(able)})")
    if method.scenarios == "candidates" and cvar is not None and not K:
        raise ConfigError("algo.cvar needs env.randomize.scenarios = K for a black-box method "
                          f"({method.name!r}): each candidate flies one model without them")
    m = values.get("rollouts")
    if method.scenarios == "groups" and K and m is not None and K > m // 2:
        raise ConfigError(f"env.randomize.scenarios = {K} is more than algo.rollouts // 2 = "
                          f"{m // 2}: each scenario's group needs two rollouts or more to "
                          "compare")
    if not randomize.is_randomized(env_params):
        env_params = randomize.Randomized(env_params, {})
    if cvar is not None:
        env_params = dataclasses.replace(env_params, cvar=np.float32(cvar))
    return env_params


def load_runs(source: str | Path | dict, overrides: list[str] = ()) -> list[Run]:
    """Read a config (path or dict) and return one :class:`Run` per variant (or one)."""
    return load_config(source, overrides)[0]


def load_landscape(source: str | Path | dict, overrides: list[str] = ()):
    """``(runs, Landscape)`` of a config with a ``[landscape]`` table."""
    runs, landscape = load_config(source, overrides)
    if landscape is None:
        resolve_landscape({}, runs[0])               # raises: the table is missing
    return runs, landscape


def load_config(source: str | Path | dict, overrides: list[str] = ()):
    """``(runs, landscape)``: one :class:`Run` per variant, and the validated
    ``[landscape]`` table (``None`` without one; a typo there fails every command)."""
    raw = _read(source)
    variants = raw.pop("variants", None)
    raw = apply_overrides(raw, list(overrides))
    runs_raw = {k: v for k, v in raw.items() if k not in ("landscape", "sweep")}
    if variants is not None and (not isinstance(variants, dict) or not variants):
        raise ConfigError("[variants] must hold at least one [variants.NAME] table")
    runs = [] if variants is not None else [resolve(runs_raw)]
    for name, table in (variants or {}).items():
        if not isinstance(table, dict):
            raise ConfigError(f"variants.{name} must be a table")
        table = dict(table)
        label = table.pop("label", name)
        if not isinstance(label, str):
            raise ConfigError(f"variants.{name}.label must be a string")
        for whole in ("landscape", "sweep"):
            if whole in table:
                raise ConfigError(f"variants.{name}: [{whole}] belongs to the whole config, "
                                  "not to a variant")
        try:
            merged = apply_overrides(_deep_merge(runs_raw, table), list(overrides))
            runs.append(resolve(merged, name=name, label=label))
        except ConfigError as e:
            raise ConfigError(f"variant '{name}': {e}") from None
    return runs, resolve_landscape(raw, runs[0]) if "landscape" in raw else None


def _read(source: str | Path | dict) -> dict:
    """The raw config table of a path or dict, its top-level keys checked."""
    if isinstance(source, dict):
        raw = copy.deepcopy(source)
    else:
        path = Path(source)
        if path.is_dir():
            raise ConfigError(f"{path} is a folder, not a config file")
        if not path.is_file():
            raise ConfigError(f"config file not found: {path}")
        try:
            raw = tomllib.loads(path.read_bytes().decode("utf-8"))
        except UnicodeDecodeError as e:
            raise ConfigError(f"{path}: not a UTF-8 text file ({e.reason} at byte "
                              f"{e.start})") from None
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{path}: not valid TOML: {e}") from None
        importable(path.resolve().parent)
        _files_beside(raw, path.resolve().parent)
    for key in raw:
        if key not in TOP_LEVEL:
            raise _unknown(key, TOP_LEVEL, "")
    return raw


def _files_beside(raw: dict, folder: Path) -> None:
    """A config's ``env.randomize.models = "FILE"`` (its own and its variants') names a file
    beside the config, whatever the working directory (a ``--set`` one is the shell's)."""
    tables = [raw] + [v for v in (raw.get("variants") or {}).values() if isinstance(v, dict)]
    for table in tables:
        env = table.get("env")
        drawn = env.get("randomize") if isinstance(env, dict) else None
        if isinstance(drawn, dict) and isinstance(drawn.get("models"), str):
            given = Path(drawn["models"])
            if not given.is_absolute():
                drawn["models"] = str(folder / given)


def importable(folder: Path) -> None:
    """Put a config's folder on ``sys.path`` (once), so its import paths find modules beside
    it from any working directory."""
    folder = str(folder)
    if folder not in sys.path:
        sys.path.insert(0, folder)


def load_sweep_grid(source: str | Path | dict) -> dict[str, list]:
    """The config's ``[sweep] grid`` table, ``{"section.key": [values...]}`` (``{}`` without one).
    The axes' values are validated with the points (:func:`mcem_jax.experiments.sweep.expand`)."""
    table = _read(source).get("sweep", {})
    if not isinstance(table, dict):
        raise ConfigError("[sweep] must be a table with grid = {\"section.key\" = [values]}")
    for key in table:
        if key not in SWEEP:
            raise _unknown(key, SWEEP, "sweep.")
    grid = table.get("grid", {})
    if not isinstance(grid, dict):
        raise ConfigError("sweep.grid must be a table of \"section.key\" = [values]")
    for path, values in grid.items():
        if path.count(".") < 1 or not all(path.split(".")):
            raise ConfigError(f"sweep.grid: axis {path!r} must be \"section.key\" (quoted)")
        if not isinstance(values, list) or not values:
            raise ConfigError(f"sweep.grid.\"{path}\" must be a non-empty list of values")
    return {path: list(values) for path, values in grid.items()}
