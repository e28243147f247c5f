"""A learning session that outlives the process: ``ask`` and ``tell`` through files.

A robot's own program, in any language, drives the learner: ``mcem-jax ask`` writes the next
iteration's plan, the robot flies it, ``mcem-jax tell`` reads the rewards back. The session
folder holds everything; after every ``tell`` it is saved whole (:func:`mcem_jax.training.files.atomic`),
so a crash at any point loses nothing, and a restarted session goes on with the same numbers as
one that never stopped.

``config.toml``  the resolved config: one run, one seed (``train.seed``).
``state.npz``    the learner's state after the last ``tell``: every leaf of the method's state
                 by name (``state/theta``, ``state/buffer/...``), the pending plan
                 (``plan/...``) if an ``ask`` has not been told yet, and ``meta`` (JSON: the
                 config's fingerprint, the format version).
``plan.json``    the pending plan for the robot: ``iteration``, ``rollouts`` (m), ``steps`` (T),
                 ``exploration`` (``"step"`` or ``"episode"``), ``theta``, ``horizons`` (m: rollout
                 ``i`` takes steps ``0 .. horizons[i]``) and ``params`` (m x T x d, or m x 1 x d
                 with exploration per episode: the parameters to fly at each step).
``metrics.csv``  the schema of ``run``'s (:mod:`mcem_jax.experiments.records`): a row per iteration told
                 and one for the current parameters; counts cumulative, ``eval_return``
                 ``nan`` (the robot flies no evaluation).

With a line search (``algo.line_search`` on) an iteration is two asks and two tells: after the
rollouts' ``tell``, the next ``ask`` writes ``plan.json`` with ``kind = "line_search"``:
``points`` (J + 1 parameter vectors ``theta_k + j D``), each to be flown ``rollouts`` times for
``steps`` steps without exploration, and its results file has ``returns`` (the mean
undiscounted return of each point) instead of ``rewards``. The rollouts' plan has
``kind = "rollouts"``.

A results file (JSON, or NPZ with the same keys) has ``iteration`` (the plan's), ``rewards``
(per rollout, a list of its steps' rewards: a number, or a list of one per reward channel; a
rollout that ended early has fewer steps; steps past its horizon are ignored) and optionally
``failed`` (m booleans: rollouts to leave out). With ``algo.normalize_obs`` the plan also has
``obs_shift`` and ``obs_scale`` (the policy flies on ``(obs - obs_shift) * obs_scale``) and a
results file must have ``obs``: per rollout, the raw observation of each step it has a reward
for (the normaliser learns from them). The iteration's key is
``fold_in(key(train.seed), iteration)`` split as :func:`mcem_jax.training.program.make_step` splits it, so
a session fed the rollouts of the plan's keys learns what ``mcem-jax run`` learns.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mcem_jax.core.base import LinePlan, Plan, Results
from mcem_jax.core.randomize import models
from mcem_jax.experiments.config import load_runs
from mcem_jax.experiments.results import (SessionError, line_returns, read_results,  # noqa: F401
                                          rollout_results)
from mcem_jax.training.checkpoint import from_named, named_leaves
from mcem_jax.training.driver import jitted, tell_returns, tell_rollouts
from mcem_jax.training.files import atomic, atomic_together
from mcem_jax.training.program import iteration_keys, seed_keys
from mcem_jax.training.run import Run, identity

FORMAT = 1


def fingerprint(run: Run) -> str:
    """The resolved config's hash: a state file from another config is refused."""
    text = json.dumps(identity(run.resolved), sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _restored(template, data: dict, prefix: str, impl, path):
    """:func:`~mcem_jax.training.checkpoint.from_named` as JAX arrays, or one SessionError."""
    try:
        return jax.tree.map(jnp.asarray, from_named(template, data, prefix, impl))
    except ValueError as e:
        raise SessionError(f"{path}: {e}") from None


class Session:
    """One run's learner between ``ask`` and ``tell``; :func:`open_session` makes one."""

    def __init__(self, folder: Path, run: Run, source: str = ""):
        self.folder, self.run, self.source = folder, run, source
        self.alg = run.method.make(run.env, run.policy, run.config)
        if self.alg.ask is None:
            raise SessionError(f"algo.name = {run.method.name!r} has no ask/tell: a session needs "
                               "a method that learns from rollouts flown elsewhere")
        self.hp = jax.tree.map(jnp.asarray, run.hparams)
        self.key = seed_keys(run)[0]
        self.state = self.alg.init(jnp.asarray(run.theta0, jnp.result_type(float)))
        self.pending: Plan | LinePlan | None = None
        self.told = None                  # with a line search: tell's state, until tell_line
        self.told_row: dict = {}
        # the method's steps compiled, run by the driver's (mcem_jax.training.driver)
        self.jitted = jitted(self.alg)
        self._ask, self._ask_line = self.jitted.ask, self.jitted.ask_line

    # -- the state file ---------------------------------------------------------------------
    def save(self) -> None:
        with atomic(self.folder / "state.npz", "wb") as f:
            f.write(self._state_bytes())

    def _state_bytes(self) -> bytes:
        arrays = named_leaves(self.state, "state/")
        if isinstance(self.pending, LinePlan):
            arrays.update(named_leaves(self.told, "told/"))
            arrays.update(named_leaves(self.pending, "line/"))
        elif self.pending is not None:
            arrays.update(named_leaves(self.pending, "plan/"))
        arrays["meta"] = np.asarray(json.dumps(dict(format=FORMAT, told_row=self.told_row,
                                                    fingerprint=fingerprint(self.run),
                                                    source=self.source)))
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        return buf.getvalue()

    def load(self) -> None:
        path = self.folder / "state.npz"
        if not path.exists():
            raise SessionError(f"{path} is missing: the session's state (its config.toml is "
                               "there); put state.npz back, or move the folder away to start a "
                               "new session")
        try:
            with np.load(path) as z:
                data = {k: z[k] for k in z.files}
            meta = json.loads(str(data.pop("meta")))
        except Exception as e:          # a truncated or foreign file: one line, not a traceback
            raise SessionError(f"{path}: not a session state file ({type(e).__name__})") from None
        if meta.get("fingerprint") != fingerprint(self.run):
            raise SessionError(f"{path} is from another config than {self.folder / 'config.toml'}")
        impl = jax.random.key_impl(self.key)
        self.state = _restored(self.state, data, "state/", impl, path)
        # a pending plan's structure is ask's (ask_line's) output, traced, not compiled
        key = self.iteration_key(0)
        if "line/iteration" in data:
            self.told = _restored(self.state, data, "told/", impl, path)
            self.told_row = meta.get("told_row", {})
            shape = jax.eval_shape(self._ask_line, self.state, self.told, key, self.hp)
            self.pending = _restored(shape, data, "line/", impl, path)
        if "plan/iteration" in data:
            shape = jax.eval_shape(self._ask, self.state, key, self.hp)
            if "plan/key" not in data:          # Plan.key is optional (a method of one's own)
                shape = shape._replace(key=None)
            self.pending = _restored(shape, data, "plan/", impl, path)

    # -- ask and tell -------------------------------------------------------------------------
    def iteration_key(self, iteration: int):
        """The key ``update`` gets at this iteration in :func:`mcem_jax.training.program.make_step`."""
        return iteration_keys(self.key, iteration)[1]

    def ask(self) -> Plan:
        """The pending plan, or a new one (saved before it is returned)."""
        if self.pending is None:
            it = int(self.state.iteration)
            self.pending = self._ask(self.state, self.iteration_key(it), self.hp)
            self.save()
        self._write_plan()
        return self.pending

    def tell(self, results: dict) -> dict:
        """Check ``results`` against the pending plan, update, save; the iteration's metrics
        (with a line search, after the rollouts: ``line_search = "pending"``, and the next ask
        hands out the points to evaluate)."""
        if self.pending is None:
            raise SessionError("no plan is pending: run ask first")
        it = int(self.pending.iteration)
        searched = isinstance(self.pending, LinePlan)   # line_metrics gives its step_norm
        if searched:
            returns = self.check_returns(results)
            theta_k = self.state.theta
            # the line search's rollouts and steps count, as in the compiled update (the file
            # gives mean returns only: each evaluation is counted at ls_steps steps)
            self.state, row = tell_returns(self.jitted, self.state, self.told, self.pending,
                                           returns, None, self.told_row, self.hp)
            row = {k: v if k == "theta_k" else float(np.asarray(v)) for k, v in row.items()}
            self.told, self.told_row = None, {}
        else:
            told, metrics, line = tell_rollouts(self.jitted, self.state, self.pending,
                                                self.check(results), self.iteration_key(it),
                                                self.hp)
            row = {"iteration": it, **{k: float(np.asarray(v))
                                       for k, v in metrics.items() if np.size(v) == 1}}
            row["theta_k"] = np.asarray(self.pending.theta).tolist()
            if line is not None:
                self.told, self.told_row, self.pending = told, row, line
                self.save()
                return dict(row, line_search="pending")
            self.state = told
        theta_k = np.asarray(row.pop("theta_k"))
        if not searched:                    # the EM step, taken
            row["step_norm"] = float(np.linalg.norm(np.asarray(self.state.theta) - theta_k))
        row["theta"] = " ".join(f"{v:.9g}" for v in np.asarray(self.state.theta))
        self.pending = None
        # both files or neither (a full disk); metrics.csv first: a kill between the two leaves
        # the plan pending, and its tell again replaces the rows
        atomic_together([(self.folder / "metrics.csv", self._metrics_text(row, theta_k)),
                         (self.folder / "state.npz", self._state_bytes())])
        return row

    def _metrics_text(self, row: dict, theta_k) -> str:
        """``metrics.csv`` in the schema of ``run``'s (:mod:`mcem_jax.experiments.records`): iteration
        ``k``'s row (``theta_k``, the counts before it, its rollouts' return) in place of any
        earlier row of ``k`` or later, and row ``k + 1`` (``theta_{k+1}``, the counts after
        it), as text (written by tell with the state): a tell repeated after a crash adds no
        row."""
        from mcem_jax.experiments.records import header
        from mcem_jax.experiments.records import row as record

        path = self.folder / "metrics.csv"
        k = int(row["iteration"])
        kept, before = [], (0, 0)
        if path.exists():
            try:
                with open(path, newline="", encoding="utf-8") as f:
                    old = list(csv.reader(f))[1:]
                kept = [r for r in old if int(r[2]) < k]
                prior = [r for r in old if int(r[2]) == k]
                if prior:
                    before = (int(prior[0][3]), int(prior[0][4]))
            except (OSError, ValueError, IndexError, csv.Error, UnicodeDecodeError) as e:
                raise SessionError(f"{path}: not a session metrics.csv ({type(e).__name__}); "
                                   "move it away to start the file anew") from None
        name, seed = self.run.name, self.run.seed
        per = (row.get("sigma"), row.get("step_norm"))
        now = record(name, seed, k, before[0], before[1], None, row.get("explore_return"),
                     theta_k, per_update=per)
        used = (before[0] + int(row.get("rollouts", 0)), before[1] + int(row.get("env_steps", 0)))
        after = record(name, seed, k + 1, used[0], used[1], None, None,
                       np.asarray(self.state.theta), per_update=(None, None))
        out = io.StringIO()
        w = csv.writer(out, lineterminator="\n")
        w.writerow(header(np.size(theta_k)))
        w.writerows(kept + [now, after])
        return out.getvalue()

    def check_returns(self, results: dict):
        """A line search's results against the pending line plan (:func:`.results.line_returns`)."""
        return line_returns(self.pending, results)

    def check(self, results: dict) -> Results:
        """A rollouts' results file against the pending plan (:func:`.results.rollout_results`)."""
        return rollout_results(self.pending, self.run, results)

    def _write_plan(self) -> None:
        p = self.pending
        if isinstance(p, LinePlan):
            plan = dict(iteration=int(p.iteration), kind="line_search",
                        points=np.asarray(p.points).tolist(), rollouts=int(p.rollouts),
                        steps=int(p.steps), **_norm_entries(p.norm))
            if p.scenario_keys is not None:   # evaluation rollout r of every point: this model
                plan["models"] = self._models(models(p.scenario_keys, self.hp.env))
            with atomic(self.folder / "plan.json") as f:
                json.dump(plan, f)
            return
        params = p.parameters()
        plan = dict(iteration=int(p.iteration), kind="rollouts", rollouts=int(params.shape[0]),
                    steps=int(p.steps),
                    exploration="episode" if params.shape[1] == 1 else "step",
                    theta=np.asarray(p.theta).tolist(),
                    horizons=np.asarray(p.horizons).tolist(), params=params.tolist(),
                    **_norm_entries(p.norm))
        if p.models is not None:        # [env.randomize]: the model each rollout must fly
            plan["models"] = self._models(p.models)
        if p.scenario is not None:      # shared scenarios: which of the K each rollout flies
            idx = np.asarray(p.scenario)
            plan["scenario"] = idx.tolist()
            first = [int(np.argmax(idx == g)) for g in range(int(idx.max()) + 1)]
            plan["scenarios"] = [{name: column[i] for name, column in plan["models"].items()}
                                 for i in first]
        with atomic(self.folder / "plan.json") as f:
            json.dump(plan, f)

    def _models(self, drawn) -> dict:
        """The drawn fields of stacked models, ``{name: [value per rollout]}``."""
        env = self.hp.env
        return {name: np.asarray(getattr(drawn, name)).tolist()
                for name in sorted(set(env.dists) | set(env.rows))}


def _norm_entries(norm) -> dict:
    """A plan's observation normaliser for the robot: fly the policy on ``(obs - obs_shift) *
    obs_scale`` (``algo.normalize_obs``); nothing without one."""
    if norm is None:
        return {}
    return dict(obs_shift=np.asarray(norm[0]).tolist(), obs_scale=np.asarray(norm[1]).tolist())


@contextlib.contextmanager
def locked(folder):
    """The session folder to oneself (``SESSION/.lock``): a second ``ask`` or ``tell`` waits,
    then loads what the first saved, so no iteration is told twice. A folder that cannot be
    made or used is one :class:`SessionError` line."""
    from mcem_jax.training.files import OutputError, folder_lock

    folder = Path(folder)
    if folder.is_symlink() and not folder.exists():
        raise SessionError(f"session folder {folder} is a symbolic link to nothing")
    if folder.exists() and not folder.is_dir():
        raise SessionError(f"session folder {folder} is a file, not a folder")
    try:
        with folder_lock(folder / ".lock", lambda line: print(line, file=sys.stderr, flush=True),
                         "another ask or tell"):
            yield
    except OutputError as e:
        raise SessionError(f"session folder {folder}: {e}") from None


def open_session(folder, config=None, overrides=()) -> Session:
    """The session in ``folder``: made from ``config`` (a TOML path) the first time, then
    loaded from ``folder/config.toml`` and ``state.npz``."""
    folder = Path(folder)
    saved = folder / "config.toml"
    if saved.is_file():
        if config is not None:
            raise SessionError(f"{folder} already holds a session: leave out --config")
        source = _source(folder)
        if source and source not in sys.path:
            sys.path.insert(0, source)      # a module beside the original config is found
        runs = load_runs(saved)
        session = Session(folder, runs[0], source)
        session.load()
        return session
    state = folder / "state.npz"
    if state.exists() or (folder / "metrics.csv").exists():
        # a session whose config.toml is gone: starting anew would write over what was told
        what = "state.npz" if state.exists() else "metrics.csv"
        raise SessionError(f"{folder} holds a session's {what}{_told(state)} but no "
                           f"config.toml: put its config back as {saved} "
                           "(the resolved config it started with) to go on, or move the folder "
                           "away to start a new session; nothing was changed")
    if config is None:
        raise SessionError(f"{folder} holds no session yet: give --config CONFIG to start one")
    runs = load_runs(config, list(overrides) + ["train.seeds=1"])
    if len(runs) != 1:
        raise SessionError(f"a session learns one run: {config} has {len(runs)} variants")
    import tomli_w

    from mcem_jax.training.run import resolved_table
    session = Session(folder, runs[0], str(Path(config).resolve().parent))
    folder.mkdir(parents=True, exist_ok=True)
    with atomic(saved) as f:
        f.write(tomli_w.dumps(resolved_table(runs[0])))
    session.save()
    return session


def _told(state: Path) -> str:
    """`` (N iterations told)`` from a state file, or ``""`` when it cannot be read."""
    try:
        with np.load(state) as z:
            return f" ({int(z['state/iteration'])} iteration(s) told)"
    except Exception:                     # noqa: BLE001 - the count is only a courtesy
        return ""


def _source(folder: Path) -> str:
    """The folder of the config the session was started from ('' if unknown)."""
    try:
        with np.load(folder / "state.npz") as z:
            return json.loads(str(z["meta"])).get("source", "")
    except Exception:
        return ""                         # load() reports a bad state file with its own line


