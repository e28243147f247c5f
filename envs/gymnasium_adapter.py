"""gymnasium environments by name (``env.name = "gymnasium:CartPole-v1"``), flown outside JAX.

A gymnasium environment cannot be traced, so it has no ``reset``/``step`` for the compiled
rollouts: its :class:`Env` carries an ``external`` object instead, and the training loop
(:mod:`mcem_jax.training.loop`) drives the method through ``ask``/``tell``. Each iteration's ``m``
rollouts run in one of gymnasium's synchronous vector environments of ``m`` copies, the
policy applied to every copy's observation at once; a copy that terminates or is truncated
stops counting (its later steps are masked). With ``env.workers = W > 1`` the copies are split
into ``W`` contiguous parts, the first stepped by this process and each other by a vector
environment in a process of its own, all at once (the policy still acts on all ``m``
observations at once, here): the same seeds per copy, so the same numbers as one process, on
``W`` cores.

Actions: a ``Discrete(2)`` space takes one output, ``u > 0`` (a threshold, e.g. CartPole's push
right); ``Discrete(n)`` takes ``n`` outputs and their argmax; a ``Box`` space takes its shape's
outputs, clipped to its bounds.

Rewards are transformed, explicitly, by two ``[env]`` keys, because EM reads rewards as
probabilities and needs them ``>= 0``:

* ``reward_shift`` (default 0): ``r' = r + shift``;
* ``reward_exp`` (default 0: off): with ``s > 0``, ``r' = exp((r + shift) / s)``, e.g. for a
  cost ``-c``: ``exp(-c / s)``.
* ``return_exp`` (default 0: off): with ``s > 0``, the episode's return instead, as one reward
  at its last counted step: ``exp((R_i - max_j R_j) / s)``, ``R_i = sum_t (r_it + shift)``,
  zero at the steps before; the batch's best rollout scores 1 (EM's update is a ratio, so the
  common factor ``exp(max_j R_j / s)`` changes nothing and nothing overflows). The episodic
  reward of reward-weighted regression, ``p(success | tau) ~ exp(R(tau) / s)``: a per-step
  transform lets a few steps' spikes decide a rollout's weight.

Evaluation (learning curves, line search) sums the raw reward. Nothing is transformed unless
asked: a negative reward reaching MCEM or PoWER is the usual one-line error.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import warnings
from typing import Any, NamedTuple

import numpy as np

from mcem_jax.envs.base import Env, ParamError


class GymParams(NamedTuple):
    reward_shift: float = 0.0
    reward_exp: float = 0.0
    return_exp: float = 0.0
    workers: int = 1               # processes that step the copies (1: this one)


def _check(params: GymParams) -> None:
    if float(params.reward_exp) < 0:
        raise ParamError(f"env.reward_exp must be >= 0 (0: off), got {params.reward_exp}")
    if float(params.return_exp) < 0:
        raise ParamError(f"env.return_exp must be >= 0 (0: off), got {params.return_exp}")
    if float(params.return_exp) > 0 and float(params.reward_exp) > 0:
        raise ParamError("env.reward_exp and env.return_exp are two transforms of the reward: "
                         "set one")
    if not 1 <= int(params.workers) <= 256:
        raise ParamError(f"env.workers must be in 1..256 (processes), got {params.workers}")


def _not_in_jax(*_):
    raise ParamError("a gymnasium environment runs outside JAX: it trains through the "
                      "methods' ask/tell (mcem-jax run, sweep); landscape and flights need a "
                      "JAX environment")


def make_vector(spec: str, n: int):
    """``n`` copies of ``spec`` in one of gymnasium's synchronous vector environments:
    ``"ID"`` a gymnasium id, ``"external:module:ATTR"`` a factory of one ``gymnasium.Env``
    (:mod:`mcem_jax.envs.external_adapter`). Importable without this package (a worker
    process runs it with gymnasium only)."""
    import gymnasium as gym

    if spec.startswith("external:"):
        import functools
        import importlib

        # as the registry reads an import path: dots after the colon walk attributes
        module, _, attr = spec[len("external:"):].partition(":")
        factory = functools.reduce(getattr, attr.split("."), importlib.import_module(module))
        return gym.vector.SyncVectorEnv([factory] * n, autoreset_mode="NextStep")
    return gym.make_vec(spec, num_envs=n, vectorization_mode="sync")


def serve() -> None:
    """A worker process (``python -c <make_vector's and this function's source> NAME N``):
    ``N`` copies of ``NAME`` (:func:`make_vector`), reset and stepped on request. Requests
    and replies are pickled over stdin and a private copy of stdout (what anything prints goes
    to stderr): ``("reset", seed) -> obs``, ``("step", actions) -> (obs, r, terminated,
    truncated)``, ``None`` or the end of stdin: stop."""
    import os
    import pickle
    import sys

    spec, n = sys.argv[1], int(sys.argv[2])
    out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    vec = make_vector(spec, n)
    try:
        while True:
            try:
                msg = pickle.load(sys.stdin.buffer)
            except EOFError:
                break
            if msg is None:
                break
            kind, arg = msg
            if kind == "reset":
                reply = vec.reset(seed=arg)[0]
            else:
                obs, r, terminated, truncated, _ = vec.step(arg)
                reply = (obs, r, terminated, truncated)
            pickle.dump(reply, out, protocol=pickle.HIGHEST_PROTOCOL)
            out.flush()
    finally:
        vec.close()


class _Workers:
    """``m`` copies split into ``W`` parts, with a vector environment's ``reset`` and
    ``step``: the first part stepped here, each other by a worker process (:func:`serve`) at
    the same time (this process would otherwise wait on the workers). Copy ``i`` is seeded
    ``seed + i``, as in one synchronous vector environment, so the numbers are one process's.
    Plain subprocesses, not ``multiprocessing``: nothing of the parent (its ``__main__``,
    JAX's threads) is re-run or forked (gymnasium's ``AsyncVectorEnv``, one process per copy
    started by ``multiprocessing``, measured slower here: docs/design.md, "Flights")."""

    def __init__(self, spec: str, m: int, W: int):
        import os
        import subprocess
        import sys

        edges = np.linspace(0, m, min(W, m) + 1).round().astype(int)
        self.parts = [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:])]
        (a0, b0), rest = self.parts[0], self.parts[1:]
        self.here = make_vector(spec, b0 - a0)
        # a worker runs make_vector's and serve's own source: it imports gymnasium (and a
        # user's module, found on this process's sys.path), not this package (JAX)
        code = inspect.getsource(make_vector) + inspect.getsource(serve) + "\nserve()\n"
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
        self.procs = [subprocess.Popen([sys.executable, "-c", code, spec, str(b - a)],
                                       stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env)
                      for a, b in rest]

    def _ask(self, requests):
        """The workers' replies to ``requests[1:]``, with this process's to ``requests[0]``
        (computed while they work) first."""
        import pickle

        for proc, req in zip(self.procs, requests[1:]):
            pickle.dump(req, proc.stdin, protocol=pickle.HIGHEST_PROTOCOL)
            proc.stdin.flush()
        kind, arg = requests[0]
        if kind == "reset":
            mine = self.here.reset(seed=arg)[0]
        else:
            mine = self.here.step(arg)[:4]
        try:
            return [mine] + [pickle.load(proc.stdout) for proc in self.procs]
        except EOFError:
            raise RuntimeError("a gymnasium worker process ended (its error is above, on "
                               "stderr)") from None

    def reset(self, seed: int):
        return np.concatenate(self._ask([("reset", seed + a) for a, _ in self.parts])), {}

    def step(self, actions):
        got = self._ask([("step", actions[a:b]) for a, b in self.parts])
        return tuple(np.concatenate([g[j] for g in got]) for j in range(4)) + ({},)

    def close(self):
        self.here.close()
        for proc in self.procs:
            try:
                proc.stdin.close()
            except OSError:
                pass
        for proc in self.procs:
            try:
                proc.wait(timeout=10)
            except Exception:      # noqa: BLE001 - a worker that does not stop is killed
                proc.kill()


class _EnvPool:
    """EnvPool's C++ pool of ``n`` copies of ``env_id`` on ``threads`` threads, with a vector
    environment's ``reset`` and ``step``. EnvPool seeds copy ``i`` with ``seed + i`` when the
    pool is made (as gymnasium's vector seeds its copies); its own ``reset(seed=...)`` did not
    repeat (docs/design.md, "Flights"), so each ``reset(seed)`` here makes the pool anew (its
    cost is in bench.py's flights). The thread count changes no number (each copy has its own
    generator)."""

    def __init__(self, env_id: str, n: int, threads: int):
        self.env_id, self.n, self.threads, self.pool = env_id, n, threads, None
        self.ids = np.arange(n, dtype=np.int32)

    def reset(self, seed: int):
        import envpool

        self.close()
        with warnings.catch_warnings():      # EnvPool's float64 bounds, cast by gymnasium
            warnings.filterwarnings("ignore", "Box .* precision lowered", UserWarning)
            self.pool = envpool.make(self.env_id, env_type="gymnasium", num_envs=self.n,
                                     batch_size=self.n, num_threads=self.threads,
                                     seed=int(seed))
        return self.pool.reset(self.ids)[0], {}

    def step(self, actions):
        return self.pool.step(actions, self.ids)

    def close(self):
        if self.pool is not None:
            self.pool.close()
            self.pool = None


@dataclasses.dataclass
class GymnasiumRollouts:
    """Flies batches of rollouts of ``spec`` outside JAX: ``pool = "gymnasium"``, in
    gymnasium's vector environments (``spec`` a gymnasium id or ``"external:module:ATTR"``,
    :func:`make_vector`), over ``workers`` processes (:class:`_Workers`); ``pool =
    "envpool"``, in EnvPool's C++ pool on ``workers`` threads (:class:`_EnvPool`)."""

    spec: str
    kind: str                      # "threshold", "argmax" or "box"
    low: Any = None
    high: Any = None
    pool: str = "gymnasium"        # or "envpool"
    _vectors: dict = dataclasses.field(default_factory=dict)

    @property
    def env_id(self) -> str:
        return self.spec

    def __getstate__(self):
        """Pickled without its vector environments (a Ray actor makes its own)."""
        return dict(self.__dict__, _vectors={})

    def _vector(self, n: int, workers: int = 1):
        key = (n, min(int(workers), n))
        if key not in self._vectors:
            if self.pool == "envpool":
                self._vectors[key] = _EnvPool(self.spec, n, key[1])
            elif key[1] > 1:
                self._vectors[key] = _Workers(self.spec, n, key[1])
            else:
                self._vectors[key] = make_vector(self.spec, n)
        return self._vectors[key]

    def close(self) -> None:
        """Close every vector environment and stop the worker processes."""
        for vec in self._vectors.values():
            vec.close()
        self._vectors.clear()

    def _actions(self, u: np.ndarray):
        if self.kind == "threshold":
            return (u[:, 0] > 0).astype(np.int64)
        if self.kind == "argmax":
            return np.argmax(u, axis=1)
        return np.clip(u, self.low, self.high).astype(np.float32)

    def fly(self, act, params, horizons, T: int, seed: int, env_params, workers=None):
        """Rollout ``i`` for steps ``t <= horizons[i]`` (at most ``T``) with parameters
        ``params[i, t]`` (``params`` is ``(m, S, d)``, ``S`` is ``T`` or 1) and
        ``act(params_t (m, d), obs (m, n)) -> u (m, a)``: ``(rewards (m, T, 1), mask (m, T),
        raw returns (m,), observations (m, T, n))``, rewards transformed, ``obs[:, t]`` what
        step ``t``'s actions were taken from. Copy ``i`` is seeded ``seed + i``; ``workers``
        (default ``env.workers``) processes or threads step the copies."""
        return self.finish(self.fly_rows(act, params, horizons, T, seed, env_params, workers),
                           env_params)

    @staticmethod
    def finish(flown, env_params):
        """A batch's :meth:`fly_rows`, with ``env.return_exp``'s episodic reward when it is
        set (rows flown apart, e.g. on Ray actors, are finished together)."""
        rewards, mask, raw, seen = flown
        if float(env_params.return_exp) > 0:
            rewards = episodic(rewards, mask, float(env_params.return_exp))
        return rewards, mask, raw, seen

    def fly_rows(self, act, params, horizons, T: int, seed: int, env_params, workers=None):
        """:meth:`fly` before ``env.return_exp`` (the one transform that reads the whole
        batch): rows ``a:b`` flown with seed ``seed + a`` are rows ``a:b`` of the batch's."""
        params = np.asarray(params)
        m = params.shape[0]
        vec = self._vector(m, int(env_params.workers if workers is None else workers))
        obs, _ = vec.reset(seed=seed)
        rewards, mask = np.zeros((m, T, 1)), np.zeros((m, T), bool)
        seen = np.zeros((m, T) + obs.shape[1:], np.float32)
        raw = np.zeros(m)
        alive = np.ones(m, bool)
        horizons = np.asarray(horizons)
        shift, scale = float(env_params.reward_shift), float(env_params.reward_exp)
        for t in range(T):
            live = alive & (t <= horizons)
            if not live.any():
                break
            # only counted steps are written: rows flown apart then match the batch's
            seen[:, t] = np.where(live[:, None], obs, 0.0)
            u = np.asarray(act(params[:, min(t, params.shape[1] - 1)], obs.astype(np.float32)))
            obs, r, terminated, truncated, _ = vec.step(self._actions(u))
            r = np.asarray(r, np.float64)
            raw += np.where(live, r, 0.0)
            r = r + shift
            rewards[:, t, 0] = np.where(live, np.exp(r / scale) if scale > 0 else r, 0.0)
            mask[:, t] = live
            alive &= ~(np.asarray(terminated) | np.asarray(truncated))
        return rewards, mask, raw, seen

    def flown_rows(self, act, theta, n: int, T: int, seed: int, env_params, workers=None):
        """``(raw returns (n,), steps taken)`` of ``n`` rollouts of ``T`` steps of ``theta``
        (no exploration), copy ``i`` seeded ``seed + i``."""
        params = np.broadcast_to(np.asarray(theta), (n, 1, np.size(theta)))
        _, mask, raw, _ = self.fly_rows(act, params, np.full(n, T - 1), T, seed, env_params,
                                        workers)
        return raw, int(mask.sum())

    def flown(self, act, theta, n: int, T: int, seed: int, env_params,
              workers=None) -> tuple[float, int]:
        """``(mean raw return, steps taken)`` of ``n`` rollouts of ``T`` steps of ``theta`` (no
        exploration)."""
        raw, steps = self.flown_rows(act, theta, n, T, seed, env_params, workers)
        return float(np.mean(raw)), steps

    def evaluate(self, act, theta, n: int, T: int, seed: int, env_params) -> float:
        """The mean raw return of ``n`` rollouts of ``T`` steps of ``theta`` (no exploration)."""
        return self.flown(act, theta, n, T, seed, env_params)[0]


def episodic(rewards, mask, s: float):
    """``env.return_exp``: each rollout's return ``R_i`` (its counted steps' rewards) as one
    reward ``exp((R_i - max_j R_j) / s)`` at its last counted step, zero elsewhere."""
    counted = np.where(mask[..., None], rewards, 0.0)
    R = counted.sum(axis=(1, 2))
    out = np.zeros_like(rewards)
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size:
        last = mask.shape[1] - 1 - np.argmax(mask[rows, ::-1], axis=1)
        out[rows, last, 0] = np.exp((R[rows] - R[rows].max()) / s)
    return out


def gymnasium_env(env_id: str) -> Env:
    """The :class:`Env` of gymnasium's ``env_id`` (its sizes from a probe instance)."""
    try:
        import gymnasium as gym
    except ImportError:
        raise ParamError("env.name = 'gymnasium:...' needs gymnasium: pip install "
                         "gymnasium") from None
    try:
        probe = gym.make(env_id)
    except Exception as e:   # noqa: BLE001 - gymnasium's own errors for unknown or broken ids
        raise ParamError(f"env.name = 'gymnasium:{env_id}': gymnasium cannot make it "
                         f"({type(e).__name__}: {str(e).splitlines()[0][:160]})") from None
    spec = getattr(probe, "spec", None)
    length = getattr(spec, "max_episode_steps", None)
    try:
        # gymnasium's TimeLimit: CartPole-v1's 500 steps, Pendulum-v1's 200
        return host_env(f"gymnasium:{env_id}", env_id, probe.observation_space,
                        probe.action_space, length)
    finally:
        probe.close()


def host_env(name: str, spec: str, obs_space, act_space, length=None,
             pool: str = "gymnasium") -> Env:
    """The :class:`Env` named ``name`` of a simulator flown outside JAX (:class:`GymnasiumRollouts`
    of ``spec`` in ``pool``), sized by its spaces: a flat ``Box`` observation; a
    ``Discrete`` or flat ``Box`` action."""
    import gymnasium as gym

    if not isinstance(obs_space, gym.spaces.Box) or len(obs_space.shape) != 1:
        raise ParamError(f"env.name = {name!r}: a linear policy needs a flat Box "
                         f"observation, got {obs_space}")
    if isinstance(act_space, gym.spaces.Discrete):
        n = int(act_space.n)
        kind, size, low, high = ("threshold", 1, None, None) if n == 2 else ("argmax", n, None,
                                                                             None)
    elif isinstance(act_space, gym.spaces.Box) and len(act_space.shape) == 1:
        kind, size, low, high = "box", int(act_space.shape[0]), act_space.low, act_space.high
    else:
        raise ParamError(f"env.name = {name!r}: unsupported action space {act_space}")
    return Env(name=name, reset=_not_in_jax, step=_not_in_jax,
               params_type=GymParams, obs_size=int(math.prod(obs_space.shape)),
               action_size=size, check_params=_check, nonnegative=False,
               external=GymnasiumRollouts(spec, kind, low, high, pool),
               episode_length=int(length) if length else None)
