"""An experiment from objects: :class:`Run` is everything training needs, validated.

A config file resolves to runs (:mod:`mcem_jax.experiments.config`); a Python user builds one directly::

    run = make_run(env, policy, PoWERConfig(rollouts=20, H=200), PoWERHParams(sigma, env_params),
                   iterations=50, seeds=5)
    result = train(run)                  # or train_batch([...]), or mcem_jax.experiments.sweep.run_sweep

and gets the same evaluation, metrics, plots and store as the command line. ``make_run``
checks what a config would: the method's static config (``Method.make``), the hyperparameters
(their types check themselves when built), the policy against the environment (parameter count,
reward channels, the action's shape) and the training settings.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mcem_jax.core import scenarios
from mcem_jax.core.base import Method, method_of
from mcem_jax.core.environment import Env
from mcem_jax.core.policies import Policy
from mcem_jax.core.randomize import is_randomized, kinds, nominal
from mcem_jax.core.randomize import table as randomize_table
from mcem_jax.training.flights import Flights, FlightsError, check as check_flights

ON_NONFINITE = ("error", "drop")
PRNGS = ("threefry", "hash")
LOGS = ("none", "tensorboard", "mlflow", "wandb")   # mlflow and wandb only where installed
# [train] keys that change how a run is watched, not its numbers (left out of fingerprints)
PRESENTATION = ("log", "progress_every", "checkpoint_every")


@dataclasses.dataclass(frozen=True)
class Run:
    """One resolved run: environment, policy, method (its static ``config`` and traced
    ``hparams``), start and training settings. ``resolved`` is the fully populated config
    table it corresponds to (written to ``config.toml``, and the sweep store's fingerprint)."""

    name: str
    label: str
    env: Env
    policy: Policy
    method: Method
    config: Any
    hparams: Any
    theta0: np.ndarray
    iterations: int
    seeds: int
    seed: int
    eval_rollouts: int
    eval_steps: int
    on_nonfinite: str
    resolved: dict
    prng: str = "hash"
    log: str = "none"
    progress_every: float = 30.0
    checkpoint_every: float = 60.0
    from_env: tuple[str, ...] = ()   # config keys whose values the environment gave
    eval_randomized: bool = False    # evaluate on models drawn per rollout, not the nominal
    env_steps: int = 0               # a seed holds once it used this many steps (0: never)
    # where rollouts flown outside JAX are flown (mcem_jax.training.flights; no number moves)
    flights: Flights = Flights()


class TrainingError(RuntimeError):
    """The environment produced data the EM update cannot use."""


def resolved_table(run: Run) -> dict:
    """``run.resolved`` as a ``config.toml`` writes it, with ``from_env`` (the keys whose
    values the environment gave) when there are any."""
    return {**plain(run.resolved), **({"from_env": list(run.from_env)} if run.from_env else {})}


def identity(resolved: dict) -> dict:
    """The part of a resolved config that decides a run's numbers: all but the
    :data:`PRESENTATION` keys of ``[train]`` and the ``[flights]`` table (where rollouts
    are flown changes no number), what stores and sessions fingerprint."""
    out = {k: v for k, v in resolved.items() if k != "flights"}
    if "train" in resolved:
        out["train"] = {k: v for k, v in resolved["train"].items() if k not in PRESENTATION}
    return out


def check_policy(env: Env, policy: Policy) -> None:
    """The policy fits the environment: its reward channels, and the action it computes from an
    observation has the environment's action size (``ValueError`` saying which)."""
    if policy.num_channels != env.num_rewards:
        raise ValueError(f"policy '{policy.name}' has {policy.num_channels} reward channel(s), "
                         f"environment '{env.name}' gives {env.num_rewards}")
    theta = jax.ShapeDtypeStruct((policy.n_params,), jnp.float32)
    obs = jax.ShapeDtypeStruct((env.obs_size,), jnp.float32)
    try:
        action = jax.eval_shape(policy.apply, theta, obs)
    except Exception as e:              # noqa: BLE001 - a shape error inside the user's policy
        raise ValueError(f"policy '{policy.name}' ({policy.n_params} parameters) cannot act on "
                         f"environment '{env.name}''s observation of size {env.obs_size}: "
                         f"{type(e).__name__}: {str(e).splitlines()[0]}") from None
    if int(np.prod(action.shape)) != env.action_size:
        raise ValueError(f"policy '{policy.name}' gives actions of shape {action.shape}, "
                         f"environment '{env.name}' takes {env.action_size} action(s)")


# what JAX raises for Python control flow on a traced value
_NOT_JITTABLE = (jax.errors.TracerBoolConversionError, jax.errors.ConcretizationTypeError,
                 jax.errors.TracerIntegerConversionError, jax.errors.TracerArrayConversionError)


def _traced(env: Env, what: str, fn, *args):
    """``jax.eval_shape(fn, *args)`` (nothing is compiled), its failures as one line."""
    try:
        return jax.eval_shape(fn, *args)
    except _NOT_JITTABLE as e:
        where = getattr(fn, "__module__", "") + "." + getattr(fn, "__qualname__", "")
        raise ValueError(f"environment '{env.name}': {what} ({where.strip('.')}) is not "
                         "jittable: it branches or "
                         "converts on a traced value (a Python if, for, int() or float() of an "
                         "array; use jnp.where, lax.cond or lax.fori_loop): "
                         f"{type(e).__name__}: {str(e).splitlines()[0][:200]}") from None
    except Exception as e:              # noqa: BLE001 - any failure of the user's function
        raise ValueError(f"environment '{env.name}': {what} fails when traced: "
                         f"{type(e).__name__}: {str(e).splitlines()[0][:200]}") from None


def check_env(env: Env, params) -> None:
    """The environment keeps the protocol (``mcem_jax.envs.base``), checked by tracing
    ``reset`` and ``step`` with ``jax.eval_shape`` before anything is compiled: ``reset``
    gives ``(state, obs)``, ``step`` gives ``(state, obs, reward, done)`` with ``obs`` of
    ``obs_size`` numbers, ``num_rewards`` rewards, ``done`` a boolean scalar and a state of the
    same structure, shapes and dtypes as the one it took (``ValueError``: one line saying
    which)."""
    if env.external is not None:
        return
    leaves, tree = jax.tree.flatten(params)
    spec = (tree, tuple((np.shape(x), str(jnp.asarray(x).dtype)) for x in leaves))
    _check_env(env, spec)


@functools.lru_cache(maxsize=256)
def _check_env(env: Env, spec) -> None:
    tree, leaves = spec
    params = jax.tree.unflatten(tree, [jax.ShapeDtypeStruct(s, d) for s, d in leaves])
    key = jax.eval_shape(lambda: jax.random.key(0))
    out = _traced(env, "reset(key, params)", env.reset, key, params)
    if not isinstance(out, tuple) or len(out) != 2:
        raise ValueError(f"environment '{env.name}': reset(key, params) must return (state, "
                         f"obs), got {type(out).__name__}")
    state, obs = out
    if not hasattr(obs, "shape") or tuple(obs.shape) != (env.obs_size,):
        raise ValueError(f"environment '{env.name}': reset's obs must have shape "
                         f"({env.obs_size},) (obs_size), got {getattr(obs, 'shape', obs)}")
    action = jax.ShapeDtypeStruct((env.action_size,), jnp.result_type(float))
    got = _traced(env, "step(state, action, key, params)", env.step, state, action, key, params)
    if not isinstance(got, tuple) or len(got) != 4:
        raise ValueError(f"environment '{env.name}': step must return (state, obs, reward, "
                         f"done), got {type(got).__name__} of {len(got) if isinstance(got, tuple) else 1}")
    new, obs, reward, done = got
    if not hasattr(obs, "shape") or tuple(obs.shape) != (env.obs_size,):
        raise ValueError(f"environment '{env.name}': step's obs must have shape "
                         f"({env.obs_size},) (obs_size), got {getattr(obs, 'shape', obs)}")
    if not hasattr(reward, "shape") or int(np.prod(reward.shape)) != env.num_rewards or (
            reward.ndim > 1):
        raise ValueError(f"environment '{env.name}': step's reward must have shape "
                         f"({env.num_rewards},) (num_rewards; a scalar for one), got "
                         f"{getattr(reward, 'shape', reward)}")
    if not hasattr(done, "dtype") or done.dtype != jnp.bool_ or tuple(done.shape) != ():
        raise ValueError(f"environment '{env.name}': step's done must be a boolean scalar, got "
                         f"{getattr(done, 'dtype', type(done).__name__)} of shape "
                         f"{getattr(done, 'shape', ())}")
    if jax.tree.structure(new) != jax.tree.structure(state):
        raise ValueError(f"environment '{env.name}': step's state has another structure than "
                         "reset's (the loop carries it: it must keep its fields)")
    for (path, a), b in zip(jax.tree_util.tree_flatten_with_path(state)[0],
                            jax.tree.leaves(new)):
        if (tuple(a.shape), a.dtype) != (tuple(b.shape), b.dtype):
            where = jax.tree_util.keystr(path) or "the state"
            raise ValueError(f"environment '{env.name}': step changes {where} from "
                             f"{a.dtype}{list(a.shape)} to {b.dtype}{list(b.shape)} (the loop "
                             "carries the state: keep its shapes and dtypes)")


def plain(obj, none=None):
    """Config values as plain Python for JSON and TOML: dicts and NamedTuples as dicts, arrays
    and sequences as lists, NumPy scalars as numbers, ``None`` as ``none`` (TOML has no null)."""
    if isinstance(obj, dict):
        return {k: plain(v, none) for k, v in obj.items()}
    if isinstance(obj, tuple) and hasattr(obj, "_asdict"):
        return plain(obj._asdict(), none)
    if isinstance(obj, (np.ndarray, jax.Array)):
        return np.asarray(obj).tolist()
    if isinstance(obj, (list, tuple)):
        return [plain(v, none) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    return none if obj is None else obj


def make_run(env: Env, policy: Policy, config, hparams, *, theta0=None,
             method: "str | Method | None" = None,
             name: str = "main", label: str | None = None, iterations: int = 100,
             seeds: int = 10, seed: int = 0, eval_rollouts: int = 10,
             eval_steps: int | None = None, on_nonfinite: str = "error", prng: str = "hash",
             log: str = "none", progress_every: float = 30.0, checkpoint_every: float = 60.0,
             eval_randomized: bool = False, env_steps: int = 0,
             flights: Flights = Flights(), resolved: dict | None = None) -> Run:
    """A validated :class:`Run` from objects (``ValueError`` naming what is wrong).

    ``theta0`` defaults to the policy's default start (else zeros); ``eval_steps`` to the
    environment's ``episode_length`` (else 100); ``method`` is found from ``config``'s type
    when not given. ``env_steps`` > 0 is a budget: each seed trains until it has used that
    many environment steps, then holds (:mod:`mcem_jax.training.budget`); ``iterations`` is the most
    any runs. ``resolved`` (the config table) is built from the objects when not given."""
    spec = method_of(config, method)
    check_policy(env, policy)
    check_env(env, nominal(hparams.env))
    spec.make(env, policy, config)          # the method's static checks
    d = policy.n_params
    theta0 = np.asarray(policy.default_theta or [0.0] * d if theta0 is None else theta0,
                        np.float64)
    theta0 = np.broadcast_to(theta0, (d,)).copy() if theta0.shape in ((), (1,)) else theta0
    if theta0.shape != (d,) or not np.all(np.isfinite(theta0)):
        raise ValueError(f"policy.theta0 must be {d} finite numbers, got {theta0.tolist()!r}")
    eval_steps = env.episode_length or 100 if eval_steps is None else eval_steps
    for key, value, lo in (("iterations", iterations, 0), ("seeds", seeds, 1), ("seed", seed, 0),
                           ("eval_rollouts", eval_rollouts, 1), ("eval_steps", eval_steps, 1),
                           ("env_steps", env_steps, 0)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < lo:
            raise ValueError(f"train.{key} must be an integer >= {lo}, got {value!r}")
    if seed + seeds > 2 ** 32:
        raise ValueError(f"train.seed + train.seeds must be at most 2^32, got {seed + seeds}")
    if on_nonfinite not in ON_NONFINITE:
        raise ValueError(f"train.on_nonfinite must be one of {list(ON_NONFINITE)}, got "
                         f"{on_nonfinite!r}")
    if prng not in PRNGS:
        raise ValueError(f"train.prng must be one of {list(PRNGS)}, got {prng!r}")
    if eval_randomized and not is_randomized(hparams.env):
        raise ValueError("train.eval_randomized = true needs models to draw: give "
                         "[env.randomize]")
    if log not in LOGS:
        raise ValueError(f"train.log must be one of {list(LOGS)}, got {log!r}")
    flights = check_flights(Flights(*flights))
    if env.external is None and flights != Flights():
        raise FlightsError(f"[flights] applies to environments flown outside JAX; "
                           f"'{env.name}' runs in JAX (its rollouts are spread over devices: "
                           "docs/guide.md, \"Several devices\")")
    if resolved is None:
        hp = {k: v for k, v in hparams._asdict().items() if k != "env"}
        drawn = {"randomize": randomize_table(hparams.env)} if is_randomized(hparams.env) else {}
        resolved = {"title": "", "env": {"name": env.name, **plain(nominal(hparams.env), "none"),
                                         **drawn},
                    "policy": {"name": policy.name, "theta0": theta0.tolist()},
                    "algo": {"name": spec.name, **plain(config, "none"), **plain(hp, "none")},
                    "train": dict(iterations=iterations, seeds=seeds, seed=seed,
                                  eval_rollouts=eval_rollouts, eval_steps=eval_steps,
                                  on_nonfinite=on_nonfinite, prng=prng, log=log,
                                  progress_every=progress_every,
                                  checkpoint_every=checkpoint_every,
                                  eval_randomized=eval_randomized, env_steps=env_steps)}
    return Run(name=name, label=label or name, env=env, policy=policy, method=spec,
               config=config, hparams=hparams, theta0=theta0, iterations=int(iterations),
               seeds=int(seeds), seed=int(seed), eval_rollouts=int(eval_rollouts),
               eval_steps=int(eval_steps), on_nonfinite=on_nonfinite, resolved=resolved,
               prng=prng, log=log, progress_every=float(progress_every),
               checkpoint_every=float(checkpoint_every), eval_randomized=bool(eval_randomized),
               env_steps=int(env_steps), flights=flights)


STATIC_FIELDS = ("config", "iterations", "seeds", "seed", "eval_rollouts", "eval_steps",
                 "on_nonfinite", "prng", "eval_randomized", "env_steps")


def update_steps(run: Run):
    """``steps(config)``, the most environment steps one update takes (``Method.steps``), with
    a black-box candidate's ``K`` shared scenarios counted; ``None`` when the method declares
    none."""
    steps = run.method.steps
    K = scenarios.count(run.hparams.env) if run.method.scenarios == "candidates" else 0
    if steps is None or not K:
        return steps
    return lambda config: K * steps(config)


def static_settings(run: Run) -> dict[str, Any]:
    """What must agree for runs to share one compiled program (see :func:`train_batch`)."""
    return {"env.name": run.env.name, "policy": (run.policy.name, run.policy.n_params),
            "method": run.method.name, "env.randomize": kinds(run.hparams.env),
            **{f: getattr(run, f) for f in STATIC_FIELDS}}


def static_key(run: Run):
    """:func:`static_settings` as a hashable key (runs with equal keys batch together)."""
    return tuple(static_settings(run).items())
