"""Where rollouts flown outside JAX are flown (``[flights]``): here, or on a Ray cluster.

    [flights]
    backend = "local"      # or "ray"
    workers = 2            # local: processes stepping the copies (EnvPool: its threads);
                           # ray: actors
    address = "auto"       # ray only: join the running cluster ("auto", or "HOST:PORT");
                           # unset: start one on this machine

``local`` is :class:`~mcem_jax.training.driver.ExternalFlyer`: one vector environment of the
plan's copies, stepped by this process and ``workers - 1`` worker processes (``env.workers``
is the same key's older spelling), the policy called once a step on every copy's
observation. ``ray`` is :class:`RayFlyer`: ``workers`` Ray actors, each holding the
environment and the policy, each flying a contiguous share of a plan's rollouts (rows
``a:b``, seeded ``seed + a`` as they are in one vector) or of a line search's points, so a
plan costs one round trip per actor, not one per step. An actor that dies is restarted and
its share flown again (Ray's ``max_restarts`` and ``max_task_retries``); the numbers are one
process's either way (tested). docs/design.md, "Flights"; docs/guide.md, "Flights".
"""

from __future__ import annotations

import os
import socket
import sys
import warnings
from typing import NamedTuple

import jax
import numpy as np

from mcem_jax.core.base import LinePlan, Plan, Results
from mcem_jax.training.driver import ExternalFlyer, host_seed

BACKENDS = ("local", "ray")
MAX_WORKERS = 4096
RESTARTS = 3                       # an actor's restarts, and a share's retries, before failing


class FlightsError(ValueError):
    """A ``[flights]`` setting that cannot be used (one line naming the key)."""


class Flights(NamedTuple):
    backend: str = "local"
    workers: int = 1
    address: str | None = None


def check(flights: Flights) -> Flights:
    """``flights`` when every key is usable (:class:`FlightsError` naming the first that is
    not); ``ray`` must be importable for ``backend = "ray"``."""
    if flights.backend not in BACKENDS:
        raise FlightsError(f"flights.backend must be one of {list(BACKENDS)}, got "
                           f"{flights.backend!r}")
    w = flights.workers
    if isinstance(w, bool) or not isinstance(w, (int, np.integer)) or not 1 <= w <= MAX_WORKERS:
        raise FlightsError(f"flights.workers must be an integer in 1..{MAX_WORKERS}, got {w!r}")
    if flights.address is not None:
        if flights.backend != "ray":
            raise FlightsError("flights.address is a Ray cluster's: it needs flights.backend "
                               "= 'ray'")
        if not isinstance(flights.address, str) or not flights.address:
            raise FlightsError(f"flights.address must be 'auto' or 'HOST:PORT', got "
                               f"{flights.address!r}")
    if flights.backend == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            raise FlightsError("flights.backend = 'ray' needs ray: pip install -e "
                               "'.[ray]'") from None
    return flights


def flyer(env, policy, flights: Flights) -> ExternalFlyer:
    """The flyer of ``env`` (``Env.external``) that ``flights`` asks for."""
    if flights.backend == "ray":
        return RayFlyer(env, policy, flights)
    return ExternalFlyer(env, policy, workers=flights.workers)


def _reachable(address: str) -> None:
    """A ``HOST:PORT`` that accepts a connection within 5 s, else :class:`FlightsError`."""
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit():
        raise FlightsError(f"flights.address must be 'auto' or 'HOST:PORT', got {address!r}")
    try:
        socket.create_connection((host, int(port)), timeout=5).close()
    except OSError as e:
        raise FlightsError(f"flights.address = {address!r}: no Ray cluster answers there "
                           f"({e.strerror or e}); start one with `ray start --head` on that "
                           "machine") from None


def connect(flights: Flights):
    """Ray, connected: to ``flights.address``, or to a cluster started here with at least
    ``flights.workers`` CPUs (a joined cluster must have them)."""
    import ray

    if not ray.is_initialized():
        quiet = dict(include_dashboard=False, log_to_driver=False, configure_logging=False)
        if flights.address not in (None, "auto"):
            _reachable(flights.address)
        with warnings.catch_warnings():
            # Ray starts its processes by fork + exec, which JAX's fork hook warns of; nothing
            # of this process runs in them
            warnings.filterwarnings("ignore", "os.fork", RuntimeWarning)
            try:
                if flights.address is None:            # a new cluster, even beside another
                    ray.init(address="local", num_cpus=max(flights.workers, os.cpu_count() or 1),
                             **quiet)
                else:
                    ray.init(address=flights.address, **quiet)
            except (ConnectionError, RuntimeError) as e:
                raise FlightsError(f"flights.address = {flights.address!r}: cannot join a Ray "
                                   f"cluster ({str(e).splitlines()[0][:160]})") from None
    cpus = ray.cluster_resources().get("CPU", 0)
    if cpus < flights.workers:
        raise FlightsError(f"flights.workers = {flights.workers}: the Ray cluster has "
                           f"{cpus:g} CPUs (an actor takes one)")
    return ray


class _Actor:
    """A Ray actor: one environment (``Env.external``) and the policy, flying shares."""

    def __init__(self, ext, policy):
        self.ext = ext
        self.act = ExternalFlyer.acting(policy)

    def pid(self) -> int:
        return os.getpid()

    def rows(self, params, horizons, T, seed, env_params, norm):
        return self.ext.fly_rows(self.act(norm), params, horizons, T, seed, env_params, 1)

    def flown_rows(self, theta, n, T, seed, env_params, norm):
        return self.ext.flown_rows(self.act(norm), theta, n, T, seed, env_params, 1)


def shares(m: int, W: int) -> list[tuple[int, int]]:
    """Rows ``0..m`` in at most ``W`` contiguous, nearly equal parts."""
    edges = np.linspace(0, m, min(W, m) + 1).round().astype(int)
    return [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:])]


class RayFlyer(ExternalFlyer):
    """:class:`ExternalFlyer`'s flights on ``flights.workers`` Ray actors: a plan's rows and
    an evaluation's rollouts in contiguous shares, a line search's points a few to each
    actor; every number as one process flies it (``env.return_exp``, the one transform that
    reads the whole batch, applied once the shares are back)."""

    def __init__(self, env, policy, flights: Flights):
        super().__init__(env, policy)
        ray = self.ray = connect(check(flights))
        # a user's module (external:module:ATTR) is found on the actors as it is here
        here = [p for p in sys.path if p and os.path.isdir(p)
                and not p.startswith((sys.prefix, sys.base_prefix))]
        env_vars = {"PYTHONPATH": os.pathsep.join(here)} if here else {}
        remote = ray.remote(num_cpus=1, max_restarts=RESTARTS, max_task_retries=RESTARTS,
                            runtime_env={"env_vars": env_vars})(_Actor)
        self.actors = [remote.remote(env.external, policy) for _ in range(flights.workers)]
        self._get([a.pid.remote() for a in self.actors])        # started, or one line

    def _get(self, refs):
        try:
            return self.ray.get(refs)
        except self.ray.exceptions.RayError as e:
            what = str(e).strip().splitlines()[0][:120] if str(e).strip() else ""
            raise FlightsError(f"flights.backend = 'ray': the cluster failed the flights; "
                               "rerun the command to resume from the last checkpoint "
                               f"({type(e).__name__}: {what})") from None

    def close(self) -> None:
        for a in self.actors:
            self.ray.kill(a)
        self.actors = []

    @staticmethod
    def _host(x):
        return None if x is None else jax.tree.map(np.asarray, jax.device_get(x))

    def _on_shares(self, n: int, call) -> list:
        """``call(actor, a, b)`` for rows ``a:b`` of ``n`` in contiguous shares, one an actor:
        their results, in row order."""
        return self._get([call(actor, a, b) for actor, (a, b)
                          in zip(self.actors, shares(n, len(self.actors)))])

    def _rows(self, params, horizons, T: int, seed: int, env_params, norm):
        params, horizons = np.asarray(params), np.asarray(horizons)
        env_params, norm = self._host(env_params), self._host(norm)
        got = self._on_shares(params.shape[0], lambda actor, a, b: actor.rows.remote(
            params[a:b], horizons[a:b], T, seed + a, env_params, norm))
        return tuple(np.concatenate([g[k] for g in got]) for k in range(4))

    def evaluate(self, theta, n: int, T: int, key, hparams, norm=None):
        env_params, norm, theta = self._host(hparams.env), self._host(norm), np.asarray(theta)
        seed = host_seed(key)
        got = self._on_shares(n, lambda actor, a, b: actor.flown_rows.remote(
            theta, b - a, T, seed + a, env_params, norm))
        return float(np.mean(np.concatenate([r for r, _ in got]))), sum(s for _, s in got)

    def fly(self, plan: Plan, hparams) -> Results:
        flown = self._rows(plan.parameters(), plan.horizons, int(plan.steps),
                           host_seed(plan.keys[0]), hparams.env, plan.norm)
        rewards, mask, _, obs = self.ext.finish(flown, hparams.env)
        return self.results(plan, rewards, mask, obs)

    def returns(self, line: LinePlan, hparams):
        env_params, norm = self._host(hparams.env), self._host(line.norm)
        n, T, W = int(line.rollouts), int(line.steps), len(self.actors)
        refs = [self.actors[j % W].flown_rows.remote(np.asarray(p), n, T, host_seed(k),
                                                     env_params, norm)
                for j, (p, k) in enumerate(zip(line.points, line.keys))]
        got = self._get(refs)
        return [float(np.mean(r)) for r, _ in got], sum(s for _, s in got)


def estimate(rate_per_actor: float, rollouts: int, steps: int, overhead_s: float,
             cores: int) -> float:
    """Steps per second of a plan of ``rollouts`` rollouts of ``steps`` steps on ``cores``
    actors (one a core), each stepping ``rate_per_actor`` steps/s, the plan paying
    ``overhead_s`` (its round trips): ``R T / (R T / (min(cores, R) rate) + overhead)``. An
    estimate, not a measure: it assumes the rows split evenly, at most one actor a rollout, and
    an overhead that does not grow with the actors."""
    work = rollouts * steps
    return work / (work / (min(cores, rollouts) * rate_per_actor) + overhead_s)
