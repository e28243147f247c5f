"""The command line under generated input (hypothesis): configs, ``--set``/``--grid`` values
and paths, valid and invalid (non-UTF-8 bytes, huge and negative numbers, NaN, wrong types,
wrong lengths). Every case either runs (exit 0) or prints exactly one ``mcem-jax: error:``
line and exits 2 -- never a traceback -- and an existing output folder is never changed
unless ``--overwrite`` was given.

The default profile (``ci``, derandomized) keeps to about a minute; run the long one by hand
with ``HYPOTHESIS_PROFILE=long python -m pytest tests/test_fuzz_cli.py``.

Sizes (``int`` options) are drawn small or out of range, never valid and huge: a valid huge
size is a long run, which the resource checks announce (tests/test_resources.py).
"""

import contextlib
import io
import os
import tempfile
import traceback
from pathlib import Path

import pytest
import tomli_w
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from mcem_jax.cli import main
from mcem_jax.core.base import registered_methods
from mcem_jax.experiments.config import LANDSCAPE, SCHEMA

settings.register_profile("ci", max_examples=60, deadline=None, derandomize=True,
                          database=None, print_blob=True,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("long", max_examples=600, deadline=None, print_blob=True,
                          suppress_health_check=[HealthCheck.too_slow])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

METHODS = ("mcem", "power", "cem", "reinforce", "enac", "fd")
BASE = {"env": {"name": "synthetic"},
        "algo": {"name": "mcem", "rollouts": 4, "T_max": 8},
        "train": {"iterations": 1, "seeds": 1, "eval_rollouts": 1, "eval_steps": 8}}
BAD_INTS = [-1, -7, -(2 ** 31) - 1, 2 ** 31, 2 ** 63, -(2 ** 63) - 1, 10 ** 30]
NON_UTF8 = "f\udcff\udcfe"          # os.fsdecode of the bytes b"f\xff\xfe"


def _keys():
    """dotted key -> (kind, choices, default) of every option the built-in methods and
    ``[train]`` declare, and a few of ``[env]``/``[policy]`` and unknown ones."""
    out = {}
    methods = registered_methods()
    for name in METHODS:
        for key, opt in methods[name].options.items():
            out.setdefault(f"algo.{key}", (opt.kind, opt.choices, opt.default))
    for key, (kind, default) in SCHEMA["train"].items():
        out[f"train.{key}"] = (kind, None, default)
    out["train.iterations"] = ("int", None, 2)
    out["train.seeds"] = ("int", None, 2)
    out["env.noise"] = ("float", None, 0.01)
    out["env.name"] = ("str", ("synthetic", "helicopter", "nope", "brax:nope", "os:getcwd"),
                       "synthetic")
    out["policy.name"] = ("str", ("default", "linear", "sigmoid_linear", "x:y"), "default")
    out["policy.theta0"] = ("floats", None, [0.0, 0.0])
    out["algo.name"] = ("str", METHODS + ("nope", "evosax:CMA_ES", "math:pi"), "mcem")
    out["train.on_nonfinite"] = ("str", ("error", "drop", "x"), "error")
    out["algo.bogus"] = ("int", None, 1)
    return out


KEYS = _keys()
numbers = st.one_of(st.floats(-3, 3), st.floats(0, 1), st.floats(allow_nan=True,
                                                                  allow_infinity=True))
anything = st.recursive(
    st.one_of(st.integers(-5, 5), st.sampled_from(BAD_INTS), numbers, st.booleans(),
              st.text(max_size=6)),
    lambda inner: st.lists(inner, max_size=3), max_leaves=4)


def value_for(kind, choices, default=None):
    """Mostly a plausible value (the default, or near it), else one of the right kind (in or
    out of range), else anything."""
    near = {
        "int": st.sampled_from(sorted({1, 2, 3, *([default] if isinstance(default, int)
                                                  and 0 <= default <= 100 else [])})),
        "float": (st.floats(0.5, 1.5).map(lambda f: f * default)
                  if isinstance(default, float) and default else st.floats(0.05, 0.95)),
        "floats": st.just(default) if default is not None else st.floats(0.05, 0.95),
        "bool": st.booleans(),
        "str": st.sampled_from(choices) if choices else st.just(default or ""),
        "ints": st.just(default or [3, 3]),
        "points": st.just(default or []),
    }[kind]
    right = {
        "int": st.one_of(st.integers(0, 6), st.sampled_from(BAD_INTS)),
        "float": numbers,
        "floats": st.one_of(numbers, st.lists(numbers, max_size=4)),
        "bool": st.booleans(),
        "str": st.sampled_from(choices) if choices else st.text(max_size=8),
        "ints": st.lists(st.one_of(st.integers(0, 6), st.sampled_from(BAD_INTS)), max_size=3),
        "points": st.lists(st.lists(numbers, max_size=3), max_size=2),
    }[kind]
    return st.one_of(near, near, near, near, right, anything)


@st.composite
def assignment(draw):
    key = draw(st.sampled_from(sorted(KEYS)))
    return key, draw(value_for(*KEYS[key]))


def toml_literal(value) -> str:
    """A value as the right-hand side of ``--set`` (TOML; a bare word is read as a string)."""
    text = tomli_w.dumps({"v": value})
    return text.split("=", 1)[1].strip()


@st.composite
def config_file(draw):
    """``(bytes of a config file, whether it has a [landscape] table)``."""
    form = draw(st.sampled_from(["toml"] * 18 + ["bytes", "text"]))
    if form == "bytes":
        return draw(st.binary(max_size=40)), False
    if form == "text":
        return draw(st.text(max_size=40)).encode("utf-8", "surrogatepass"), False
    table = {k: dict(v) for k, v in BASE.items()}
    for key, value in draw(st.lists(assignment(), max_size=2)):
        section, _, field = key.partition(".")
        if draw(st.integers(0, 9)) == 0:
            table[field] = value                               # at the top level
        else:
            table.setdefault(section, {})[field] = value
    if draw(st.booleans()):
        table["variants"] = {"b": {"algo": {"name": draw(st.sampled_from(METHODS))}}}
    landscape = draw(st.booleans())
    if landscape:
        table["landscape"] = {"x": [-2.0, 1.0], "y": [-1.0, 2.0], "grid": [3, 3], "rollouts": 1}
        for field in draw(st.lists(st.sampled_from(sorted(LANDSCAPE)), max_size=2)):
            kind, default = LANDSCAPE[field]
            table["landscape"][field] = draw(value_for(kind, None, default))
    return tomli_w.dumps(table).encode(), landscape


@st.composite
def invocation(draw):
    command = draw(st.sampled_from(["run"] * 4 + ["sweep"] * 2 + ["flights", "landscape"]))
    extra = []
    if command in ("run", "sweep", "landscape", "flights"):
        for key, value in draw(st.lists(assignment(), max_size=1)):
            text = draw(st.sampled_from([toml_literal(value)] * 5 + [draw(st.text(max_size=6))]))
            extra += ["--set", f"{key}={text}" if draw(st.integers(0, 9)) else text]
    if command != "flights" and draw(st.integers(0, 5)) == 0:
        extra += ["--seeds", draw(st.sampled_from(["2", "0", "-3", "x", "99999999999999999999"]))]
    if command == "sweep":
        for _ in range(draw(st.integers(0, 2))):
            key = draw(st.sampled_from(["algo.gamma", "algo.sigma", "env.noise"]
                                       + sorted(KEYS)))
            values = draw(st.lists(st.one_of(st.floats(0.05, 0.95).map(repr),
                                             st.integers(-2, 5).map(str),
                                             st.text(max_size=4)), max_size=3))
            extra += ["--grid", f"{key}={','.join(values)}"]
    if command == "flights":
        extra += ["--flights", draw(st.sampled_from(["1", "2", "0", "-1", "x"])),
                  "--steps", draw(st.sampled_from(["5", "20", "0", "-10", "1e3"]))]
        if draw(st.booleans()):
            extra += ["--run", draw(st.sampled_from(["RUN", "GARBAGE", "MISSING"]))]
    if command == "landscape" and draw(st.booleans()):
        extra.append("--no-paths")
    return dict(command=command, extra=extra, config=draw(config_file()),
                config_path=draw(st.sampled_from(["ok"] * 12 + ["missing", "dir", "non_utf8"])),
                out=draw(st.sampled_from(["fresh"] * 4 + ["default", "existing", "existing",
                                                          "file", "under_file", "non_utf8"])),
                overwrite=draw(st.integers(0, 5)) == 0)


def snapshot(folder: Path) -> dict:
    return {p.relative_to(folder): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file()}


def _prepare(tmp: Path, case: dict) -> tuple[list[str], Path | None]:
    text, _ = case["config"]
    cfg = {"ok": tmp / "c.toml", "missing": tmp / "missing.toml", "dir": tmp / "adir",
           "non_utf8": tmp / f"{NON_UTF8}.toml"}[case["config_path"]]
    (tmp / "adir").mkdir()
    if case["config_path"] in ("ok", "non_utf8"):
        cfg.write_bytes(text)
    existing = tmp / "existing"
    existing.mkdir()
    (existing / "metrics.csv").write_text("variant,seed\nmine,0\n")
    (tmp / "afile").write_text("not a folder")
    run_dir = tmp / "RUN"
    run_dir.mkdir()
    (run_dir / "metrics.csv").write_text("variant,seed,iteration,theta_0,theta_1\n"
                                         "main,0,3,-1.5,0.5\nb,0,3,1,2\n")
    (tmp / "GARBAGE").mkdir()
    (tmp / "GARBAGE" / "metrics.csv").write_bytes(b"\xff\x00 not, a csv\n")
    out = {"fresh": tmp / "out", "default": None, "existing": existing,
           "file": tmp / "afile", "under_file": tmp / "afile" / "out",
           "non_utf8": tmp / NON_UTF8}[case["out"]]
    extra = [str(tmp / x) if x in ("RUN", "GARBAGE", "MISSING") else x for x in case["extra"]]
    argv = [case["command"], str(cfg), *extra, "--quiet"] if case["command"] != "flights" else \
        [case["command"], str(cfg), *extra]
    if out is not None:
        argv += ["--out", str(out)]
    if case["overwrite"]:
        argv.append("--overwrite")
    return argv, (existing if not case["overwrite"] else None)


def _call(argv) -> tuple[int, str, str]:
    # streams that refuse what a terminal cannot show, as a UTF-8 terminal's do
    out, err = (io.TextIOWrapper(io.BytesIO(), encoding="utf-8", errors="strict")
                for _ in range(2))
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(argv)
        except SystemExit as e:                     # argparse
            code = e.code
        except BaseException:                       # noqa: BLE001 - the failure under test
            raise AssertionError(f"{argv}: traceback\n{traceback.format_exc()}") from None
    text = lambda s: (s.flush(), s.buffer.getvalue().decode("utf-8"))[1]
    return code, text(out), text(err)


@pytest.mark.slow
@given(invocation())
def test_every_input_runs_or_is_one_error_line(case):
    cwd = os.getcwd()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        argv, guarded = _prepare(tmp, case)
        before = snapshot(guarded) if guarded is not None else None
        os.chdir(tmp)                                # default output folders land in tmp
        try:
            code, out, err = _call(argv)
        finally:
            os.chdir(cwd)
        event(f"{case['command']}: exit {code}")
        event(err.strip()[:70]) if code == 2 else None
        assert code in (0, 2), (argv, code, err)
        assert "Traceback" not in err, (argv, err)
        if code == 2:
            lines = err.strip().splitlines()
            assert len(lines) == 1 and lines[0].startswith("mcem-jax: error: "), (argv, err)
        else:
            assert "wrote " in out, (argv, out, err)
        if guarded is not None:
            assert snapshot(guarded) == before, (argv, "changed an existing folder")


# --- results files and environments that break the contract ---------------------------------

def _session_template(folder: Path) -> dict:
    """A session asked once, for generated results to be told to (a copy per example)."""
    cfg = folder / "s.toml"
    cfg.write_text('[env]\nname = "synthetic"\n[algo]\nname = "mcem"\nrollouts = 4\nT_max = 5\n'
                   '[train]\nseeds = 1\n')
    assert main(["ask", str(folder / "s"), "--config", str(cfg)]) == 0
    import json
    return json.loads((folder / "s" / "plan.json").read_text())


_reward = st.one_of(st.floats(0, 2), st.floats(allow_nan=True, allow_infinity=True),
                    st.sampled_from([3e38, 1e39, -1.0, 1e300]), st.booleans(),
                    st.text(max_size=3), st.none(), st.integers(-3, 3))
_results = st.fixed_dictionaries(
    {"iteration": st.one_of(st.just(0), st.integers(-2, 3), st.floats(allow_nan=True),
                            st.text(max_size=3), st.lists(st.integers(), max_size=2),
                            st.booleans(), st.none(), st.just({}))},
    optional={"rewards": st.one_of(
        st.lists(st.lists(_reward, min_size=1, max_size=6), min_size=3, max_size=5),
        st.lists(st.lists(st.floats(0, 1), min_size=1, max_size=5), min_size=4, max_size=4),
        _reward),
        "failed": st.one_of(st.lists(st.booleans(), min_size=4, max_size=4),
                            st.lists(st.integers(0, 1), min_size=4, max_size=4), st.booleans()),
        "returns": st.lists(_reward, max_size=3)})


@pytest.fixture(scope="module")
def asked_session(tmp_path_factory):
    folder = tmp_path_factory.mktemp("fuzz-session")
    return folder, _session_template(folder)


@settings(max_examples=40)
@given(results=st.one_of(_results, st.lists(st.integers(), max_size=2), st.integers()))
def test_generated_results_files_are_told_or_one_line_with_the_session_unchanged(
        asked_session, results):
    import json
    import shutil

    folder, plan = asked_session
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        shutil.copytree(folder / "s", tmp / "s")
        before = (tmp / "s" / "state.npz").read_bytes()
        (tmp / "r.json").write_text(json.dumps(results))
        code, out, err = _call(["tell", str(tmp / "s"), str(tmp / "r.json")])
        event(f"tell: exit {code}")
        assert code in (0, 2), (results, code, err)
        if code == 2:
            lines = err.strip().splitlines()
            assert len(lines) == 1 and lines[0].startswith("mcem-jax: error: "), (results, err)
            assert (tmp / "s" / "state.npz").read_bytes() == before
        else:
            assert "iteration 0 told" in out


BREAKS = ("reset obs size", "step obs size", "reward shape", "done float", "done shape",
          "state dtype", "if in reset", "if in step", "step arity", "reset arity")


def _broken_env(breaks: frozenset, name: str):
    import jax.numpy as jnp
    from helpers import QuadParams

    from mcem_jax.envs.base import Env

    def reset(key, params):
        if "if in reset" in breaks and params.peak > 0:        # a Python branch on a tracer
            pass
        obs = jnp.ones((2,) if "reset obs size" in breaks else (1,))
        return (jnp.zeros((), jnp.int32), obs) + ((obs,) if "reset arity" in breaks else ())

    def step(t, action, key, params):
        a = jnp.reshape(action, ())
        if "if in step" in breaks and a > 0:
            a = a + 1
        r = 1.0 / (1.0 + (a - params.peak) ** 2)
        reward = (jnp.stack([r, r]) if "reward shape" in breaks else r[None])
        done = jnp.zeros((1,) if "done shape" in breaks else (), bool)
        done = done.astype(jnp.float32) if "done float" in breaks else done
        new_t = t + (0.5 if "state dtype" in breaks else 1)
        obs = jnp.ones((3,) if "step obs size" in breaks else (1,))
        out = (new_t, obs, reward, done)
        return out[:3] if "step arity" in breaks else out

    return Env(name=name, reset=reset, step=step, params_type=QuadParams, obs_size=1,
               action_size=1)


@settings(max_examples=25)
@given(breaks=st.sets(st.sampled_from(BREAKS), max_size=3).map(frozenset))
def test_generated_environments_that_break_the_contract_are_one_line(breaks):
    from mcem_jax.envs import register_env

    name = "broken-" + "-".join(sorted(b.replace(" ", "_") for b in breaks))
    register_env(_broken_env(breaks, name))
    with tempfile.TemporaryDirectory() as tmp:
        cfg = Path(tmp) / "b.toml"
        cfg.write_text(f'[env]\nname = "{name}"\n[policy]\nname = "linear"\n[algo]\n'
                       'name = "power"\nrollouts = 3\nH = 4\n[train]\niterations = 1\n'
                       'seeds = 1\neval_rollouts = 1\neval_steps = 4\n')
        code, out, err = _call(["run", str(cfg), "--out", str(Path(tmp) / "o"), "--quiet"])
    event(f"{sorted(breaks)}: exit {code}")
    if breaks:
        lines = err.strip().splitlines()
        assert code == 2 and len(lines) == 1 and lines[0].startswith("mcem-jax: error: "), \
            (breaks, code, err)
        assert f"environment '{name}'" in lines[0], lines
        if breaks & {"if in reset", "if in step"} and len(breaks) == 1:
            assert "not jittable" in lines[0]
    else:
        assert code == 0, err
