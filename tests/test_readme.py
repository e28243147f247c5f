"""The README's example of importing the compiled update runs as written."""

import re
from pathlib import Path

import numpy as np


def test_readme_example_runs(capsys):
    text = Path(__file__).resolve().parents[1].joinpath("README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, re.S)
    assert blocks, "README has no python example"
    scope = {}
    exec(compile(blocks[0], "README.md", "exec"), scope)
    assert scope["states"].theta.shape == (2, 2)
    assert np.all(np.isfinite(np.asarray(scope["state"].theta)))
    assert not np.allclose(np.asarray(scope["state"].theta), 0.0)   # it learned something


def test_readme_own_problem_section_runs_as_written(tmp_path, monkeypatch, capsys):
    """The module, config and Python of "Your own problem", written into a folder outside the
    repository: the commands and the Python both run."""
    import sys

    from mcem_jax.cli import main

    text = Path(__file__).resolve().parents[1].joinpath("README.md").read_text()
    section = text.split("## Your own problem", 1)[1].split("\n## ", 1)[0]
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


def test_the_readme_comparison_summary_is_the_generated_one(monkeypatch):
    """The README's comparison tables are compare_methods.py's block of
    docs/comparison_results.json, not numbers typed by hand."""
    import json
    import sys

    root = Path(__file__).resolve().parents[1]
    monkeypatch.syspath_prepend(str(root / "scripts"))
    sys.modules.pop("compare_methods", None)
    import compare_methods

    report = json.loads((root / "docs" / "comparison_results.json").read_text())
    text = (root / "README.md").read_text()
    start, end = compare_methods.README_START, compare_methods.README_END
    block = start + text.split(start, 1)[1].split(end, 1)[0] + end
    assert block == compare_methods.readme_block(report)
