"""`make gpu-check` (benchmarks/gpu_check.py) runs its whole plan on the CPU with --dry-run."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "gpu_check.py"


@pytest.mark.slow
def test_dry_run_runs_every_step_and_prints_one_table(tmp_path):
    out = tmp_path / "rows.json"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, str(SCRIPT), "--dry-run", "--json", str(out), "--work", str(tmp_path / "w")],
                          capture_output=True, text=True, env=env, timeout=600, check=False)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    rows = json.loads(out.read_text())
    checks = [r["check"] for r in rows]
    # One row (or more) for each step of the plan, none failed.
    for expected in ("CUDA tests", "AMP training", "paper: pose batch 1", "paper: refined path", "cpu: pose batch 1",
                     "epoch of 20,000 pairs", "export parity: TorchScript", "export parity: ONNX"):
        assert any(expected in c for c in checks), (expected, checks)
    assert all(r["status"] != "FAIL" for r in rows), rows
    # The targets are in the table, and a dry run does not judge them.
    targets = {r["target"] for r in rows}
    assert {">= 2000 Hz", ">= 200 Hz", "< 10 min"} <= targets
    assert all(r["status"] == "n/a" for r in rows if r["target"] in (">= 2000 Hz", ">= 200 Hz", "< 10 min"))
    table = proc.stdout
    assert "gpu-check --dry-run" in table and table.count("\n") >= len(rows) + 2
    for r in rows:
        assert r["check"] in table


def test_without_cuda_and_without_dry_run_it_says_so(tmp_path):
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has a CUDA device")
    proc = subprocess.run([sys.executable, str(SCRIPT)], capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 2 and "--dry-run" in proc.stderr
