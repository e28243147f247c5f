"""Environments and policies by name: registered names, ``brax:NAME``, or import paths.

* ``env.name``: a registered environment (:func:`mcem_jax.envs.register_env`), ``"brax:NAME"``
  (any brax environment, with ``env.backend``), ``"gymnasium:ID"`` (any gymnasium id, flown
  outside JAX: :mod:`mcem_jax.envs.gymnasium_adapter`), ``"envpool:ID"`` (EnvPool's C++
  ports), ``"external:package.module:ATTR"`` (a user's simulator outside JAX, a factory of a
  ``gymnasium.Env``) or ``"package.module:ATTR"`` (an ``Env``, or a callable returning one);
* ``policy.name``: ``"default"`` (the environment's own, ``Env.policy``), a policy family
  (:data:`POLICY_FAMILIES`: ``"linear"``, ``"sigmoid_linear"``, ``"mlp"``, ``"rbf"``) or
  ``"package.module:ATTR"``
  (a ``Policy``, or a callable ``(env, **options) -> Policy``); the other ``[policy]`` keys
  but ``theta0`` are the options of the family or callable.

Errors are :class:`mcem_jax.core.base.NameError_` naming the field.
"""

from __future__ import annotations

import importlib
import inspect
import math

from mcem_jax.core.base import NameError_, import_object
from mcem_jax.core.environment import Env, ParamError, registered_envs
from mcem_jax.core.policies import (ACTIVATIONS, SQUASHES, Policy, linear, mlp, rbf, rbf_centres,
                                    sigmoid_linear)
from mcem_jax.training.resources import check_host

# The built-in environments and the environment families, found by module name: importing
# BUILTIN_ENVS registers the built-ins, and ENV_FAMILIES[prefix] makes ``PREFIX:NAME``. The
# engine imports nothing from envs/ (mcem_jax.core.environment holds the protocol).
BUILTIN_ENVS = "mcem_jax.envs"
ENV_FAMILIES = {"brax": "mcem_jax.envs.brax_adapter:brax_env",
                "gymnasium": "mcem_jax.envs.gymnasium_adapter:gymnasium_env",
                "envpool": "mcem_jax.envs.envpool_adapter:envpool_env",
                "external": "mcem_jax.envs.external_adapter:external_env"}


def _family(prefix: str):
    module, _, attr = ENV_FAMILIES[prefix].partition(":")
    return getattr(importlib.import_module(module), attr)


def _linear(env: Env, clip: float | None = None) -> Policy:
    """``u = clip(W obs)``: ``W`` of shape ``(action_size, obs_size)``."""
    return linear(env.obs_size, env.action_size, clip)


def _sigmoid_linear(env: Env) -> Policy:
    """``u = sigmoid(theta^T obs) - 0.5`` (one action)."""
    return sigmoid_linear(env.obs_size)


def _positive(name: str, value, integer: bool = False):
    ok = (isinstance(value, int) if integer else isinstance(value, (int, float))) \
        and not isinstance(value, bool) and math.isfinite(value) and value > 0
    if not ok:
        raise NameError_(f"policy.{name} must be a positive {'integer' if integer else 'number'}"
                         f", got {value!r}")
    return value


def _choice(name: str, value, allowed) -> str:
    if value not in allowed:
        raise NameError_(f"policy.{name} must be one of {list(allowed)}, got {value!r}")
    return value


def _mlp(env: Env, hidden=(16,), activation: str = "tanh", squash: str = "none",
         bound: float = 1.0, init_scale: float = 1.0, seed: int = 0) -> Policy:
    """A multilayer perceptron from the observation to the action
    (:func:`mcem_jax.core.policies.mlp`)."""
    if isinstance(hidden, int) and not isinstance(hidden, bool):
        hidden = [hidden]
    if not (isinstance(hidden, (list, tuple)) and hidden):
        raise NameError_(f"policy.hidden must be a non-empty list of layer sizes, got {hidden!r}")
    for h in hidden:
        _positive("hidden", h, integer=True)
    _seed(seed)
    sizes = [env.obs_size, *hidden, env.action_size]
    n = sum(i * o + o for i, o in zip(sizes, sizes[1:]))
    # the weights are drawn on the host (float64, then a list): refuse before, not after
    check_host(40 * n, f"policy.hidden = {list(hidden)} ({n:,} parameters)", "policy.hidden")
    return mlp(env.obs_size, env.action_size, tuple(hidden),
               _choice("activation", activation, sorted(ACTIVATIONS)),
               _choice("squash", squash, SQUASHES), float(_positive("bound", bound)),
               float(_positive("init_scale", init_scale)), seed)


def _seed(seed) -> int:
    if not isinstance(seed, int) or isinstance(seed, bool) or not 0 <= seed < 2 ** 63:
        raise NameError_(f"policy.seed must be an integer in 0..2^63-1, got {seed!r}")
    return seed


def _box(name: str, value, d: int) -> list[float]:
    values = [value] * d if isinstance(value, (int, float)) and not isinstance(value, bool) \
        else value
    if not (isinstance(values, (list, tuple)) and len(values) == d and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and abs(v) < float("inf")
            for v in values)):
        raise NameError_(f"policy.{name} must be a number or a list of {d} (one per "
                         f"observation), got {value!r}")
    return [float(v) for v in values]


def _rbf(env: Env, n: int = 5, centres: str = "grid", low=-1.0, high=1.0, width=None,
         normalize: bool = False, bias: bool = True, seed: int = 0) -> Policy:
    """Radial features over the observation box ``[low, high]`` (:func:`mcem_jax.core.policies.rbf`):
    a grid of ``n`` centres per observation (``centres = "grid"``, ``n^d`` in all) or ``n``
    drawn uniformly (``"random"``); ``width`` per observation defaults to the grid's spacing
    (the box over ``n^(1/d)`` for random centres)."""
    _seed(seed)
    d = env.obs_size
    _positive("n", n, integer=True)
    _choice("centres", centres, ("grid", "random"))
    lo, hi = _box("low", low, d), _box("high", high, d)
    if not all(a < b for a, b in zip(lo, hi)):
        raise NameError_(f"policy.low must be below policy.high in every observation, got "
                         f"{lo} and {hi}")
    count = n ** d if centres == "grid" else n
    if count > 100_000:
        raise NameError_(f"policy.n = {n}: a grid of {n}^{d} = {count} centres is too many; "
                         "use centres = \"random\" with n centres")
    for name, value in (("normalize", normalize), ("bias", bias)):
        if not isinstance(value, bool):
            raise NameError_(f"policy.{name} must be true or false, got {value!r}")
    per = n if centres == "grid" else max(n ** (1.0 / d), 1.0)
    if width is None:
        width = [(b - a) / max(per - 1, 1) for a, b in zip(lo, hi)]
    width = _box("width", width, d)
    for w in width:
        _positive("width", w)
    return rbf(d, env.action_size, rbf_centres(lo, hi, n, centres, seed), width, normalize,
               bias)


# policy families by name: ``(env, **options) -> Policy``
POLICY_FAMILIES = {"linear": _linear, "sigmoid_linear": _sigmoid_linear, "mlp": _mlp,
                   "rbf": _rbf}


def get_env(name: str, backend: str | None = None) -> Env:
    """The environment ``name`` names (see the module docstring)."""
    importlib.import_module(BUILTIN_ENVS)
    known = registered_envs()
    if backend is not None and not name.startswith("brax:"):
        raise NameError_(f"env.backend applies to brax environments ('brax:NAME'), not "
                         f"{name!r}")
    if name in known:
        return known[name]
    if name.startswith("brax:"):
        try:
            return _family("brax")(name[5:], backend or "generalized")
        except ParamError as e:
            raise NameError_(str(e)) from None
    family, _, rest = name.partition(":")
    if family in ("gymnasium", "envpool", "external"):
        # external: the user's factory, imported here as every import path is
        args = (rest, import_object(rest, "env.name")) if family == "external" else (rest,)
        try:
            return _family(family)(*args)
        except ParamError as e:
            raise NameError_(str(e)) from None
    if ":" in name:
        obj = import_object(name, "env.name")
        if callable(obj) and not isinstance(obj, Env):
            try:
                obj = obj()
            except Exception as e:      # noqa: BLE001 - the user's constructor failed
                raise NameError_(f"env.name = {name!r}: calling it failed "
                                 f"({type(e).__name__}: {e})") from None
        if not isinstance(obj, Env):
            raise NameError_(f"env.name = {name!r} gives a {type(obj).__name__}, not a "
                             "mcem_jax.envs.Env (or a callable returning one)")
        return obj
    raise NameError_(f"env.name must be one of {sorted(known)}, 'brax:NAME', 'gymnasium:ID', "
                     "'envpool:ID', 'external:package.module:FACTORY' or "
                     f"an import path "
                     f"'package.module:ENV', got {name!r}")


def get_policy(env: Env, name: str = "default", **options) -> Policy:
    """The policy ``name`` names for ``env``, with the family's ``options``."""
    if name == "default":
        if options:
            raise NameError_(f"policy.{sorted(options)[0]}: the default policy takes no options "
                             "(name a family, e.g. policy.name = \"linear\")")
        return env.policy(env) if env.policy is not None else _linear(env)
    if name in POLICY_FAMILIES:
        fn = POLICY_FAMILIES[name]
    elif ":" in name:
        fn = import_object(name, "policy.name")
        if isinstance(fn, Policy):
            if options:
                raise NameError_(f"policy.{sorted(options)[0]}: policy.name = {name!r} is a "
                                 "Policy, which takes no options")
            return fn
        if not callable(fn):
            raise NameError_(f"policy.name = {name!r} is a {type(fn).__name__}, not a Policy "
                             "or a callable (env, **options) -> Policy")
    else:
        raise NameError_(f"policy.name must be 'default', one of {sorted(POLICY_FAMILIES)} or "
                         f"an import path 'package.module:POLICY', got {name!r}")
    try:
        params = inspect.signature(fn).parameters
    except (TypeError, ValueError):
        params = None
    if params is not None and not any(p.kind is p.VAR_KEYWORD for p in params.values()):
        for key in options:
            if key not in params or key == "env":
                known = [p for p in params if p != "env"]
                raise NameError_(f"unknown key 'policy.{key}' for policy.name = {name!r}; "
                                 f"known: {['name', 'theta0', *known]}")
    try:
        policy = fn(env, **options)
    except NameError_:
        raise
    except Exception as e:              # noqa: BLE001 - the user's factory failed
        raise NameError_(f"policy.name = {name!r}: building the policy failed "
                         f"({type(e).__name__}: {e})") from None
    if not isinstance(policy, Policy):
        raise NameError_(f"policy.name = {name!r} returned a {type(policy).__name__}, not a "
                         "mcem_jax.core.policies.Policy")
    return policy
