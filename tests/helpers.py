"""Shared pieces for the tests: a direct (double-sum) E-step and small envs."""

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from mcem_jax.envs.base import Env


def direct_update(theta, eps, rewards, horizons, b, elite_mask=None):
    """The M-step written as the thesis writes it, with the double sum over t and tau.

    eps (m, T, d), rewards (m, T), horizons (m,), b (T,) weights b(tau).
    theta + [sum_i 1/(T_i+1) sum_t Q_it eps_it] / [sum_i 1/(T_i+1) sum_t Q_it],
    Q_it = sum_{tau=t}^{T_i} b(tau) r_{i,tau}.
    """
    eps, rewards, b = map(np.asarray, (eps, rewards, b))
    m, T, d = eps.shape
    num, den = np.zeros(d), 0.0
    for i in range(m):
        if elite_mask is not None and not elite_mask[i]:
            continue
        Ti = int(horizons[i])
        w = 1.0 / (Ti + 1)
        for t in range(Ti + 1):
            Q = sum(b[tau] * rewards[i, tau] for tau in range(t, Ti + 1))
            num += w * Q * eps[i, t]
            den += w * Q
    return np.asarray(theta) + num / den


def power_update(theta, eps, rewards):
    """PoWER (Kober & Peters): theta + sum_i sum_t Q_it eps_it / sum_i sum_t Q_it, Q_it = sum_{tau>=t} r."""
    eps, rewards = np.asarray(eps), np.asarray(rewards)
    Q = np.cumsum(rewards[:, ::-1], axis=1)[:, ::-1]            # reward-to-go, (m, H)
    return np.asarray(theta) + np.einsum("mt,mtd->d", Q, eps) / Q.sum()


class CountParams(NamedTuple):
    bad_after: int = 1000     # from this step on the reward is `bad_value`
    bad_value: float = 0.0
    offset: float = 0.0       # added to every reward (negative makes rewards negative)


def _count_reset(key, params):
    return jnp.zeros(()), jnp.array([1.0, 0.5])


def _count_step(t, action, key, params):
    r = 1.0 + jnp.sin(t) ** 2 + 0.1 * jnp.reshape(action, ()) + params.offset
    r = jnp.where(t >= params.bad_after, params.bad_value, r)
    return t + 1, jnp.array([1.0, 0.5]), r[None], jnp.zeros((), bool)


# A deterministic toy environment whose reward depends on the step index and the action.
COUNT_ENV = Env(name="count", reset=_count_reset, step=_count_step, params_type=CountParams,
                obs_size=2, action_size=1)


class QuadParams(NamedTuple):
    peak: float = 3.3     # the action with the highest reward


def _quad_reset(key, params):
    return jnp.zeros(()), jnp.ones((1,))


def _quad_step(t, action, key, params):
    a = jnp.reshape(action, ())
    return t + 1, jnp.ones((1,)), (1.0 / (1.0 + (a - params.peak) ** 2))[None], jnp.zeros((), bool)


# Deterministic: observation 1, action theta (+ eps), reward 1 / (1 + (a - peak)^2), so the
# return of theta without exploration over H steps is H / (1 + (theta - peak)^2).
QUAD_ENV = Env(name="quad", reset=_quad_reset, step=_quad_step, params_type=QuadParams,
               obs_size=1, action_size=1)


def reward_to_go(rewards, horizons, b):
    """Q_it = sum_{tau=t}^{T_i} b(tau) r_{i,tau} (zero after T_i); rewards (m, T)."""
    rewards, b = np.asarray(rewards), np.asarray(b)
    m, T = rewards.shape
    live = np.arange(T)[None] <= np.asarray(horizons)[:, None]
    w = np.where(live, b[None] * rewards, 0.0)
    return np.cumsum(w[:, ::-1], axis=1)[:, ::-1]


def em_stats(env, policy, b0, rho, dtype=jnp.float32, second_moment=False):
    """The E-step's reducer for ``rollout(s)``: per-rollout ``RolloutStats`` with weights
    ``b(t) = b0 rho^t``."""
    from mcem_jax.core.statistics import em_reducer
    return em_reducer(jnp.asarray(b0, dtype), jnp.asarray(rho, dtype), policy.channel_of_param,
                      policy.n_params, env.num_rewards, dtype, second_moment=second_moment)


# A two-iteration MCEM run of the synthetic problem, small enough to run in a few seconds.
TINY_MCEM = """
[env]
name = "synthetic"
[algo]
name = "mcem"
rollouts = 6
T_max = 10
[train]
iterations = 2
seeds = 2
eval_rollouts = 2
eval_steps = 10
"""


def one_error_line(capsys) -> str:
    """The one line ``mcem-jax`` wrote on stderr, which must be its error line."""
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("mcem-jax: error: "), err
    return err[0]


def assert_one_line_refusal(cfg: dict, message: str, tmp_path, capsys) -> None:
    """``cfg`` (a config table) is refused by ``load_runs`` with ``message``, and by ``mcem-jax
    run`` with exit code 2 and one line on stderr that holds ``message``."""
    import re

    import pytest
    import tomli_w

    from mcem_jax.cli import main
    from mcem_jax.experiments.config import ConfigError, load_runs

    with pytest.raises(ConfigError, match=re.escape(message)):
        load_runs(cfg)
    path = tmp_path / "bad.toml"
    path.write_text(tomli_w.dumps(cfg))
    assert main(["run", str(path), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err


def trained_after_an_interrupt(run, folder, at: int = 2):
    """``run`` trained with a checkpoint folder, interrupted by SIGINT's flag raised from
    inside the loop (a watch at iteration ``at``, which saves a checkpoint and stops), then
    trained again from it: the resumed result, and the checkpoint files the interrupt left."""
    import signal

    import pytest

    from mcem_jax.training import signals
    from mcem_jax.training.checkpoint import Checkpoints
    from mcem_jax.training.loop import train

    ck = Checkpoints(folder, every=1e9)

    def stop(p, it, metrics):
        if it == at:
            signals._requested.append(signal.SIGINT)

    with signals.handled():
        with pytest.raises(signals.Interrupted):
            train(run, progress=False, watch=stop, checkpoint=ck)
    left = sorted(folder.glob("*.it-*.npz"))
    return train(run, progress=False, checkpoint=ck), left


def budget_between(full, lo: int = 3, gap: int = 1):
    """A budget of environment steps that ``full``'s (an unbudgeted result's) seeds spend at
    iterations at least ``gap`` apart, and each seed's iteration ``c`` after the update that
    spent it."""
    import numpy as np

    used = np.asarray(full["env_steps"])
    for i in range(lo, used.shape[1] - 1):
        b = int(used[:, i].max())
        c = np.argmax(used >= b, axis=1)
        if c.max() - c.min() >= gap and c.max() < used.shape[1] - 1:
            return b, c
    raise AssertionError("no budget that the seeds spend at different iterations")


def assert_held(got, full, b: int, c) -> None:
    """``got`` (trained with budget ``b``) is ``full`` up to each seed's iteration ``c``, then
    holds there: theta_c, its evaluation, no more steps; training ended when the last seed
    spent the budget."""
    import numpy as np

    n = int(c.max())
    assert got["iteration"][-1] == n and np.all(got["env_steps"][:, -1] >= b)
    for s, cs in enumerate(c):
        for key in ("theta", "eval_return", "env_steps", "rollouts"):
            np.testing.assert_array_equal(got[key][s, :cs + 1], full[key][s, :cs + 1],
                                          err_msg=f"{key}, seed {s}")
            np.testing.assert_array_equal(
                got[key][s, cs:], np.repeat(full[key][s, cs:cs + 1], n + 1 - cs, 0),
                err_msg=f"{key} held, seed {s}")


def full_disk(monkeypatch, *names: str) -> set:
    """Putting a file of one of ``names`` in place (``files.atomic``'s ``os.replace``) fails as
    on a full disk; returns the set of names, which the caller may change (empty: no failure)."""
    import errno
    import os
    from pathlib import Path

    import mcem_jax.training.files as files

    victims, real = set(names), files.os.replace

    def full(src, dst):
        if Path(dst).name in victims:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(src, dst)
    monkeypatch.setattr(files.os, "replace", full)
    return victims


_flyers: dict = {}


def flown(env, policy, theta, sigma, horizons, keys, env_params, reducer=None, **kw):
    """``mcem_jax.core.rollout.rollouts`` compiled once per environment, policy, reducer and
    static setting (run eagerly, each of its loops compiles alone: several times the time).
    Array arguments (``scenario``, ``eps``) are traced, the rest static."""
    import jax

    from mcem_jax.core.rollout import rollouts

    traced = {k: v for k, v in kw.items() if isinstance(v, (jax.Array, np.ndarray))}
    static = tuple(sorted((k, v) for k, v in kw.items() if k not in traced))
    key = (env, policy, reducer, static, tuple(sorted(traced)))
    if key not in _flyers:
        _flyers[key] = jax.jit(lambda th, sg, h, ks, p, tr: rollouts(
            env, policy, th, sg, h, ks, p, reducer, **dict(static), **tr))
    return _flyers[key](theta, sigma, horizons, keys, env_params, traced)
