"""The method contract: what every learning method is, emits and declares.

A method is ``init(theta0) -> state`` and ``update(state, key, hparams) -> (state, metrics)``
(:class:`Algorithm`), made from a static config (a NamedTuple: changing a field recompiles)
and run with traced hyperparameters (a pytree: a sweep is a ``vmap``). ``metrics`` is a
:class:`Metrics` record. A :class:`Method` describes one method for configs and the command
line: its name, config and hyperparameter types, its ``[algo]`` keys (:class:`Option`, with
defaults and checks) and how to build and make it. Registering one (:func:`register_method`)
is all it takes for ``algo.name`` to find it; a method outside the package is also found by
import path (``algo.name = "package.module:ATTR"``).

Hyperparameter types validate concrete values when they are built
(:func:`validated`): ``EMHParams(gamma=0.99, delta=0.95, ...)`` raises ``ValueError`` naming
the field, while JAX's own rebuilding of the pytree (tracing, ``vmap``) checks nothing.
"""

from __future__ import annotations

import dataclasses
import importlib
import numbers
from typing import Any, Callable, Generic, NamedTuple, TypeVar

import jax
import jax.numpy as jnp
import numpy as np

State = TypeVar("State")


class Metrics(NamedTuple):
    """What every update emits, one value per update (``extra``: the method's own, by name).

    The training loop reads ``negative_reward``, ``no_reward`` and ``nonfinite_rollouts`` to
    stop with an error naming the iteration and seed, and counts ``rollouts`` and
    ``env_steps``; the rest is reported."""

    explore_return: Any       # mean undiscounted return of the update's usable rollouts
    rollouts: Any             # rollouts the update used (int32), line-search ones included
    env_steps: Any            # environment steps those rollouts took (int)
    step_norm: Any            # ||theta_{k+1} - theta_k||
    sigma: Any                # mean exploration std of the update
    negative_reward: Any = False   # a counted step earned r < 0 (EM: theta left unchanged)
    no_reward: Any = False         # every counted step earned exactly 0 (EM: a 0/0 update)
    nonfinite_rollouts: Any = 0    # rollouts dropped for a NaN or inf
    extra: dict = {}

    @classmethod
    def of_candidates(cls, got, theta_new, theta, sigma, extra: dict) -> "Metrics":
        """A black-box update's metrics from its candidates' returns ``got`` (one rollout
        each; ``mcem_jax.core.statistics.StepReturns``): the mean return of the usable ones, their
        steps, ``||theta_new - theta||`` and the mean of ``sigma``."""
        good = got.good
        return cls(
            explore_return=jnp.sum(jnp.where(good, got.ret, 0.0)) / jnp.maximum(jnp.sum(good), 1),
            rollouts=jnp.asarray(good.shape[0], jnp.int32), env_steps=jnp.sum(got.steps),
            step_norm=jnp.linalg.norm(theta_new - theta), sigma=jnp.mean(sigma),
            negative_reward=jnp.zeros((), bool), no_reward=jnp.zeros((), bool),
            nonfinite_rollouts=jnp.sum(~good), extra=extra)

    def as_dict(self) -> dict:
        d = self._asdict()
        return {**{k: v for k, v in d.items() if k != "extra"}, **d["extra"]}

    def __getitem__(self, name):
        """``metrics["sigma"]``, a method's own ``metrics["ls_multiple"]``, or the dict of
        them, ``metrics["extra"]``; an integer indexes the tuple."""
        if isinstance(name, str):
            return self.extra if name == "extra" else self.as_dict()[name]
        return tuple.__getitem__(self, name)


def strong(tree):
    """``tree`` with every leaf of a definite (not weak) type, so that ``jax.jit`` sees a state
    returned by an update with the types of the one it took, and does not trace again."""
    return jax.tree.map(lambda x: jnp.asarray(x, dtype=jnp.asarray(x).dtype), tree)


class Plan(NamedTuple):
    """The rollouts of one iteration, for a program outside JAX to fly (``ask``'s result).

    Rollout ``i`` takes steps ``t = 0 .. horizons[i]`` (``horizons[i] + 1`` steps, fewer if the
    episode ends) with parameters ``theta + eps[i, t]`` (``eps`` is ``(m, T, d)``, or
    ``(m, 1, d)`` for exploration once per rollout: the same ``eps[i, 0]`` at every step).
    ``keys`` are the rollouts' keys, for a JAX environment to fly the same rollouts as the
    compiled update; ``iteration`` is the state's iteration the plan was made for; ``steps``
    is ``T``, the most steps a rollout takes; ``key`` is the key ``ask`` was given, from which
    ``tell`` redraws what it needs and the plan does not carry (evosax's internal draws).

    The black-box methods (CEM, evosax, finite differences) fly each candidate once without
    exploration: their plans have ``eps`` ``(m, 1, d)``, ``theta + eps[i, 0]`` candidate
    ``i``, and every horizon ``T - 1``."""

    iteration: jax.Array     # ()
    theta: jax.Array         # (d,)
    horizons: jax.Array      # (m,) int32
    eps: jax.Array           # (m, T, d) or (m, 1, d)
    keys: jax.Array          # (m,) typed keys
    steps: int
    key: jax.Array | None = None   # () typed key: ask's
    models: Any = None             # per rollout its model, the env params stacked (m, ...)
                                   # when [env.randomize] draws them (mcem_jax.core.randomize)
    norm: Any = None               # (shift, scale): fly the policy on (obs - shift) * scale
                                   # (algo.normalize_obs; mcem_jax.core.normalize), else None
    scenario: Any = None           # (m,) int32: the shared scenario rollout i flies (its start,
                                   # model and noise), env.randomize.scenarios (else None)
    scenario_keys: Any = None      # (m,) typed keys: rollout i's scenario key, for a JAX
                                   # environment to fly it (an EM plan; a black-box plan's
                                   # keys are its scenarios' own)

    def parameters(self):
        """``theta + eps``: the parameters to fly, ``(m, T, d)`` or ``(m, 1, d)``."""
        return np.asarray(self.theta)[None, None] + np.asarray(self.eps)

    @classmethod
    def of_candidates(cls, iteration, theta, offsets, keys, steps: int, key,
                      models=None, scenario=None) -> "Plan":
        """A black-box method's plan: candidate ``i`` is ``theta + offsets[i]`` (``offsets``
        ``(m, d)``), flown once for ``steps`` steps without exploration, with ``keys[i]``."""
        m = offsets.shape[0]
        return cls(iteration=iteration, theta=theta,
                   horizons=jnp.full((m,), steps - 1, jnp.int32), eps=offsets[:, None],
                   keys=keys, steps=steps, key=key, models=models, scenario=scenario)


class Step(NamedTuple):
    """What one step of one rollout shows a :class:`Reducer`: the step index ``t``, the
    observation the action was taken from, the action, the exploration ``eps`` added to
    ``theta`` (``(d,)``), the reward vector ``(K,)``, whether the step counts (``mask``: within
    the horizon and before the episode's end), whether the next observation is finite, and
    the environment's score of the step. A recorded rollout (a results file) has no
    observation or action: ``None``."""

    t: jax.Array
    obs: Any
    action: Any
    eps: jax.Array
    reward: jax.Array
    mask: jax.Array
    obs_finite: jax.Array
    score: jax.Array


class Reducer(NamedTuple):
    """How a method folds a rollout, step by step, into what its ``tell`` reads, in memory
    that does not grow with the horizon (purejaxrl's transition record, reduced as it is
    made): ``init() -> carry`` for one rollout, ``step(carry, Step) -> carry``, and
    ``done(carry) -> out``. Every flyer runs the same reducer: the compiled rollout loop
    inside its scan (:mod:`mcem_jax.core.rollout`), and rollouts flown elsewhere over their
    recorded steps (:func:`mcem_jax.core.statistics.reduce_steps`), so both give one number."""

    init: Callable[[], Any]
    step: Callable[[Any, Step], Any]
    done: Callable[[Any], Any] = lambda carry: carry


class Results(NamedTuple):
    """What the rollouts of a :class:`Plan` earned (``tell``'s input).

    ``rewards[i, t]`` is step ``t``'s reward vector ``(K,)`` (``(m, T, K)``; entries past a
    rollout's end are ignored). ``mask[i, t]`` says which steps were taken (``None``: every
    step up to the horizon): a rollout that ended early has ``False`` after its last step.
    ``failed[i]`` marks a rollout to leave out (``None``: none); it is counted in
    ``nonfinite_rollouts``, like one with a NaN reward. ``obs[i, t]`` (``(m, T, n)``, raw, as
    the environment gave it) is the observation step ``t``'s action was taken from: a method
    that normalises observations (``algo.normalize_obs``) learns its statistics from it, and
    the others ignore it."""

    rewards: jax.Array
    mask: jax.Array | None = None
    failed: jax.Array | None = None
    obs: jax.Array | None = None


class LinePlan(NamedTuple):
    """The line search's points to evaluate (``ask_line``'s result): ``points[j] = theta_k +
    j D``, ``j = 0..J``, each to be flown ``rollouts`` times for ``steps`` steps without
    exploration, its mean undiscounted return ``R(j)`` told back; ``keys[j]`` is the key the
    compiled update evaluates point ``j`` with."""

    iteration: jax.Array     # ()
    points: jax.Array        # (J + 1, d)
    keys: jax.Array          # (J + 1,) typed keys
    rollouts: int
    steps: int
    norm: Any = None         # (shift, scale), as Plan.norm
    scenario_keys: Any = None  # (rollouts,) typed keys: evaluation rollout r of every point
                               # flies this shared scenario (env.randomize.scenarios)


class Algorithm(NamedTuple, Generic[State]):
    """``init(theta0) -> state``, ``update(state, key, hparams) -> (state, Metrics)`` and the
    static config they were made from.

    Methods that can learn from rollouts flown elsewhere also give ``ask(state, key, hparams)
    -> Plan`` and ``tell(state, plan, results, hparams) -> (state, Metrics)``: ``update`` split
    at its rollouts, so ``tell(state, ask(state, key, hp), <those rollouts' rewards>, hp)``
    equals ``update(state, key, hp)``. With a line search, ``tell``'s state holds the EM step's
    point; ``ask_line(state, told, key, hp) -> LinePlan`` gives the multiples of that step to
    evaluate and ``tell_line(state, told, line_plan, returns, hp) -> (state, metrics)`` takes
    their returns and the multiple the update would take. ``reducer(state, hparams) ->
    Reducer`` (optional) is how the method folds one rollout's steps into what ``tell``
    reads: a method written as ask, reducer and tell has ``update`` and ``tell`` derived from
    them (:func:`mcem_jax.training.driver.from_ask_tell`)."""

    init: Callable[[Any], State]
    update: Callable[[State, jax.Array, Any], tuple[State, Metrics]]
    config: Any
    ask: Callable[[State, jax.Array, Any], Plan] | None = None
    tell: Callable[[State, Plan, Results, Any], tuple[State, Metrics]] | None = None
    ask_line: Callable[..., LinePlan] | None = None
    tell_line: Callable[..., tuple[State, dict]] | None = None
    reducer: Callable[[State, Any], "Reducer"] | None = None


# ---------------------------------------------------------------------------------------------
# Hyperparameters that validate themselves

def is_concrete(value) -> bool:
    """A Python or NumPy number/array (not a tracer, not a placeholder JAX rebuilds with)."""
    if isinstance(value, jax.core.Tracer):
        return False
    return isinstance(value, (numbers.Number, np.ndarray, np.generic, jax.Array, list, tuple))


def concrete(value):
    """``value`` as a float64 NumPy array, or ``None`` when it is not concrete."""
    if not is_concrete(value):
        return None
    try:
        return np.asarray(value, np.float64)
    except (TypeError, ValueError):
        return None


def check_finite(path: str, value, allow_inf: bool = False) -> None:
    v = concrete(value)
    if v is None:
        return
    bad = np.isnan(v) if allow_inf else ~np.isfinite(v)
    if np.any(bad):
        raise ValueError(f"{path} must be a finite number, got {value!r}")


def check_range(path: str, value, lo=None, hi=None, lo_open=False, hi_open=False,
                allow_inf: bool = False) -> None:
    """``value`` (each entry) finite and in the interval; concrete values only."""
    v = concrete(value)
    if v is None:
        return
    check_finite(path, value, allow_inf)
    bad = np.zeros(v.shape, bool)
    if lo is not None:
        bad |= (v <= lo) if lo_open else (v < lo)
    if hi is not None:
        bad |= (v >= hi) if hi_open else (v > hi)
    if np.any(bad):
        lb = "" if lo is None else ("(" if lo_open else "[") + f"{lo}"
        hb = "" if hi is None else f"{hi}" + (")" if hi_open else "]")
        where = (f"in {lb}, {hb}" if lo is not None and hi is not None else
                 f"{'>' if lo_open else '>='} {lo}" if lo is not None else
                 f"{'<' if hi_open else '<='} {hi}")
        shown = value.tolist() if isinstance(value, np.ndarray) else value
        raise ValueError(f"{path} must be {where}, got {shown!r}")


def validated(check: Callable[[Any], None]):
    """Class decorator for a NamedTuple of hyperparameters: building it with concrete values
    runs ``check(instance)`` (raising ``ValueError``); JAX rebuilds it without the check."""

    def wrap(cls):
        new = cls.__new__

        def __new__(klass, *args, **kwargs):
            self = new(klass, *args, **kwargs)
            check(self)
            return self

        cls.__new__ = __new__
        jax.tree_util.register_pytree_with_keys(
            cls,
            lambda x: (tuple((jax.tree_util.GetAttrKey(f), v) for f, v in zip(x._fields, x)),
                       None),
            lambda _, children: tuple.__new__(cls, children),
            lambda x: (tuple(x), None))
        return cls

    return wrap


# ---------------------------------------------------------------------------------------------
# Methods for configs and the command line

KINDS = ("int", "float", "str", "floats", "bool")


@dataclasses.dataclass(frozen=True)
class Option:
    """One ``[algo]`` key: its kind, default and help; ``choices`` for a string; ``check``
    (``value -> None``, raising ``ValueError``) for a range; ``env_default``: the name of an
    :class:`~mcem_jax.envs.Env` attribute (``"episode_length"``) whose value, when the
    environment declares one, is the default instead of ``default``."""

    kind: str
    default: Any
    help: str = ""
    choices: tuple | None = None
    check: Callable[[Any], None] | None = None
    env_default: str | None = None

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"Option kind must be one of {KINDS}, got {self.kind!r}")


@dataclasses.dataclass(frozen=True)
class Method:
    """A learning method as configs see it.

    ``options``: the ``[algo]`` keys it reads (``name`` is implied). ``build(values, ctx)``
    turns the checked values (every option, defaults filled in) into ``(config, hparams)``;
    ``ctx`` is a :class:`BuildContext`. ``make(env, policy, config) -> Algorithm``.
    ``accepts``: keys of other methods it tolerates at any value (documented as unread), so
    one config can hold variants of several methods. ``steps(config) -> int`` (optional): the
    most environment steps one update takes, for the run-time estimate before a long run.
    ``nonnegative_rewards``: the method reads rewards as probabilities (EM), so results told
    from outside with a negative reward are refused; a function of the static config when
    that depends on it (EM with ``algo.kl_bound`` does not): see :func:`reads_probabilities`.
    ``scenarios``: how the method compares its rollouts on shared scenarios
    (:mod:`mcem_jax.core.scenarios`), ``None`` if it does not.
    """

    name: str
    config_type: type
    hparams_type: type
    options: dict[str, Option]
    build: Callable[[dict, "BuildContext"], tuple[Any, Any]]
    make: Callable[..., Algorithm]
    doc: str = ""
    accepts: tuple[str, ...] = ()
    steps: Callable[[Any], int] | None = None
    nonnegative_rewards: bool | Callable[[Any], bool] = False   # EM: rewards are probabilities
    scenarios: str | None = None   # how it shares env.randomize.scenarios: "groups" (its
                                   # rollouts in K groups), "candidates" (each candidate flies
                                   # all K), None (it does not: refused)


def reads_probabilities(method: Method, config) -> bool:
    """Whether ``method`` with this static ``config`` needs rewards ``>= 0``."""
    need = method.nonnegative_rewards
    return bool(need(config) if callable(need) else need)


class BuildContext(NamedTuple):
    """What ``Method.build`` knows besides its options."""

    env: Any              # the Env
    policy: Any           # the Policy
    env_params: Any       # the environment's params pytree
    n_params: int         # the policy's parameter count d


_METHODS: dict[str, Method] = {}
# packages whose import registers the built-in methods (each method file registers itself)
BUILTIN_PACKAGES = ("mcem_jax.methods",)


def register_method(method: Method) -> Method:
    """Make ``method`` findable by ``algo.name = method.name``; returns it."""
    if not isinstance(method, Method):
        raise TypeError(f"register_method expects a Method, got {type(method).__name__}")
    old = _METHODS.get(method.name)
    if old is not None and old is not method:
        if (old.make, old.build) != (method.make, method.build):
            raise ValueError(f"a different method is already registered as {method.name!r}")
    _METHODS[method.name] = method
    return method


_FAMILIES: dict[str, Callable[[str], Method]] = {}


def register_method_family(prefix: str, make: Callable[[str], Method]) -> None:
    """Make ``algo.name = "PREFIX:NAME"`` find ``make(NAME)`` (a :class:`Method`; errors as
    :class:`NameError_`), e.g. evosax's strategies: a family of methods too many to register
    one by one. A family's prefix wins over an import path with the same module name."""
    old = _FAMILIES.get(prefix)
    if old is not None and old is not make:
        raise ValueError(f"a different method family is already registered as {prefix!r}")
    _FAMILIES[prefix] = make


def _load_builtins() -> None:
    for pkg in BUILTIN_PACKAGES:
        importlib.import_module(pkg)


def registered_methods() -> dict[str, Method]:
    """Every registered method by name (the built-ins, and any a user registered)."""
    _load_builtins()
    return dict(_METHODS)


def method_of(config, method: "str | Method | None" = None) -> Method:
    """The method of ``config``: ``method`` itself (a Method, or a registered name), else the
    registered method whose static config type ``config`` is."""
    methods = registered_methods()
    if isinstance(method, Method):
        return method
    if method is not None:
        if method not in methods:
            raise ValueError(f"method {method!r} is not registered; known: {sorted(methods)}")
        return methods[method]
    name = getattr(config, "algo", None)
    if name in methods and isinstance(config, methods[name].config_type):
        return methods[name]
    if isinstance(name, str) and name.partition(":")[0] in _FAMILIES:
        return get_method(name)
    for m in methods.values():
        if type(config) is m.config_type:
            return m
    if name in methods:
        return methods[name]
    raise ValueError(f"no registered method takes a config of type {type(config).__name__}")


class NameError_(LookupError):
    """A name or import path that does not resolve (the message says which and why)."""


def import_object(path: str, field: str):
    """``"package.module:attr"`` (dots after the colon walk attributes) -> the object.

    Errors name ``field``: a module that fails to import, a missing attribute."""
    module_name, _, attr = path.partition(":")
    if not module_name or not attr:
        raise NameError_(f"{field} = {path!r}: an import path is 'package.module:attr'")
    try:
        obj = importlib.import_module(module_name)
    except Exception as e:          # noqa: BLE001 - any failure of the user's module is reported
        raise NameError_(f"{field} = {path!r}: cannot import module {module_name!r} "
                         f"({type(e).__name__}: {e})") from None
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise NameError_(f"{field} = {path!r}: module {module_name!r} has no attribute "
                             f"{attr!r}")
        obj = getattr(obj, part)
    return obj


def get_method(name: str) -> Method:
    """The method ``name`` names: a registered name, ``FAMILY:NAME`` of a registered family
    (:func:`register_method_family`), or an import path to a :class:`Method`."""
    methods = registered_methods()
    if name in methods:
        return methods[name]
    prefix, _, rest = name.partition(":")
    if prefix in _FAMILIES:
        return _FAMILIES[prefix](rest)
    if ":" in name:
        obj = import_object(name, "algo.name")
        if not isinstance(obj, Method):
            raise NameError_(f"algo.name = {name!r} is a {type(obj).__name__}, not a "
                             "mcem_jax.Method")
        return obj
    raise NameError_(f"algo.name must be one of {sorted(methods)}, a family's "
                     f"{'|'.join(sorted(_FAMILIES))}:NAME, or an import path "
                     f"'package.module:METHOD', got {name!r}")


def param_vector(path: str, value, d: int) -> np.ndarray:
    """A number or a list of ``d`` numbers -> a ``(d,)`` float64 vector (config values)."""
    v = np.atleast_1d(np.asarray(value, np.float64))
    if v.shape not in ((1,), (d,)):
        raise ValueError(f"{path} must be a number or a list of {d} numbers, got {value!r}")
    return np.broadcast_to(v, (d,)).copy()


def positive_int(path: str, lo: int = 1):
    """An ``Option.check``: an integer ``>= lo``."""
    def check(v):
        if v < lo:
            raise ValueError(f"{path} must be >= {lo}, got {v}")
    return check


def in_range(path: str, lo=None, hi=None, lo_open=False, hi_open=False):
    """An ``Option.check``: :func:`check_range` on the value."""
    return lambda v: check_range(path, v, lo, hi, lo_open, hi_open)
