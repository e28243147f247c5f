"""TensorBoard event files (train.log) and progress lines off a terminal."""

import csv
import struct
from pathlib import Path

import numpy as np

from mcem_jax.cli import main
from mcem_jax.training.resources import ProgressLines


def read_events(folder: Path) -> dict[str, dict[int, float]]:
    """Every scalar of the event files in ``folder`` (TFRecord framing, tensorboardX's protos):
    ``{tag: {step: value}}``."""
    from tensorboardX.proto import event_pb2

    out: dict[str, dict[int, float]] = {}
    for path in sorted(folder.glob("events.out.tfevents.*")):
        data = path.read_bytes()
        i = 0
        while i < len(data):
            (n,) = struct.unpack("<Q", data[i:i + 8])
            event = event_pb2.Event.FromString(data[i + 12:i + 12 + n])
            i += 12 + n + 4
            for v in event.summary.value:
                out.setdefault(v.tag, {})[event.step] = v.simple_value
    return out


def test_a_run_s_event_files_hold_the_scalars_of_its_metrics_csv(tmp_path):
    out = tmp_path / "run"
    assert main(["run", "configs/fig3_2.toml", "--set", "train.iterations=3", "--seeds", "2",
                 "--out", str(out), "--quiet", "--log", "tensorboard"]) == 0
    rows = list(csv.DictReader(open(out / "metrics.csv")))
    variants = sorted({r["variant"] for r in rows})
    assert len(variants) >= 2
    for variant in variants:
        for seed in ("0", "1"):
            ev = read_events(out / "tb" / variant / f"seed_{seed}")
            mine = [r for r in rows if r["variant"] == variant and r["seed"] == seed]
            assert len(mine) == 4
            for r in mine:
                k = int(r["iteration"])
                for col in ("eval_return", "rollouts", "env_steps", "theta_0", "theta_1"):
                    tag = col.replace("theta_", "theta/")
                    np.testing.assert_allclose(ev[tag][k], float(r[col]), rtol=1e-5, atol=1e-6,
                                               err_msg=f"{variant} seed {seed} {col} row {k}")
                if k < 3:
                    np.testing.assert_allclose(ev["explore_return"][k], float(r["explore_return"]),
                                               rtol=1e-5, atol=1e-6)
            assert set(ev["sigma"]) == {0, 1, 2}


def test_a_sweep_writes_each_point_s_curves_and_axes_as_hyperparameters(tmp_path):
    out = tmp_path / "sweep"
    assert main(["sweep", "configs/synthetic.toml", "--grid", "algo.gamma=0.8,0.9",
                 "--set", "train.iterations=2", "--seeds", "2", "--out", str(out), "--quiet",
                 "--set", 'train.log="tensorboard"']) == 0
    rows = list(csv.DictReader(open(out / "metrics.csv")))
    for gamma in ("0.8", "0.9"):
        ev = read_events(out / "tb" / f"gamma={gamma}" / "main" / "seed_1")
        mine = [r for r in rows if r["algo.gamma"] == gamma and r["seed"] == "1"]
        assert len(mine) == 3
        np.testing.assert_allclose([ev["eval_return"][int(r["iteration"])] for r in mine],
                                   [float(r["eval_return"]) for r in mine], rtol=1e-5)
        folder = out / "tb" / f"gamma={gamma}" / "main" / "hparams"
        y = [float(r["eval_return"]) for r in rows
             if r["algo.gamma"] == gamma and r["iteration"] == "2"]
        np.testing.assert_allclose(read_events(folder)["final_return_mean"][0], np.mean(y),
                                   rtol=1e-4)
        text = b"".join(p.read_bytes() for p in folder.glob("events.out.tfevents.*"))
        assert b"algo.gamma" in text              # the axis, in the hparams plugin's data


def test_progress_lines_give_the_time_left_at_most_every_so_many_seconds():
    now = [0.0]
    lines = []
    p = ProgressLines("[x]", 10, every=30.0, write=lines.append, clock=lambda: now[0])
    for it in range(1, 11):
        now[0] += 10.0
        p.update(it, 1.5)
    # written at 30 s, 60 s and 90 s, and once for the end
    assert len(lines) == 4, lines
    assert lines[0] == "[x] iteration 3/10 (30%), eval_return 1.5; 30 s so far, about 70 s left"
    assert lines[-1].endswith("done")
    quiet = []
    short = ProgressLines("[y]", 2, every=30.0, write=quiet.append, clock=lambda: 0.0)
    short.update(1, 0.0)
    short.update(2, 0.0)
    assert quiet == []                     # a run shorter than the interval writes nothing


class _FakeMLflow:
    """What the tracker calls of mlflow, recorded."""

    def __init__(self):
        self.metrics, self.params, self.runs = {}, {}, []

    def start_run(self, run_name=None):
        self.runs.append(run_name)
        return run_name

    def log_metric(self, key, value, step=None):
        self.metrics.setdefault(key, {})[step] = value

    def log_params(self, params):
        self.params.update(params)

    def end_run(self):
        self.runs.append("ended")


def test_mlflow_gets_the_scalars_of_metrics_csv_when_installed(tmp_path, monkeypatch):
    import sys

    fake = _FakeMLflow()
    monkeypatch.setitem(sys.modules, "mlflow", fake)
    out = tmp_path / "run"
    assert main(["run", "configs/synthetic.toml", "--set", "train.iterations=2", "--seeds", "1",
                 "--out", str(out), "--quiet", "--log", "mlflow"]) == 0
    rows = list(csv.DictReader(open(out / "metrics.csv")))
    assert fake.runs == ["run", "ended"]
    for r in rows:
        k = int(r["iteration"])
        for col in ("eval_return", "rollouts", "env_steps", "theta_1"):
            np.testing.assert_allclose(fake.metrics[f"main.seed_0.{col}"][k], float(r[col]),
                                       rtol=1e-5, atol=1e-6)


def test_a_tracker_that_is_not_installed_is_one_line(tmp_path, monkeypatch, capsys):
    import sys

    monkeypatch.setitem(sys.modules, "wandb", None)          # import wandb fails
    assert main(["run", "configs/synthetic.toml", "--set", "train.iterations=1", "--seeds", "1",
                 "--out", str(tmp_path / "r"), "--quiet", "--log", "wandb"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "pip install wandb" in err
    assert not (tmp_path / "r").exists()                      # nothing was trained


class _FakeWandbRun:
    def __init__(self):
        self.logged, self.defined, self.finished = [], [], False
        self.config, self.summary = {}, {}
        self.config = type("C", (dict,), {"update": lambda s, d, allow_val_change=False:
                                          dict.update(s, d)})()

    def define_metric(self, name, step_metric=None):
        self.defined.append((name, step_metric))

    def log(self, values):
        self.logged.append(values)

    def finish(self):
        self.finished = True


def test_weights_and_biases_gets_each_series_against_its_own_iteration(tmp_path, monkeypatch):
    import sys
    import types

    run = _FakeWandbRun()
    fake = types.SimpleNamespace(init=lambda **kw: run)
    monkeypatch.setitem(sys.modules, "wandb", fake)
    out = tmp_path / "run"
    assert main(["run", "configs/fig3_1.toml", "--set", "train.iterations=2", "--seeds", "1",
                 "--out", str(out), "--quiet", "--log", "wandb"]) == 0
    assert run.finished
    rows = list(csv.DictReader(open(out / "metrics.csv")))
    for variant in {r["variant"] for r in rows}:
        prefix = f"{variant}/seed_0"
        assert (f"{prefix}/*", f"{prefix}/iteration") in run.defined
        got = {v[f"{prefix}/iteration"]: v[f"{prefix}/eval_return"] for v in run.logged
               if f"{prefix}/eval_return" in v}
        want = {int(r["iteration"]): float(r["eval_return"]) for r in rows
                if r["variant"] == variant}
        assert set(got) == set(want)
        np.testing.assert_allclose([got[k] for k in sorted(got)],
                                   [want[k] for k in sorted(want)], rtol=1e-5, atol=1e-6)
