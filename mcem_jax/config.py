"""Experiment configs: TOML -> validated, resolved settings; static versus traced split.

A config has four tables, every key optional (defaults below), plus
optional variants that are run side by side and drawn on one plot::

    title = "..."
    [env]      name = "synthetic", then that environment's parameters (traced)
    [policy]   theta0 = [0.0, 0.0]             (a number is broadcast)
    [algo]     name = "mcem" | "power", rollouts, T_max, H, gamma, delta, sigma,
               elite | elite_frac, exploration, truncation,
               horizon = "auto" | "geometric" | "fixed"   (auto: the algorithm's own)
               weights = "auto" | "geometric" | "uniform"
               line_search = "off" | "sequential" | "batch", ls_rollouts, ls_max,
               ls_steps (0: T_max / H), reuse (best past rollouts kept),
               variance = "constant" | "schedule" | "adapt", sigma_decay, sigma_band
    [train]    iterations, seeds, seed, eval_rollouts, eval_steps,
               on_nonfinite = "error" | "drop"   (a NaN/inf from the environment)
    [variants.NAME]                            a partial config merged over the base;
               label = "..."                  its ``label`` names the curve

Errors are :class:`ConfigError` naming the field (``algo.gamma``), raised
before anything is compiled.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from mcem_jax.accel.line_search import MODES as LINE_SEARCH_MODES
from mcem_jax.accel.variance import MODES as VARIANCE_MODES
from mcem_jax.algorithms import ALL_METHODS, EM_METHODS, GRADIENT_METHODS
from mcem_jax.algorithms.em import EXPLORATIONS, EMConfig, EMHParams, check_config
from mcem_jax.baselines.cem import CEMConfig, CEMHParams, check_cem_config
from mcem_jax.baselines.gradients import PGConfig, PGHParams, check_pg_config
from mcem_jax.baselines.optim import OPTIMIZERS
from mcem_jax.envs.base import Env, ParamError
from mcem_jax.horizons import TRUNCATIONS
from mcem_jax.policies import Policy
from mcem_jax.registry import get_env, get_policy
from mcem_jax.envs import ENVIRONMENTS


class ConfigError(ValueError):
    """A config is malformed: unknown key, wrong type, value out of range."""


# field -> (kind, default). Kinds: int, float, str, floats (number or list of numbers).
SCHEMA: dict[str, dict[str, tuple[str, Any]]] = {
    "policy": {"theta0": ("floats", None)},   # None: the policy's default start (else 0)
    "algo": {
        "name": ("str", "mcem"),
        "rollouts": ("int", 50),
        "T_max": ("int", 100),
        "H": ("int", 100),
        "gamma": ("float", 0.95),
        "delta": ("float", 0.99),
        "sigma": ("floats", 1.0),
        "elite": ("int", 0),
        "elite_frac": ("float", 0.0),
        "exploration": ("str", "step"),
        "truncation": ("str", "renormalise"),
        "horizon": ("str", "auto"),
        "weights": ("str", "auto"),
        "line_search": ("str", "off"),
        "ls_rollouts": ("int", 10),
        "ls_max": ("int", 10),
        "ls_steps": ("int", 0),
        "reuse": ("int", 0),
        "variance": ("str", "constant"),
        "rng_block": ("int", 0),
        "rollout_axis": ("str", "first"),
        # the comparison methods (mcem_jax/baselines): gradient step rules, CEM's refit
        "lr": ("float", 0.01),            # learning rate (traced)
        "optimizer": ("str", "sgd"),      # "sgd" | "adam" (optax)
        "lr_decay": ("float", 1.0),       # lr_k = lr * lr_decay^k (traced)
        "max_grad_norm": ("float", 0.0),  # clip the gradient's norm (0: no clipping; traced)
        "cem_alpha": ("float", 1.0),      # CEM: smoothing of the refit (traced)
        "cem_noise": ("float", 0.0),      # CEM: std added at each refit (traced)
        "sigma_decay": ("float", 1.0),
        "sigma_band": ("floats", [0.1, 10.0]),
    },
    "train": {
        "iterations": ("int", 100),
        "seeds": ("int", 10),
        "seed": ("int", 0),
        "eval_rollouts": ("int", 10),
        "eval_steps": ("int", 100),
        "on_nonfinite": ("str", "error"),
        "prng": ("str", "threefry"),     # or "hash": a cheaper generator (mcem_jax/prng.py)
    },
}
TOP_LEVEL = {"title", "description", "env", "policy", "algo", "train", "variants", "landscape",
             "sweep"}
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
CHOICES = {"algo.name": ALL_METHODS, "algo.exploration": EXPLORATIONS,
           "algo.optimizer": OPTIMIZERS,
           "algo.truncation": TRUNCATIONS, "train.on_nonfinite": ("error", "drop"),
           "train.prng": ("threefry", "hash"),
           "algo.horizon": ("auto", "geometric", "fixed"),
           "algo.weights": ("auto", "geometric", "uniform"),
           "algo.line_search": LINE_SEARCH_MODES, "algo.variance": VARIANCE_MODES}


def _unknown(key: str, known, where: str) -> ConfigError:
    hint = difflib.get_close_matches(key, list(known), n=1)
    more = f" (did you mean '{hint[0]}'?)" if hint else ""
    return ConfigError(f"unknown key '{where}{key}'{more}; known: {sorted(known)}")


def _check_type(path: str, kind: str, value):
    def is_num(v):
        return isinstance(v, (int, float)) and not isinstance(v, bool)
    ok = {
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
        want = {"int": "an integer", "float": "a number", "str": "a string",
                "floats": "a number or a non-empty list of numbers",
                "ints": "a non-empty list of integers",
                "points": "a list of lists of numbers"}[kind]
        raise ConfigError(f"{path} must be {want}, got {value!r} ({type(value).__name__})")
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
class Run:
    """One resolved run: everything the training loop needs, validated."""

    name: str
    label: str
    env: Env
    policy: Policy
    em: EMConfig
    hparams: EMHParams
    theta0: np.ndarray
    iterations: int
    seeds: int
    seed: int
    eval_rollouts: int
    eval_steps: int
    on_nonfinite: str
    resolved: dict    # the fully-populated config table of this run
    prng: str = "threefry"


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
    out: dict[str, Any] = {}
    for section, fields in SCHEMA.items():
        table = raw.get(section, {})
        if not isinstance(table, dict):
            raise ConfigError(f"[{section}] must be a table, got {table!r}")
        for key in table:
            if key not in fields:
                raise _unknown(key, fields, f"{section}.")
        out[section] = {k: _check_type(f"{section}.{k}", kind, table[k]) if k in table else default
                        for k, (kind, default) in fields.items()}
    for path, choices in CHOICES.items():
        sec, key = path.split(".")
        if out[sec][key] not in choices:
            raise ConfigError(f"{path} must be one of {list(choices)}, got {out[sec][key]!r}")

    # Environment: its name, then that environment's own parameters.
    env_table = dict(raw.get("env", {}))
    if not isinstance(raw.get("env", {}), dict):
        raise ConfigError("[env] must be a table")
    env_name = env_table.pop("name", "synthetic")
    if env_name not in ENVIRONMENTS:
        raise ConfigError(f"env.name must be one of {sorted(ENVIRONMENTS)}, got {env_name!r}")
    env = get_env(env_name)
    for key in env_table:
        if key not in env.params_type._fields:
            raise _unknown(key, env.params_type._fields, "env.")
    try:
        env_params = env.make_params(**env_table)
    except ParamError as e:
        raise ConfigError(str(e)) from None
    out["env"] = {"name": env_name, **env_params._asdict()}

    policy = get_policy(env)
    a, t = out["algo"], out["train"]
    d = policy.n_params

    def vector(path, value):
        v = np.atleast_1d(np.asarray(value, np.float64))
        if v.shape not in ((1,), (d,)):
            raise ConfigError(f"{path} must be a number or a list of {d} numbers, got {value!r}")
        return np.broadcast_to(v, (d,)).copy()

    if out["policy"]["theta0"] is None:
        out["policy"]["theta0"] = list(policy.default_theta or [0.0] * d)
    theta0 = vector("policy.theta0", out["policy"]["theta0"])
    sigma = vector("algo.sigma", a["sigma"])
    if not np.all(sigma > 0):
        raise ConfigError(f"algo.sigma must be > 0, got {a['sigma']!r}")
    if not 0 < a["gamma"] < 1:
        raise ConfigError(f"algo.gamma must be in (0, 1), got {a['gamma']}")
    if not 0 < a["delta"] <= 1:
        raise ConfigError(f"algo.delta must be in (0, 1], got {a['delta']}")
    if a["gamma"] >= a["delta"]:
        raise ConfigError(f"algo.gamma = {a['gamma']} must be < algo.delta = {a['delta']} "
                          "(b(t) = (1 - gamma/delta)(gamma/delta)^t needs gamma/delta < 1)")
    for key in ("rollouts", "T_max", "H"):
        if a[key] < 1:
            raise ConfigError(f"algo.{key} must be >= 1, got {a[key]}")
    if not 0 <= a["elite_frac"] <= 1:
        raise ConfigError(f"algo.elite_frac must be in [0, 1], got {a['elite_frac']}")
    if a["elite"] and a["elite_frac"]:
        raise ConfigError("give algo.elite (a count) or algo.elite_frac (a fraction), not both")
    elite = a["elite"] or math.ceil(a["elite_frac"] * a["rollouts"])
    band = np.atleast_1d(np.asarray(a["sigma_band"], np.float64))
    if band.shape != (2,) or not 0 < band[0] <= 1 <= band[1]:
        raise ConfigError(f"algo.sigma_band must be [lo, hi] with 0 < lo <= 1 <= hi (factors on "
                          f"algo.sigma), got {a['sigma_band']!r}")
    if not a["sigma_decay"] > 0:
        raise ConfigError(f"algo.sigma_decay must be > 0, got {a['sigma_decay']}")
    for key in ("iterations", "seed"):
        if t[key] < 0:
            raise ConfigError(f"train.{key} must be >= 0, got {t[key]}")
    for key in ("seeds", "eval_rollouts", "eval_steps"):
        if t[key] < 1:
            raise ConfigError(f"train.{key} must be >= 1, got {t[key]}")

    em, hparams = _algorithm(a, elite, sigma, env_params, band)
    resolved = {"title": raw.get("title", ""), **out}
    return Run(name=name, label=label or name, env=env, policy=policy, em=em, hparams=hparams,
               theta0=theta0, iterations=t["iterations"], seeds=t["seeds"], seed=t["seed"],
               eval_rollouts=t["eval_rollouts"], eval_steps=t["eval_steps"],
               on_nonfinite=t["on_nonfinite"], resolved=resolved, prng=t["prng"])


EM_ONLY = ("gamma", "delta", "T_max", "truncation", "horizon", "weights", "line_search",
           "ls_rollouts", "ls_max", "ls_steps", "reuse", "variance", "rng_block", "rollout_axis",
           "sigma_decay", "sigma_band")
GRADIENT_ONLY = ("lr", "optimizer", "lr_decay", "max_grad_norm")
CEM_ONLY = ("cem_alpha", "cem_noise")
SELECTION = ("elite", "elite_frac")


def _algorithm(a: dict, elite: int, sigma, env_params, band):
    """The static config and traced hyperparameters of ``algo.name``; a key that belongs to
    another family of methods, set away from its default, is an error."""
    name = a["name"]
    own = (EM_ONLY + SELECTION + ("exploration",) if name in EM_METHODS else
           GRADIENT_ONLY + ("exploration",) if name in GRADIENT_METHODS else
           CEM_ONLY + SELECTION)
    for key in EM_ONLY + GRADIENT_ONLY + CEM_ONLY + SELECTION + ("exploration",):
        if key not in own and a[key] != SCHEMA["algo"][key][1]:
            raise ConfigError(f"algo.{key} does not apply to algo.name = {name!r}")
    if name in EM_METHODS:
        em = EMConfig(algo=name, rollouts=a["rollouts"],
                      T_max=a["T_max"] if name == "mcem" else a["H"], elite=elite,
                      exploration=a["exploration"], truncation=a["truncation"],
                      horizon=None if a["horizon"] == "auto" else a["horizon"],
                      weights=None if a["weights"] == "auto" else a["weights"],
                      line_search=a["line_search"], ls_rollouts=a["ls_rollouts"],
                      ls_max=a["ls_max"], ls_steps=a["ls_steps"], reuse=a["reuse"],
                      variance=a["variance"], rng_block=a["rng_block"],
                      rollout_axis=a["rollout_axis"])
        check = check_config
        hparams = EMHParams(gamma=a["gamma"], delta=a["delta"], sigma=sigma, env=env_params,
                            sigma_decay=a["sigma_decay"], sigma_band=band)
    elif name in GRADIENT_METHODS:
        em = PGConfig(algo=name, rollouts=a["rollouts"], T_max=a["H"],
                      exploration=a["exploration"], optimizer=a["optimizer"])
        check = check_pg_config
        if not a["lr"] > 0 or not a["lr_decay"] > 0 or a["max_grad_norm"] < 0:
            raise ConfigError("algo.lr and algo.lr_decay must be > 0 and algo.max_grad_norm "
                              f">= 0, got {a['lr']}, {a['lr_decay']}, {a['max_grad_norm']}")
        hparams = PGHParams(lr=a["lr"], sigma=sigma, env=env_params, lr_decay=a["lr_decay"],
                            max_norm=a["max_grad_norm"] or float("inf"))
    else:
        em = CEMConfig(rollouts=a["rollouts"], T_max=a["H"], elite=elite)
        check = check_cem_config
        if not 0 < a["cem_alpha"] <= 1 or a["cem_noise"] < 0:
            raise ConfigError(f"algo.cem_alpha must be in (0, 1] and algo.cem_noise >= 0, got "
                              f"{a['cem_alpha']}, {a['cem_noise']}")
        hparams = CEMHParams(sigma=sigma, env=env_params, alpha=a["cem_alpha"],
                             noise=a["cem_noise"])
    try:
        check(em)      # the algorithm's own checks (elite range, ...), named by field
    except ValueError as e:
        raise ConfigError(str(e)) from None
    return em, hparams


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
        if not path.is_file():
            raise ConfigError(f"config file not found: {path}")
        try:
            raw = tomllib.loads(path.read_text())
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{path}: not valid TOML: {e}") from None
    for key in raw:
        if key not in TOP_LEVEL:
            raise _unknown(key, TOP_LEVEL, "")
    return raw


def load_sweep_grid(source: str | Path | dict) -> dict[str, list]:
    """The config's ``[sweep] grid`` table, ``{"section.key": [values...]}`` (``{}`` without one).
    The axes' values are validated with the points (:func:`mcem_jax.sweep.expand`)."""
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
