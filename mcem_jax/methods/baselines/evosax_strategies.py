"""evosax's distribution-based evolution strategies as methods: ``algo.name = "evosax:CMA_ES"``.

Any strategy of ``evosax.algorithms.distribution_based_algorithms`` (CMA-ES, Sep-CMA-ES, SNES,
xNES, Open-ES, PGPE, ARS, SimpleES, ...; Lange 2022, *evosax: JAX-based evolution
strategies*) searches over the policy's parameters with the engine's rollouts as fitness:
each generation draws ``algo.rollouts`` candidates (``ask``), flies each once for ``algo.H``
steps without exploration (as CEM does, :mod:`mcem_jax.methods.baselines.cem`), and hands evosax
``-return`` to minimise (``tell``).

``algo.sigma`` (a number, or one per parameter) is the initial std, as for CEM: the strategy
searches over ``u = theta / sigma`` with its initial std (``std_init``, or Open-ES's
``std_schedule``) at 1, so its first generation is ``N(theta0, diag sigma^2)`` for every
strategy, and ``sigma`` is traced (a sweep over it is one program). ``theta`` is
``sigma * mean(u)``; a strategy's std limits (``std_min``, ...) are in units of ``sigma``.
Every scalar of the strategy's ``Params`` is an option by its own name (``algo.c_std = 0.2``),
traced too; unset, it keeps evosax's default for the population size (``config.toml`` omits
it). A strategy built with an optimizer (Open-ES, SimpleES, ...) takes ``algo.lr``, static:
an ``optax.sgd`` step of that rate in ``u``.

evosax builds part of its state with weak types; the state is cast to strong types at
``init`` and after every ``tell``, so a ``jax.jit`` loop over the update traces it once.
"""

from __future__ import annotations

import functools
import inspect
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mcem_jax.core.base import (Algorithm, BuildContext, Method, Metrics, NameError_, Option, Plan,
                                check_range, param_vector, positive_int, register_method_family,
                                strong, validated)
from mcem_jax.core.environment import Env
from mcem_jax.core.policies import Policy
from mcem_jax.methods.baselines.black_box import Proposal, make_black_box, per_parameter

PREFIX = "evosax"
SIGMA_FIELD = "std_init"


class EvosaxConfig(NamedTuple):
    algo: str                      # "evosax:NAME"
    rollouts: int = 50             # population size
    T_max: int = 100               # H: steps per rollout
    lr: float = 0.0                # a strategy with an optimizer: optax.sgd(lr) (0: evosax's)


def check_evosax_hparams(hp) -> None:
    check_range("algo.sigma", hp.sigma, 0, lo_open=True)
    for name, value in hp.strategy.items():
        check_range(f"algo.{name}", value)           # finite


@validated(check_evosax_hparams)
class EvosaxHParams(NamedTuple):
    sigma: Any                     # (d,) initial std of the search distribution: the scale of u
    env: Any
    strategy: dict = {}            # every scalar of the strategy's Params, by name


class EvosaxState(NamedTuple):
    theta: jax.Array               # the strategy's mean
    iteration: jax.Array
    es: Any                        # evosax's state


def strategy_class(name: str):
    """evosax's distribution-based strategy ``name`` (:class:`NameError_` if there is none)."""
    try:
        from evosax.algorithms import distribution_based_algorithms, population_based_algorithms
    except ImportError as e:
        raise NameError_(f"algo.name = '{PREFIX}:{name}' needs evosax (pip install "
                         f"evosax==0.3.2): {e}") from None
    if name in distribution_based_algorithms:
        return distribution_based_algorithms[name]
    kind = ("is population-based (no search distribution to take theta from); "
            if name in population_based_algorithms else "is not an evosax strategy; ")
    raise NameError_(f"algo.name = '{PREFIX}:{name}' {kind}the distribution-based ones are "
                     f"{sorted(distribution_based_algorithms)}")


def takes(cls, arg: str) -> bool:
    return arg in inspect.signature(cls.__init__).parameters


def make_strategy(name: str, population: int, d: int, lr: float = 0.0):
    """evosax's ``name`` for ``population`` candidates of ``d`` parameters (``lr > 0``: an
    ``optax.sgd(lr)`` optimizer instead of its own)."""
    cls = strategy_class(name)
    kwargs = {}
    if lr > 0 and takes(cls, "optimizer"):
        kwargs["optimizer"] = optax.sgd(lr)
    try:
        return cls(population_size=population, solution=jnp.zeros((d,)), **kwargs)
    except NameError_:
        raise
    except Exception as e:      # noqa: BLE001 - a strategy that needs more than these two
        raise NameError_(f"algo.name = '{PREFIX}:{name}': evosax cannot build it with a "
                         f"population of {population} over {d} parameters "
                         f"({type(e).__name__}: {e})") from None


def scalar_params(es) -> dict[str, float]:
    """The strategy's scalar ``Params`` fields (arrays such as ``weights`` are left to evosax),
    ``std_init`` excepted (that is ``algo.sigma``)."""
    params = es.default_params
    out = {}
    for field in params.__dataclass_fields__:
        v = np.asarray(getattr(params, field))
        if field != SIGMA_FIELD and v.shape == () and np.issubdtype(v.dtype, np.floating):
            out[field] = float(v)
    return out


def make_evosax(env: Env, policy: Policy, config: EvosaxConfig) -> Algorithm:
    name = config.algo.partition(":")[2]
    K, H, d = config.rollouts, config.T_max, policy.n_params
    if K < 1 or H < 1:
        raise ValueError(f"algo.rollouts and algo.H must be >= 1, got {K}, {H}")
    es = make_strategy(name, K, d, config.lr)
    defaults = es.default_params
    unit = {SIGMA_FIELD: 1.0} if SIGMA_FIELD in defaults.__dataclass_fields__ else {}

    def init(theta0) -> EvosaxState:
        theta = jnp.asarray(theta0, jnp.result_type(float))
        es_state = es.init(jax.random.key(0), theta, defaults.replace(**unit))
        return strong(EvosaxState(theta, jnp.zeros((), jnp.int32), es_state))

    def draw(state: EvosaxState, key, hp: EvosaxHParams):
        """The generation's candidates ``sigma u`` and what ``es.tell`` needs; the same for the
        same key (``tell`` redraws them from the plan's key)."""
        params = defaults.replace(**unit, **hp.strategy)
        scale = per_parameter(hp.sigma, state.theta)
        k_init, k_ask, k_env, k_tell = jax.random.split(key, 4)
        # the first generation starts from theta (in u = theta / sigma)
        fresh = strong(es.init(k_init, state.theta / scale, params))
        first = state.iteration == 0
        es_state = jax.tree.map(lambda a, b: jnp.where(first, a, b), fresh, state.es)
        u, es_state = es.ask(k_ask, es_state, params)
        return dict(params=params, scale=scale, u=u, es_state=es_state, k_env=k_env,
                    k_tell=k_tell, cands=scale * u.astype(state.theta.dtype))

    def propose(state: EvosaxState, key, hp: EvosaxHParams) -> Proposal:
        """The generation's ``K`` candidates (offsets ``candidate - theta``), each flown once;
        ``aux``: what ``es.tell`` needs of the draw."""
        g = draw(state, key, hp)
        return Proposal(g["cands"] - state.theta, g["cands"], jax.random.split(g["k_env"], K),
                        g)

    def told(state: EvosaxState, plan: Plan, g: dict, got, hp: EvosaxHParams):
        """evosax's ``tell`` with ``-return`` of each candidate (``tell`` redraws ``g`` from
        ``plan.key``: the candidates evosax is told about are its own, not their rounded
        copies)."""
        R, good = got.ret, got.good
        # evosax minimises; an unusable candidate is the worst
        fitness = jnp.where(good, -R, jnp.finfo(R.dtype).max)
        new_es, _ = es.tell(g["k_tell"], g["u"], fitness, g["es_state"], g["params"])
        new_es = strong(new_es)
        ok = jnp.any(good)
        new_es = jax.tree.map(lambda a, b: jnp.where(ok, a, b), new_es, strong(g["es_state"]))
        scale = g["scale"]
        theta = scale * jnp.asarray(new_es.mean, state.theta.dtype)
        std = getattr(new_es, "std", None)
        metrics = Metrics.of_candidates(
            got, theta, state.theta, scale * std if std is not None else scale,
            dict(best_return=jnp.max(jnp.where(good, R, -jnp.inf))))
        return EvosaxState(theta, state.iteration + 1, new_es), metrics

    return make_black_box(env, policy, config, H, init, propose, told)


@functools.lru_cache(maxsize=None)
def evosax_method(name: str) -> Method:
    """The :class:`Method` ``evosax:NAME``: options ``rollouts``, ``H``, ``sigma`` and the
    strategy's scalar parameters (found on a small instance of the strategy)."""
    own = scalar_params(make_strategy(name, 8, 2))
    options = {"rollouts": Option("int", 50, "population size",
                                  check=positive_int("algo.rollouts")),
               "H": Option("int", 100, "steps per rollout (default: the episode length)",
                          check=positive_int("algo.H"), env_default="episode_length"),
               "sigma": Option("floats", 1.0, "initial std of the search distribution, one "
                               "or one per parameter (the scale of the search; traced)")}
    for field in own:
        options.setdefault(field, Option("float", None, f"evosax {name} parameter {field} "
                                         "(traced; default: evosax's for the population)"))

    cls = strategy_class(name)
    if takes(cls, "optimizer"):
        options["lr"] = Option("float", None, "learning rate of an optax.sgd step replacing "
                               "evosax's optimizer (static; default: evosax's)",
                               check=lambda v: v is None or check_range("algo.lr", v, 0,
                                                                        lo_open=True))

    def build(v: dict, ctx: BuildContext):
        config = EvosaxConfig(algo=f"{PREFIX}:{name}", rollouts=v["rollouts"], T_max=v["H"],
                              lr=float(v.get("lr") or 0.0))
        sigma = param_vector("algo.sigma", v["sigma"], ctx.n_params)
        defaults = scalar_params(make_strategy(name, v["rollouts"], ctx.n_params, config.lr))
        strategy = {f: float(v[f]) if v.get(f) is not None else defaults[f] for f in defaults}
        return config, EvosaxHParams(sigma=sigma, env=ctx.env_params, strategy=strategy)

    return Method(name=f"{PREFIX}:{name}", config_type=EvosaxConfig, scenarios="candidates",
                  hparams_type=EvosaxHParams, options=options, build=build, make=make_evosax,
                  steps=lambda c: c.rollouts * c.T_max,
                  doc=f"evosax's {name}, fitness = one H-step rollout per candidate")


register_method_family(PREFIX, evosax_method)
