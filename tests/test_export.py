"""The exported controller: a NumPy-only loader that acts as the engine's policy does."""

import importlib.util
import json
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest

from mcem_jax.cli import main
from mcem_jax.experiments.config import load_runs
from mcem_jax.experiments.export import describe
from mcem_jax.experiments.numpy_controller import Controller

LOADER = "mcem_jax/experiments/numpy_controller.py"

# every built-in policy family, and each environment's default policy, with an observation
# scale that reaches the squashing and clipping
CASES = [
    ({"env": {"name": "synthetic"}}, 5.0),                                     # sigmoid_linear
    ({"env": {"name": "synthetic"}, "policy": {"name": "linear", "clip": 0.3}}, 3.0),
    ({"env": {"name": "helicopter"}}, 2.0),                                    # helicopter_blocks
    ({"env": {"name": "robba"}}, 1.0),                                         # robba's linear
    ({"env": {"name": "movement_primitive"}}, 1.0),
    ({"env": {"name": "gymnasium:CartPole-v1"}, "policy": {"name": "linear"},
      "algo": {"name": "power"}}, 1.0),                                        # threshold
    ({"env": {"name": "gymnasium:Acrobot-v1"}, "algo": {"name": "power"}}, 1.0),   # argmax
    ({"env": {"name": "gymnasium:Pendulum-v1"}, "algo": {"name": "power"}}, 3.0),  # box
    ({"env": {"name": "robba"}, "policy": {"name": "mlp", "hidden": [8, 5],
                                           "activation": "relu"}}, 1.0),
    ({"env": {"name": "helicopter"}, "policy": {"name": "mlp", "hidden": 6, "activation": "elu",
                                                "squash": "tanh", "bound": 0.7}}, 2.0),
    ({"env": {"name": "synthetic"}, "policy": {"name": "mlp", "squash": "clip",
                                               "bound": 0.2}}, 2.0),
    ({"env": {"name": "synthetic"}, "policy": {"name": "rbf", "n": 4}}, 1.0),
    ({"env": {"name": "robba"}, "policy": {"name": "rbf", "n": 30, "centres": "random",
                                           "normalize": True, "bias": False,
                                           "low": [-0.5, -2.0, -1.0, -1.0], "high": 0.5}}, 0.5),
]


def engine_action(run, theta, obs):
    u = np.asarray(run.policy.apply(jnp.asarray(theta, jnp.float32),
                                    jnp.asarray(obs, jnp.float32)))
    ext = run.env.external
    return u if ext is None else ext._actions(u[None])[0]


@pytest.mark.parametrize("config,scale", CASES,
                         ids=[c["env"]["name"] + "-" + c.get("policy", {}).get("name", "default")
                              for c, _ in CASES])
def test_the_numpy_controller_acts_as_the_engine_policy(config, scale):
    run = load_runs(config)[0]
    rng = np.random.default_rng(0)
    theta = rng.normal(size=run.policy.n_params)
    obs = scale * rng.normal(size=(64, run.env.obs_size))
    entry = json.loads(json.dumps(describe(run, 0, theta)))       # as the file carries it
    ctrl = Controller(entry)
    batch = ctrl.act(obs)
    for i in range(len(obs)):
        want = engine_action(run, theta, obs[i])
        got = ctrl.act(obs[i])
        np.testing.assert_allclose(got, want, rtol=2e-5, atol=2e-6)
        np.testing.assert_allclose(batch[i], want, rtol=2e-5, atol=2e-6)


def test_a_policy_without_a_numpy_form_is_refused_with_one_line():
    run = load_runs({"env": {"name": "synthetic"}})[0]
    entry = describe(run, 0, np.zeros(2))
    entry["policy"] = {"name": "mine", "family": None}
    with pytest.raises(ValueError, match="no NumPy form"):
        Controller(entry)
    with pytest.raises(ValueError, match="obs must have shape"):
        Controller(describe(run, 0, np.zeros(2))).act(np.zeros(3))


def test_export_of_a_run_loads_without_jax_and_matches_the_run(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", "configs/fig3_1.toml", "--set", "train.iterations=2",
                 "--set", "train.seeds=2", "--out", str(out), "--quiet"]) == 0
    assert main(["export", str(out)]) == 0
    assert "exported 4 controller(s)" in capsys.readouterr().out
    export = out / "export"
    npz = np.load(export / "controllers.npz")
    runs = load_runs(out / "config.toml")
    probe = np.random.default_rng(1).normal(size=(5, 2)).tolist()
    # the loader in a process where importing jax (or mcem_jax) fails
    code = ("import sys, json; sys.modules['jax'] = None; sys.modules['mcem_jax'] = None\n"
            f"sys.path.insert(0, {str(export)!r})\n"
            "from mcem_controller import load, available\n"
            f"obs = {probe!r}\n"
            "print(json.dumps({f'{v}/{s}': load(sys.argv[1], v, s).act(obs).tolist() "
            "for v, s in available(sys.argv[1])}))")
    got = json.loads(subprocess.run([sys.executable, "-c", code, str(export)], check=True,
                                    capture_output=True, text=True).stdout)
    assert len(got) == 4
    import csv
    rows = list(csv.DictReader(open(out / "metrics.csv")))
    for run in runs:
        for seed in (0, 1):
            last = [r for r in rows if r["variant"] == run.name and r["seed"] == str(seed)][-1]
            theta = np.array([float(last["theta_0"]), float(last["theta_1"])])
            np.testing.assert_array_equal(npz[f"{run.name}/seed_{seed}"], theta)
            want = [engine_action(run, theta, o) for o in probe]
            np.testing.assert_allclose(got[f"{run.name}/{seed}"], want, rtol=2e-5, atol=2e-6)
    # an existing export is not overwritten unasked
    assert main(["export", str(out)]) == 2
    assert "not empty" in capsys.readouterr().err


def test_export_of_a_folder_that_is_no_run_is_one_line(tmp_path, capsys):
    assert main(["export", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no config.toml" in err


def test_the_loader_imports_nothing_but_numpy_and_the_standard_library():
    spec = importlib.util.spec_from_file_location("loader", LOADER)
    text = open(LOADER).read()
    imports = {line.split()[1].split(".")[0] for line in text.splitlines()
               if line.startswith(("import ", "from "))}
    assert imports <= {"__future__", "json", "pathlib", "numpy"}, imports
    assert spec is not None
