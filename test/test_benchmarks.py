"""The benchmark scripts run and report what the README quotes from them (tiny sizes, no timing asserted)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _run(script: str, *args: str) -> str:
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / script), *args], capture_output=True,
                          text=True, timeout=300, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout


def test_bench_model_stages_cover_the_forward_pass():
    out = _run("bench_model.py", "--preset", "cpu", "--input", "48x50", "--erp", "16x64", "--iterations", "2",
               "--runs", "1", "--warmup", "0", "--threads", "1", "--stages")
    rows = dict(re.findall(r"^(\S[^\n]*?)\s{2,}\s*([\d.]+)\s+[\d.]+%", out.split("stages, mean over")[1], re.M))
    for stage in ("encoder", "sweep_features", "pair_correlation", "vct_fuse", "context fuser",
                  "updater step (GRU, heads)", "correlation pyramid lookup", "rest"):
        assert stage in rows, f"no {stage!r} row in:\n{out}"
    calls = dict(re.findall(r"^(updater step \(GRU, heads\)|sample_depth)\s+[\d.]+\s+[\d.]+%\s+(\d+)", out, re.M))
    assert calls == {"updater step (GRU, heads)": "2", "sample_depth": "5"}  # per pass: 2 iterations
    total = float(re.search(r"stages, mean over 5 passes of ([\d.]+) ms", out).group(1))
    assert abs(sum(float(v) for v in rows.values()) - total) < 0.5  # the stages and the rest add up
