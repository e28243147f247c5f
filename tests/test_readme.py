"""The README's and the docs' examples run as written, and their generated blocks are the
scripts' output, not numbers typed by hand."""

import re
from pathlib import Path

import numpy as np
import pytest


ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("page", ["README.md", "docs/api.md"])
def test_readme_example_runs(capsys, page):
    text = ROOT.joinpath(page).read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, re.S)
    assert blocks, f"{page} has no python example"
    scope = {}
    exec(compile(blocks[0], "README.md", "exec"), scope)
    assert scope["states"].theta.shape == (2, 2)
    assert np.all(np.isfinite(np.asarray(scope["state"].theta)))
    assert not np.allclose(np.asarray(scope["state"].theta), 0.0)   # it learned something


@pytest.mark.slow
def test_own_problem_example_runs_as_written(tmp_path, monkeypatch, capsys):
    """The module, config and Python of docs/own_problem.md's worked example, written into a
    folder outside the repository: the commands and the Python both run."""
    import sys

    from mcem_jax.cli import main

    text = ROOT.joinpath("docs", "own_problem.md").read_text()
    section = text.split("## A worked example", 1)[1].split("\n## ", 1)[0]
    module, usage = re.findall(r"```python\n(.*?)```", section, re.S)
    config = re.findall(r"```toml\n(.*?)```", section, re.S)[0]
    commands = re.findall(r"```bash\n(.*?)```", section, re.S)[0]
    folder = tmp_path / "my_project"
    folder.mkdir()
    (folder / "point.py").write_text(module)
    (folder / "point.toml").write_text(config.replace("iterations = 20", "iterations = 4"))
    monkeypatch.chdir(tmp_path)
    for line in commands.strip().splitlines():
        argv = line.split("#")[0].split()[1:]
        assert main(argv + ["--quiet", "--out", str(tmp_path / argv[0])]) == 0, line
    assert "3 points" in capsys.readouterr().out
    monkeypatch.syspath_prepend(str(folder))
    scope = {}
    exec(compile(usage.replace("iterations=20", "iterations=4"), "README.md", "exec"), scope)
    assert scope["result"]["eval_return"].shape == (3, 5)
    assert scope["sweep"].trained == 3 and (tmp_path / "sw" / "points.csv").exists()
    sys.modules.pop("point", None)


def _script(monkeypatch, name):
    import importlib
    import sys

    monkeypatch.syspath_prepend(str(ROOT / "scripts"))
    sys.modules.pop(name, None)
    return importlib.import_module(name)


def test_the_comparison_page_summary_is_the_generated_one(monkeypatch):
    """docs/comparison.md's tables are compare_methods.py's block of
    docs/comparison_results.json and docs/optimum.json."""
    import json

    compare_methods = _script(monkeypatch, "compare_methods")
    report = json.loads((ROOT / "docs" / "comparison_results.json").read_text())
    text = (ROOT / "docs" / "comparison.md").read_text()
    start, end = compare_methods.PAGE_START, compare_methods.PAGE_END
    block = start + text.split(start, 1)[1].split(end, 1)[0] + end
    assert block == compare_methods.page_block(report, compare_methods.optimum(ROOT / "docs"))


def test_the_readme_results_summary_is_the_generated_one(monkeypatch):
    summary = _script(monkeypatch, "summary")
    text = (ROOT / "README.md").read_text()
    block = summary.START + text.split(summary.START, 1)[1].split(summary.END, 1)[0] + summary.END
    assert block == summary.block()
    assert "J* = " in block and "x the C reference" in block


def test_readme_is_a_front_door():
    """About 200 lines, and no reference to files outside the repository."""
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 220
    files = [ROOT / "README.md", ROOT / "mkdocs.yml", ROOT / ".ci" / "run"]
    for folder, pattern in [("docs", "*.md"), ("mcem_jax", "**/*.py"), ("envs", "*.py"),
                            ("scripts", "**/*.py"), ("scripts", "**/*.md"), ("scripts", "**/*.c"),
                            ("tests", "*.py"), ("configs", "*.toml")]:
        files += sorted((ROOT / folder).glob(pattern))
    assert len(files) > 60
    for path in files:
        if path == Path(__file__).resolve():
            continue
        text = path.read_text()
        # the project's own reference document is not part of the repository; cite the thesis
        assert "../shared" not in text and "shared/golden" not in text, path
        assert "SPEC" not in text, path


@pytest.mark.slow
def test_the_readme_flights_number_is_what_the_command_prints(tmp_path, capsys):
    """The tour's helicopter baseline: the number quoted is what `flights` prints (16 s)."""
    from mcem_jax.cli import main

    text = (ROOT / "README.md").read_text()
    line = next(l for l in text.splitlines() if l.startswith("mcem-jax flights"))
    argv = line.split("#")[0].split()[1:]
    quoted = float(re.search(r"(-\d+) per flight", line).group(1))
    assert main(argv + ["--out", str(tmp_path / "fl")]) == 0
    scores = [float(m) for m in re.findall(r"score\s+(-?\d+\.\d+)", capsys.readouterr().out)]
    assert scores and all(round(s) == quoted for s in scores), (scores, quoted)


def _pairs(text):
    """Every ``mean +- sd`` in ``text``, as (mean, sd, decimals of each)."""
    out = []
    for a, b in re.findall(r"(-?\d+(?:\.\d+)?) \+- (\d+(?:\.\d+)?)", text):
        dec = lambda x: len(x.split(".")[1]) if "." in x else 0
        out.append((float(a), float(b), dec(a), dec(b), f"{a} +- {b}"))
    return out


def test_quoted_results_match_the_generated_tables():
    """A ``mean +- sd`` quoted in a hand-written page is, to its rounding, one that a script
    wrote into a generated results file: a rerun that moves a number fails here until the
    prose follows."""
    generated = "".join(p.read_text() for p in sorted((ROOT / "docs").glob("*_results.md")))
    known = _pairs(generated)
    assert len(known) > 100
    pages = [ROOT / "README.md"] + [ROOT / "docs" / f"{n}.md" for n in
                                    ("REPRODUCTION", "helicopter", "robba", "comparison", "index",
                                     "design", "guide", "api", "own_problem")]
    for page in pages:
        text = re.sub(r"<!-- (\w+):start -->.*?<!-- \1:end -->", "", page.read_text(), flags=re.S)
        for a, b, da, db, quoted in _pairs(text):
            assert any(round(x, da) == a and round(y, db) == b for x, y, *_ in known), \
                f"{page.name}: {quoted} is in no generated results file"
