"""The flyer of rollouts flown outside JAX (``Env.external``, e.g. a gymnasium vector
environment) for the training loop (:mod:`mcem_jax.training.loop`): each member's iteration
through :func:`mcem_jax.training.driver.iterate`, its rollouts and evaluations on the host.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mcem_jax.core.normalize import norm_of, stacked_norm
from mcem_jax.training import budget
from mcem_jax.training import flights
from mcem_jax.training.driver import iterate, jitted
from mcem_jax.training.program import fetch, iteration_keys, seed_keys
from mcem_jax.training.run import Run, TrainingError


class External:
    """The members' iterations flown outside JAX (``Env.external``), one member and one
    iteration at a time through :func:`mcem_jax.training.driver.iterate` (the method's compiled
    ``ask``/``tell`` and line search), rollouts and evaluations on the host. The keys are
    those of the compiled loop (:func:`iteration_keys`)."""

    K = 1

    def __init__(self, runs: list[Run]):
        run = runs[0]
        alg = run.method.make(run.env, run.policy, run.config)
        if alg.ask is None:
            raise TrainingError(f"[{run.name}] environment '{run.env.name}' runs outside JAX, "
                                f"which needs a method with ask/tell; '{run.method.name}' "
                                "has none")
        self.runs, self.alg = runs, jitted(alg)
        self.flyer = flights.flyer(run.env, run.policy, run.flights)
        self.members = []
        for r in runs:
            keys = seed_keys(r)
            hp = jax.tree.map(jnp.asarray, r.hparams)
            self.members.append([(keys[s], hp, self.alg.init(
                jnp.asarray(r.theta0, jnp.result_type(float)))) for s in range(r.seeds)])

    def close(self) -> None:
        """Stop the worker processes or Ray actors that flew the rollouts."""
        self.flyer.close()

    def host_state(self):
        """Every member's state stacked on one axis, as the compiled loop checkpoints it."""
        return jax.tree.map(lambda *x: np.stack([np.asarray(v) for v in x]),
                            *[st for mine in self.members for _, _, st in mine])

    template = host_state

    def restore(self, host) -> None:
        flat = [jax.tree.map(lambda x, i=i: jnp.asarray(x[i]), host)
                for i in range(sum(len(m) for m in self.members))]
        self.members = [[(key, hp, flat.pop(0)) for key, hp, _ in mine]
                        for mine in self.members]

    def _evaluated(self, r: Run, key, hp, state):
        return self.flyer.evaluate(state.theta, r.eval_rollouts, r.eval_steps, key, hp,
                                   norm_of(state))[0]

    def dispatch(self, it: int, k: int, held, rows) -> list:
        """Iteration ``it`` (``k`` is 1) of every member; a held member flies nothing once it
        has its held row (before that, theta's evaluation, to make one)."""
        per = []
        for p, r in enumerate(self.runs):
            out = []
            for s, (key, hp, state) in enumerate(self.members[p]):
                k_eval, k_update = iteration_keys(key, it)
                if held[p][s]:              # no update (mcem_jax.training.budget.hold)
                    got = budget.held_row(rows, p, s, r.env_steps)
                    out.append(got or dict(
                        budget.member(rows[-1][p], s), theta=np.asarray(state.theta),
                        eval_return=np.float32(self._evaluated(r, k_eval, hp, state))))
                    continue
                eval_return = self._evaluated(r, k_eval, hp, state)
                told, m = iterate(self.alg, state, k_update, hp, self.flyer)
                out.append(dict(jax.device_get(m), eval_return=np.float32(eval_return),
                                theta=np.asarray(state.theta)))
                self.members[p][s] = (key, hp, told)
            per.append({name: np.stack([np.asarray(o[name]) for o in out]) for name in out[0]})
        return [per]

    def final_returns(self, n: int, needed) -> list:
        """theta_N's evaluation with iteration N's key, for the members in ``needed``."""
        return [np.array([self._evaluated(r, iteration_keys(key, n)[0], hp, st)
                          if needed[p][s] else np.nan
                          for s, (key, hp, st) in enumerate(self.members[p])], np.float32)
                for p, r in enumerate(self.runs)]

    def final(self):
        thetas, norms = [], []
        for mine in self.members:
            states = [st for _, _, st in mine]
            thetas.append(np.stack([np.asarray(st.theta) for st in states]))
            norm = stacked_norm(jax.tree.map(lambda *x: jnp.stack(x), *states))
            norms.append(None if norm is None else fetch(norm))
        return thetas, norms
