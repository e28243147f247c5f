"""The method contract's shape: imports run one way, the config reader knows no method's keys,
every registered method emits Metrics, and the flags mean what they say."""

import ast
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcem_jax import EMConfig, EMHParams, make_em
from mcem_jax.cli import main
from mcem_jax.core.base import Metrics, registered_methods
from mcem_jax.core.policies import linear
from mcem_jax.envs import Env
from mcem_jax.envs.brax_adapter import from_brax
from mcem_jax.experiments.config import load_runs

ROOT = Path(__file__).resolve().parents[1] / "mcem_jax"


def imports_of(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
    return out


# the floors of the engine, bottom up (docs/design.md, "Layers"): a module imports only its own
# floor's and lower floors' modules, and a floor's modules import one another without a loop
FLOORS = ("core", "methods", "training", "experiments", "cli")


def engine_modules() -> dict[str, Path]:
    out = {}
    for f in sorted(ROOT.rglob("*.py")):
        parts = f.relative_to(ROOT.parent).with_suffix("").parts
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = f
    return out


def engine_imports(name: str, f: Path, known) -> set[str]:
    """The engine modules ``name`` imports (``from mcem_jax.x import y`` counts ``mcem_jax.x.y``
    when that is a module), at any depth of the file."""
    out = set()
    for node in ast.walk(ast.parse(f.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("mcem_jax"):
            for a in node.names:
                sub = f"{node.module}.{a.name}"
                out.add(sub if sub in known else node.module)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.startswith("mcem_jax"))
    return out - {name}


def floor_of(name: str) -> int | None:
    parts = name.split(".")
    return FLOORS.index(parts[1]) if len(parts) > 1 and parts[1] in FLOORS else None


def test_every_engine_module_lives_on_a_floor_and_imports_only_down():
    mods = engine_modules()
    outside = {m for m in mods if floor_of(m) is None} - {"mcem_jax", "mcem_jax._moved",
                                                          "mcem_jax._version"}
    assert not outside, outside
    graph = {}
    for name, f in mods.items():
        if floor_of(name) is None:
            continue
        imps = engine_imports(name, f, mods)
        assert all(i == "mcem_jax._version" or floor_of(i) is not None for i in imps), (
            name, "imports a path that names no floor (an old path?)", imps)
        up = {i for i in imps if i != "mcem_jax._version" and floor_of(i) > floor_of(name)}
        assert not up, (name, "imports up", up)
        graph[name] = {i for i in imps if i in mods and floor_of(i) == floor_of(name)}
    # no loop within a floor: every module can be taken once its imports are
    left = dict(graph)
    while left:
        ready = [m for m, deps in left.items() if not (deps - {m}) & left.keys()]
        assert ready, ("an import loop among", sorted(left))
        for m in ready:
            del left[m]


def test_the_floors_say_what_they_hold_and_the_methods_stay_apart():
    for floor in FLOORS:
        doc = ast.get_docstring(ast.parse((ROOT / floor / "__init__.py").read_text()))
        assert doc and f"Floor {FLOORS.index(floor) + 1}" in doc, floor
    mods = engine_modules()
    for name, f in mods.items():
        imps = engine_imports(name, f, mods)
        if name.startswith("mcem_jax.methods.baselines"):
            assert not any(i.startswith("mcem_jax.methods.em") for i in imps), (name, imps)
        if name.startswith("mcem_jax.methods.em"):
            assert not any(i.startswith("mcem_jax.methods.baselines") for i in imps), (name, imps)


def test_the_paths_from_before_the_layers_are_the_same_modules():
    import importlib

    from mcem_jax._moved import MOVED, new_path
    assert len(MOVED) >= 30
    for old in sorted(MOVED) + ["accel.elite", "baselines.cem", "algorithms.em"]:
        assert importlib.import_module(f"mcem_jax.{old}") is importlib.import_module(
            new_path(f"mcem_jax.{old}")), old
    from mcem_jax.train import train as old_train
    from mcem_jax.training.loop import train
    assert old_train is train
    assert new_path("mcem_jax.core.rollout") is None and new_path("mcem_jax.baselines_x") is None


def test_imports_run_one_way_between_the_engine_and_the_environments():
    """The engine (mcem_jax/) imports nothing from envs/ (it finds environments by name:
    registry.BUILTIN_ENVS, ENV_FAMILIES); envs/ import the engine's protocols and policy
    families only, never a layer that trains or configures."""
    for f in ROOT.rglob("*.py"):
        assert not any(i == "mcem_jax.envs" or i.startswith("mcem_jax.envs.")
                       for i in imports_of(f)), (f, imports_of(f))
    protocols = ("mcem_jax.core.environment", "mcem_jax.core.policies", "mcem_jax.envs.")
    envs = sorted((ROOT.parent / "envs").glob("*.py"))
    assert len(envs) > 5
    for f in envs:
        engine = {i for i in imports_of(f) if i.startswith("mcem_jax")}
        assert all(i.startswith(protocols) for i in engine), (f, engine)
    core = ROOT / "core"
    assert not any(i.startswith("mcem_jax") and i != "mcem_jax.core.base"
                   for i in imports_of(core / "policies.py") | imports_of(core / "environment.py"))


def test_the_config_reader_holds_no_method_specific_key():
    tree = ast.parse((ROOT / "experiments" / "config.py").read_text())
    strings = {n.value for n in ast.walk(tree) if isinstance(n, ast.Constant)
               and isinstance(n.value, str)}
    keys = {k for m in registered_methods().values() for k in m.options} - {"rollouts", "sigma"}
    assert keys and not keys & strings, keys & strings


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(registered_methods()))
def test_every_method_runs_on_the_default_config_and_emits_metrics(name):
    run = load_runs("configs/synthetic.toml" if Path("configs").exists() else
                    str(ROOT.parent / "configs/synthetic.toml"),
                    [f'algo.name="{name}"', "train.seeds=1"])[0]
    alg = run.method.make(run.env, run.policy, run.config)
    state, metrics = jax.jit(alg.update)(alg.init(run.theta0), jax.random.key(0), run.hparams)
    assert isinstance(metrics, Metrics)
    assert int(metrics.rollouts) >= run.config.rollouts and int(metrics.env_steps) > 0
    assert not bool(metrics.negative_reward) and not bool(metrics.no_reward)


def test_no_reward_means_zero_reward_and_negative_reward_is_not_no_reward():
    class P(NamedTuple):
        value: float = 0.0

    env = Env(name="constant", reset=lambda k, p: (jnp.zeros(()), jnp.ones(1)),
              step=lambda s, a, k, p: (s, jnp.ones(1), jnp.full((1,), p.value), jnp.bool_(False)),
              params_type=P, obs_size=1, action_size=1)
    alg = make_em(env, linear(1), EMConfig(rollouts=4, T_max=5))
    update = jax.jit(alg.update)
    flags = {}
    for value in (0.0, -1.0, 1.0):
        state, m = update(alg.init(np.ones(1)), jax.random.key(0),
                          EMHParams(0.9, 0.99, np.ones(1), P(value)))
        flags[value] = (bool(m.no_reward), bool(m.negative_reward), float(state.theta[0]))
    assert flags[0.0][:2] == (True, False) and flags[0.0][2] == 1.0
    assert flags[-1.0][:2] == (False, True) and flags[-1.0][2] == 1.0
    assert flags[1.0][:2] == (False, False) and flags[1.0][2] != 1.0


class FakeBraxState(NamedTuple):
    obs: jax.Array
    reward: jax.Array
    done: jax.Array


class FakeBrax:
    """What from_brax reads of a brax environment: sizes, reset(rng), step(state, action)."""

    observation_size = 3
    action_size = 1

    def __init__(self, reward=1.0):
        self.r = reward

    def reset(self, rng):
        return FakeBraxState(jnp.zeros(3), jnp.zeros(()), jnp.zeros(()))

    def step(self, state, action):
        return FakeBraxState(state.obs + action[0], jnp.asarray(self.r), jnp.zeros(()))


def test_from_brax_reads_and_checks_the_sizes():
    env = from_brax(FakeBrax, "fake")
    assert (env.obs_size, env.action_size) == (3, 1)
    wrong = from_brax(FakeBrax, "fake", obs_size=4, action_size=1)
    with pytest.raises(ValueError, match="obs_size = 4, but the brax environment has 3"):
        wrong.reset(jax.random.key(0), None)


def test_negative_brax_rewards_with_em_are_the_one_line_error(tmp_path, capsys, monkeypatch):
    mod = tmp_path / "fake_brax_env.py"
    mod.write_text("from mcem_jax.envs.brax_adapter import from_brax\n"
                   "from test_contract import FakeBrax\n"
                   "ENV = from_brax(lambda: FakeBrax(-1.0), 'fake_negative')\n")
    cfg = tmp_path / "neg.toml"
    cfg.write_text('[env]\nname = "fake_brax_env:ENV"\n[algo]\nname = "power"\nrollouts = 4\n'
                   'H = 5\n[train]\niterations = 2\nseeds = 1\neval_steps = 5\n')
    assert main(["run", str(cfg), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "negative reward at iteration 0" in err[0], err
