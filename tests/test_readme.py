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
