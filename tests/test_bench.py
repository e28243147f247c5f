"""scripts/bench.py's probes that reach into the engine (they patch what the training loop calls,
so a change there can leave them measuring nothing)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.slow
def test_the_cold_path_probe_times_the_training_loops_program(tmp_path):
    out = tmp_path / "bench"
    done = subprocess.run([sys.executable, str(ROOT / "scripts" / "bench.py"), "--quick",
                           "--only", "coldpath", "--out", str(out)],
                          capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    (row,) = json.loads(out.with_suffix(".json").read_text())["coldpath"]
    assert row["case"].startswith("configs/synthetic.toml")
    for k in ("trace_s", "lower_s", "fusion_compile_s", "classic_compile_s",
              "fusion_iteration_s", "classic_iteration_s"):
        assert row[k] > 0, k
    # the whole program, not the method's state (a small program compiles in well under 0.1 s)
    assert row["fusion_compile_s"] > 0.3
    assert row["identical"] is True
    assert "configs/synthetic.toml (the default run)" in out.with_suffix(".md").read_text()
