"""Test sets: a finished run's learned controllers flown on held-out models
(``mcem-jax test RUN --models FILE``).

A test set is a table of models (:func:`mcem_jax.core.randomize.read_models`: a CSV file with a
header of parameter names, a TOML file with ``[models]`` lists or a ``[grid]``). Every
learned controller (each variant and seed of the run) flies ``episodes`` deterministic
episodes of ``steps`` steps (no exploration) on every model, as one compiled program per
variant: a ``vmap`` over seeds, models and episodes of :func:`mcem_jax.experiments.evaluation.flights`.
Every controller and model flies the same keys (common random numbers: the sensor noise or
gusts a flight meets are the same for all, so the differences are the controllers'). A
flight that ends before ``steps`` is a crash (the helicopter) or a fall (RobBa).

:func:`fly_run` returns one :class:`Tested` per variant; :func:`write` makes ``test.csv``
(a row per variant, seed and model: mean, sd, worst and crashes of its episodes),
``test.json`` (per variant: the mean over models, the CVaR over models at 10% and 25%, the
worst model, crashes; and per model the seeds pooled) and ``test.png`` (return per model:
over the plane of two varied parameters, along one, or per model index).
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mcem_jax.core import scenarios
from mcem_jax.core.normalize import Normalized
from mcem_jax.core.randomize import nominal, read_models
from mcem_jax.experiments.evaluation import flights


class Tested(NamedTuple):
    """One variant's controllers on a test set: ``score`` and ``crashed`` are ``(S, K, n)``
    (seed, model, episode); ``models`` gives each model's parameters (``(K,)`` per name)."""

    run: object
    seeds: np.ndarray
    models: dict
    score: np.ndarray
    crashed: np.ndarray

    def model(self, k: int) -> dict:
        return {name: float(v[k]) for name, v in self.models.items()}

    def rows(self) -> list[dict]:
        """A row per seed and model: its episodes' mean, sd, worst and crashes."""
        out = []
        for s, seed in enumerate(self.seeds):
            for k in range(self.score.shape[1]):
                y = self.score[s, k]
                out.append(dict(variant=self.run.name, label=self.run.label, seed=int(seed),
                                model=k, **self.model(k), episodes=int(y.size),
                                mean=float(y.mean()), sd=float(y.std()), worst=float(y.min()),
                                crashes=int(self.crashed[s, k].sum())))
        return out

    def per_model(self) -> list[dict]:
        """A row per model, the seeds pooled: the mean over seeds of each seed's mean, the sd
        of those means over seeds, the worst episode, and crashes out of all episodes."""
        means = self.score.mean(axis=2)                                 # (S, K)
        return [dict(model=k, **self.model(k), mean=float(means[:, k].mean()),
                     sd_over_seeds=float(means[:, k].std()),
                     worst=float(self.score[:, k].min()),
                     crashes=int(self.crashed[:, k].sum()),
                     episodes=int(self.crashed[:, k].size))
                for k in range(self.score.shape[1])]

    def summary(self) -> dict:
        """The mean score over models (mean +- sd over seeds), the CVaR over models at 10% and
        25% (:func:`tail`), the worst model (lowest mean over seeds) and the crashes of all
        flights."""
        per_seed = self.score.mean(axis=(1, 2))                         # (S,)
        by_model = self.score.mean(axis=(0, 2))                         # (K,)
        worst = int(np.argmin(by_model))
        return dict(variant=self.run.name, label=self.run.label, seeds=int(self.seeds.size),
                    models=int(self.score.shape[1]), episodes_per_model=int(self.score.shape[2]),
                    mean=float(per_seed.mean()), sd_over_seeds=float(per_seed.std()),
                    **{f"cvar{round(100 * eps)}": tail(by_model, eps) for eps in TAILS},
                    worst_model=dict(model=worst, **self.model(worst),
                                     mean=float(by_model[worst])),
                    worst_episode=float(self.score.min()),
                    crashes=int(self.crashed.sum()), flights=int(self.crashed.size),
                    models_with_crashes=int(self.crashed.any(axis=(0, 2)).sum()))


TAILS = (0.1, 0.25)      # the CVaR levels a test set reports


def tail(values, eps: float) -> float:
    """The CVaR at level ``eps`` of ``values`` (one per model): the mean of the worst
    ``ceil(eps K)`` of the ``K`` (at least one; EPOpt's objective, Rajeswaran et al. 2017)."""
    v = np.sort(np.asarray(values, np.float64))
    return float(v[:int(scenarios.tail_size(eps, v.size))].mean())


_PROGRAMS: dict = {}


def _program(env, policy, episodes: int, steps: int, normalized: bool = False):
    """The compiled test of one variant: seeds x models x episodes, kept per environment and
    policy (a policy with a ``spec`` is known by it: each config builds its own object), so
    the variants of a run and the calls of a script compile it once per shape.
    ``normalized``: each seed's controller has its observation normaliser (``(shift,
    scale)``, vmapped with ``theta``)."""
    same = (policy.name, policy.n_params, policy.channel_of_param, policy.spec)
    key = (env, same if policy.spec is not None else policy, episodes, steps, normalized)
    if key not in _PROGRAMS:
        if len(_PROGRAMS) >= 32:
            _PROGRAMS.pop(next(iter(_PROGRAMS)))

        def one(controller, row, base, key):
            theta, norm = controller
            params = base._replace(**row)
            if norm is not None:
                params = Normalized(params, *norm)
            out = flights(env, policy, theta, key, params, n=episodes, T=steps)
            return out.score, out.crashed

        _PROGRAMS[key] = jax.jit(jax.vmap(jax.vmap(one, in_axes=(None, 0, None, None)),
                                          in_axes=(0, None, None, None)))
    return _PROGRAMS[key]


def _scores(run, thetas, models: dict, *, episodes: int, steps: int, seed: int = 0,
            norms=None):
    """``(score, crashed)``, each ``(S, K, n)``: controllers ``thetas`` ``(S, d)`` (with
    ``norms``, ``(shift (S, n), scale (S, n))``, their observation normalisers) flying
    ``episodes`` deterministic episodes of ``steps`` steps on each of the ``K`` models (the
    run's nominal parameters with ``models``' columns in place), all with ``key(seed)``."""
    base = jax.tree.map(jnp.asarray, nominal(run.hparams.env))
    columns = {name: jnp.asarray(v).astype(jnp.asarray(getattr(base, name)).dtype)
               for name, v in models.items()}
    fly = _program(run.env, run.policy, int(episodes), int(steps), norms is not None)
    dtype = jnp.result_type(float)
    norms = None if norms is None else tuple(jnp.asarray(x, dtype) for x in norms)
    score, crashed = fly((jnp.asarray(thetas, dtype), norms), columns, base,
                         jax.random.key(seed))
    return np.asarray(score), np.asarray(crashed)


def fly_controllers(run, thetas: dict, models, *, episodes: int = 10, steps: int | None = None,
                    seed: int = 0, norms: dict | None = None) -> Tested:
    """One variant's controllers ``{seed: theta}`` on a test set (a file or a table, see
    :func:`mcem_jax.core.randomize.read_models`); ``steps`` defaults to the run's
    ``train.eval_steps``; ``norms``: ``{seed: (shift, scale)}``, the controllers' observation
    normalisers (a run trained with ``normalize_obs``)."""
    if not isinstance(models, dict) or not all(isinstance(v, np.ndarray)
                                               for v in models.values()):
        models = read_models(models, run.env, nominal(run.hparams.env))
    seeds = np.array(sorted(thetas))
    stacked = None if norms is None else tuple(np.stack([norms[s][i] for s in seeds])
                                               for i in range(2))
    score, crashed = _scores(run, np.stack([thetas[s] for s in seeds]), models,
                             episodes=episodes, steps=steps or run.eval_steps, seed=seed,
                             norms=stacked)
    return Tested(run, seeds, models, score, crashed)


def fly_run(folder, models, *, episodes: int = 10, steps: int | None = None, seed: int = 0,
            env: str | None = None) -> list[Tested]:
    """Every variant of a finished ``mcem-jax run`` folder on a test set; ``env``: on another
    environment instead (the run's config with that ``env.name``, its other ``[env]`` values
    kept: a controller learned on an analytic model flown on the MJX robot)."""
    from mcem_jax.experiments.export import norms_of, read_run

    return [fly_controllers(run, thetas, models, episodes=episodes, steps=steps, seed=seed,
                            norms=norms_of(folder, run))
            for run, thetas in read_run(folder, on_env(env))]


def on_env(env: str | None) -> list[str]:
    """The overrides that fly a run on environment ``env`` (none for ``None``)."""
    return [] if env is None else [f"env.name={json.dumps(env)}"]


# ---------------------------------------------------------------------------------------------
# Files


def write(out: Path, tested: list[Tested], source: str = "") -> list[str]:
    """``test.csv``, ``test.json`` and ``test.png`` into ``out`` (each whole or not at all);
    returns their names."""
    from mcem_jax.experiments.plots import test_set
    from mcem_jax.training.files import write_text

    rows = [r for t in tested for r in t.rows()]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    write_text(out / "test.csv", buf.getvalue())
    report = {"models_file": str(source), "models": {n: v.tolist() for n, v in
                                                     tested[0].models.items()},
              "variants": [dict(t.summary(), per_model=t.per_model()) for t in tested]}
    write_text(out / "test.json", json.dumps(report, indent=1))
    test_set([(t.run.label, t.models, t.score.mean(axis=2), t.crashed.any(axis=(0, 2)))
              for t in tested], out / "test.png",
             title=f"{len(tested[0].score[0])} models of {Path(str(source)).name or 'a table'}")
    return ["test.csv", "test.json", "test.png"]


def summary_line(t: Tested) -> str:
    s = t.summary()
    w = s["worst_model"]
    where = ", ".join(f"{k} {v:g}" for k, v in w.items() if k not in ("model", "mean"))
    return (f"{t.run.label:<28s} mean {s['mean']:10.4g} +- {s['sd_over_seeds']:.3g} over "
            f"{s['models']} models ({s['seeds']} seeds x {s['episodes_per_model']} episodes); "
            f"CVaR 25% {s['cvar25']:.4g}, 10% {s['cvar10']:.4g}; "
            f"worst model {w['model']} ({where}) {w['mean']:.4g}; "
            f"{s['crashes']}/{s['flights']} flights ended early")
