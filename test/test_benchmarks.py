"""The benchmark scripts run and report what the README quotes from them (tiny sizes, no timing asserted)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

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


def test_check_output_filters_scores_every_filter_on_a_dataset(tmp_path):
    """The README's filter table comes from this script: it runs on an OmniMVS folder and prints a
    row per filter and threshold, with the shares kept falling as the thresholds tighten."""
    import numpy as np

    from freeomnimvs_ros.core.data.omnimvs import write_config, write_sample
    from freeomnimvs_ros.core.geometry import default_rig_path, load_rig

    root = tmp_path / "tiny_things"
    write_config(root, load_rig(default_rig_path()).scaled(48, 50), 1, 2)
    rng = np.random.default_rng(0)
    gt = np.full((320, 640), 1 / 8.0, np.float32)
    gt[:, :320] = 1 / 2.0  # a depth edge: 2 m against 8 m
    gt[80:110] = 0.0  # sky inside the +-45 degree band
    for i in (1, 2):
        write_sample(root, i, [rng.integers(0, 255, (48, 50), dtype=np.uint8) for _ in range(4)], gt)
    png = tmp_path / "filters.png"
    out = _run("check_output_filters.py", "--data", str(root), "--split", "all", "--max-frames", "2",
               "--threads", "1", "--out", str(png), "--frame-out", str(tmp_path / "frame.png"))
    assert re.search(r"frames=2 .* sky pixels=[1-9]", out), out
    assert re.search(r"no filter\s+0\.000\s+kept 100\.0 %", out), out
    by_value = out.split("thresholds a user would set:")[1]
    for name in ("min_confidence", "max_depth_ratio", "nearer only", "between only"):
        kept = [float(k) for k in re.findall(rf"^\s*{name}\s+[\d.]+\s+kept\s+([\d.]+) %", by_value, re.M)]
        assert len(kept) == 6 and kept == sorted(kept, reverse=True), (name, out)
    assert png.stat().st_size > 10_000 and (tmp_path / "frame.png").stat().st_size > 1_000


def test_bench_node_idle_reports_each_mode(monkeypatch):
    """The node as its own process in each mode, measured for a second (no CPU figure asserted: only
    that each mode came up, was measured and is in the table)."""
    pytest.importorskip("rclpy")
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    monkeypatch.setenv("ROS_DOMAIN_ID", "83")
    out = _run("bench_node_idle.py", "--seconds", "1", "--warmup", "0.5", "--size", "96x100", "--threads", "1",
               "--modes", "lazy", "inactive")
    rows = {mode: (cpu, rate) for mode, cpu, rate in re.findall(r"^\| (lazy|inactive) \| (\d+) \| ([\d.]+) \|$", out, re.M)}
    assert set(rows) == {"lazy", "inactive"}, out
    assert "4 cameras 100x96 mono8 at 10 Hz" in out


def test_check_self_mask_scores_each_camera(tmp_path):
    """docs/bag_tools.md's mask table comes from this script: one row per camera, the pasted body found."""
    import numpy as np

    from freeomnimvs_ros.core.data.omnimvs import write_config, write_sample
    from freeomnimvs_ros.core.geometry import default_rig_path, load_rig

    root = tmp_path / "tiny"
    write_config(root, load_rig(default_rig_path()).scaled(96, 100), 1, 12)
    rng = np.random.default_rng(0)
    gt = np.full((320, 640), 1 / 8.0, np.float32)
    for i in range(1, 13):
        write_sample(root, i, [rng.integers(0, 255, (96, 100), dtype=np.uint8) for _ in range(4)], gt)
    png = tmp_path / "masks.png"
    out = _run("check_self_mask.py", "--data", str(root), "--max-frames", "12", "--out", str(png))
    rows = re.findall(r"^\s+(\d)\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)$", out, re.M)
    assert [r[0] for r in rows] == ["1", "2", "3", "4"], out
    for _, body, iou, precision, recall, no_body in rows:
        # at 96 x 100 (24 x 25 where it works) the outline costs much: the body is found, roughly
        assert float(body) > 5 and float(iou) > 0.5 and float(recall) > 0.6 and float(no_body) == 0.0, out
    assert png.stat().st_size > 1_000
    # the folder's own frames (nothing pasted), fewer than the tool's minimum when asked
    own = _run("check_self_mask.py", "--data", str(root), "--max-frames", "3", "--own-frames", "--min-frames", "3")
    rows = re.findall(r"^\s+(\d)\s+([\d.]+)\s+(\d+)$", own, re.M)
    assert [r[0] for r in rows] == ["1", "2", "3", "4"] and "3 frames as they are" in own, own
