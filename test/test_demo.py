"""``omni_demo`` end to end with a tiny freshly initialised checkpoint, and the shared contact-sheet helpers."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile
import torch

from freeomnimvs_ros import demo
from freeomnimvs_ros.core import checkpoint as checkpoint_mod
from freeomnimvs_ros.core import evaluate, visualize
from freeomnimvs_ros.core.checkpoint import CheckpointError, save_checkpoint
from freeomnimvs_ros.core.config import ErpConfig, ModelConfig
from freeomnimvs_ros.core.data.omnimvs import write_config, write_sample
from freeomnimvs_ros.core.geometry import default_rig_path, load_rig
from freeomnimvs_ros.core.model import FreeOmniMVS

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[1]
TINY = ModelConfig(
    preset="cpu", input_height=48, input_width=50, erp=ErpConfig(8, 32, 45.0), num_invdepth=8,
    feature_channels=8, encoder_width=8, encoder_dilations=(1,), hidden_channels=8, context_channels=8,
    iterations=2, corr_levels=1, corr_radius=1,
)
METRIC_ROW = re.compile(r"^\| (\S+) \|((?: [-0-9.]+ \|){8})$", re.M)


@pytest.fixture(autouse=True)
def _private_sweep_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory) -> Path:
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("ckpt") / "tiny.pt"
    save_checkpoint(path, FreeOmniMVS(TINY))
    return path


def _tiny_dataset(root: Path, with_gt: bool, frames: int = 2) -> Path:
    rig = load_rig(default_rig_path()).scaled(48, 50)
    write_config(root, rig, 1, frames)
    rng = np.random.default_rng(0)
    for i in range(1, frames + 1):
        images = [rng.integers(0, 256, (48, 50, 3), dtype=np.uint8) for _ in range(rig.num_views)]
        gt = None
        if with_gt:
            gt = np.full((320, 640), 1 / 4.0, np.float32)
            gt[:100] = 0.0  # sky
        write_sample(root, i, images, gt)
    return root


def _wrote(stdout: str) -> list[Path]:
    return [Path(m) for m in re.findall(r"^wrote (\S+\.png)", stdout, re.M)]


def test_help_is_fast_and_imports_neither_torch_nor_numpy():
    code = (
        "import sys\nfrom freeomnimvs_ros.demo import main\n"
        "try:\n    main(['--help'])\nexcept SystemExit as e:\n    assert e.code == 0\n"
        "print('HEAVY', sorted(m for m in ('torch', 'numpy', 'cv2') if m in sys.modules))\n"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "usage: omni_demo" in proc.stdout and "--checkpoint" in proc.stdout and "--data" in proc.stdout
    assert "HEAVY []" in proc.stdout


def test_default_run_renders_synthetic_frame_and_reports_metrics(tiny_checkpoint, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(checkpoint_mod, "default_checkpoint_path", lambda: tiny_checkpoint)
    out = tmp_path / "out"
    assert demo.main(["--out", str(out)]) == 0
    stdout = capsys.readouterr().out
    rig_line = re.search(r"^rig: (.+)$", stdout, re.M)
    assert rig_line and Path(rig_line.group(1)) == Path(default_rig_path())
    assert re.search(r"^cameras: 4$", stdout, re.M)
    assert "384x400 fisheyes" in stdout and "sweep ERP:" in stdout
    assert re.search(r"^model: preset cpu, input 48x50, output ERP 8x32", stdout, re.M)
    assert f"checkpoint: {tiny_checkpoint}" in stdout
    assert re.search(r"^latency: \d+ ms per frame", stdout, re.M)
    rows = METRIC_ROW.findall(stdout)
    assert [name for name, _ in rows] == [f"synth_{demo.SYNTH_SCENE}_seed{demo.SYNTH_SEED}"]
    values = [float(v) for v in rows[0][1].replace("|", " ").split()]
    assert all(np.isfinite(values)) and 0 <= values[0] <= 100 and values[3] > 0  # bad1 in %, MAE of an untrained net
    pub = re.search(r"^\| synth_\S+ \|((?: [-0-9.]+ \|){5})$", stdout, re.M)
    assert "published tables' units" in stdout and pub
    assert float(pub.group(1).split("|")[3]) == pytest.approx(values[3] / 192 * 100, rel=1e-3, abs=0.01)  # MAE
    (sheet,) = _wrote(stdout)
    assert sheet.parent == out and sheet.is_file()
    img = cv2.imread(str(sheet))
    assert img.shape[1] == demo.SHEET_WIDTH
    assert sheet.stat().st_size < 400_000


def test_data_mode_without_gt_writes_pictures_and_depth_but_no_metrics(tiny_checkpoint, tmp_path, capsys):
    root = _tiny_dataset(tmp_path / "ds", with_gt=False)
    out = tmp_path / "out"
    assert demo.main(["--checkpoint", str(tiny_checkpoint), "--data", str(root), "--frames", "2", "--out", str(out)]) == 0
    stdout = capsys.readouterr().out
    assert "ground truth: no" in stdout
    assert "metrics" not in stdout and not METRIC_ROW.findall(stdout)
    assert sorted(p.name for p in _wrote(stdout)) == ["ds_00001.png", "ds_00002.png"]
    for index in (1, 2):
        depth = tifffile.imread(out / f"ds_{index:05d}_depth.tiff")
        assert depth.shape == (8, 32) and depth.dtype == np.float32
        assert not np.isnan(depth).any() and (depth > 0).all()
    # a folder that is not there: one line, exit status 2
    assert demo.main(["--checkpoint", str(tiny_checkpoint), "--data", str(tmp_path / "no_such_folder"),
                      "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("omni_demo: error: ") and "no_such_folder" in err and "Traceback" not in err


def test_data_mode_takes_frames_from_the_split_asked_for(tiny_checkpoint, tmp_path, capsys):
    root = _tiny_dataset(tmp_path / "ds", with_gt=False, frames=3)
    (root / "splits.yaml").write_text("train: [1, 2]\ntest: [3]\n")
    out = tmp_path / "out"
    assert demo.main(["--checkpoint", str(tiny_checkpoint), "--data", str(root), "--split", "test",
                      "--frames", "5", "--out", str(out)]) == 0
    stdout = capsys.readouterr().out
    assert "split test: 1 frames" in stdout
    assert [p.name for p in _wrote(stdout)] == ["ds_00003.png"]
    # a split the dataset does not have: one line naming it, exit status 2
    assert demo.main(["--checkpoint", str(tiny_checkpoint), "--data", str(root), "--split", "tset",
                      "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("omni_demo: error: ") and "'tset'" in err and "Traceback" not in err
    # options that do not fit: one line, exit status 2, nothing run
    for extra, message in ((["--split", "test"], "--split needs --data"),
                           (["--data", str(root), "--rig", str(root / "config.yaml"), "--seed", "9"],
                            "--rig, --seed: for the synthetic frame only; with --data the dataset's own config.yaml"),
                           (["--data", str(root), "--scene", "indoor"], "--scene: for the synthetic frame only"),
                           (["--threads", "-2"], "--threads must be >= 1"),
                           (["--frames", "0"], "--frames must be >= 1")):
        assert demo.main(["--checkpoint", str(tiny_checkpoint), "--out", str(tmp_path / "never"), *extra]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"omni_demo: error: {message}"), err
    assert not (tmp_path / "never").exists()


def test_data_mode_with_gt_adds_gt_and_error_panels_and_metrics(tiny_checkpoint, tmp_path, capsys):
    root = _tiny_dataset(tmp_path / "ds_gt", with_gt=True, frames=1)
    assert demo.main(["--checkpoint", str(tiny_checkpoint), "--data", str(root), "--out", str(tmp_path / "with")]) == 0
    stdout = capsys.readouterr().out
    assert "ground truth: yes" in stdout and [n for n, _ in METRIC_ROW.findall(stdout)] == ["ds_gt"]
    with_gt = cv2.imread(str(_wrote(stdout)[0]))
    no_gt_root = _tiny_dataset(tmp_path / "ds_nogt", with_gt=False, frames=1)
    assert demo.main(["--checkpoint", str(tiny_checkpoint), "--data", str(no_gt_root), "--out", str(tmp_path / "no")]) == 0
    without = cv2.imread(str(_wrote(capsys.readouterr().out)[0]))
    # prediction + GT + error (3 ERP panels) against prediction + confidence (2): one panel more
    assert with_gt.shape[0] > without.shape[0]


def test_a_picture_that_cannot_be_written_is_a_one_line_error(tiny_checkpoint, tmp_path, monkeypatch, capsys):
    root = _tiny_dataset(tmp_path / "ds_w", with_gt=False, frames=1)
    monkeypatch.setattr(cv2, "imwrite", lambda *args, **kwargs: False)  # a full disk: OpenCV says False
    assert demo.main(["--checkpoint", str(tiny_checkpoint), "--data", str(root), "--out", str(tmp_path / "w")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("omni_demo: error: could not write ") and "Traceback" not in err, err


def test_missing_default_weights_fails_with_a_hint(tmp_path, monkeypatch, capsys):
    def missing():
        raise CheckpointError("packaged default weights not found at /nowhere/freeomnimvs_cpu.pt")

    monkeypatch.setattr(checkpoint_mod, "default_checkpoint_path", missing)
    assert demo.main(["--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "default weights not found" in err and "--checkpoint PATH" in err
    assert not (tmp_path / "out").exists()
    assert demo.main(["--checkpoint", str(tmp_path / "absent.pt"), "--out", str(tmp_path / "out")]) == 2
    assert "absent.pt" in capsys.readouterr().err


def test_colorize_depth_maps_inverse_depth_sky_far_no_estimate_black():
    min_depth = 0.5
    depth = np.array([[0.5, 1.0, 4.0, np.inf, np.nan]], dtype=np.float32)
    img = visualize.colorize_depth(depth, min_depth)
    assert img.shape == (1, 5, 3) and img.dtype == np.uint8
    expected = visualize.colorize_invdepth(np.array([[2.0, 1.0, 0.25, 0.0, 0.0]]), 2.0)
    np.testing.assert_array_equal(img[:, :4], expected[:, :4])  # min_depth = the warm end, sky = the far end
    assert (img[0, 4] == 0).all() and img[0, 3].any()  # no estimate is black, unlike the sky
    with pytest.raises(ValueError, match="min_depth"):
        visualize.colorize_depth(depth, 0.0)


def test_contact_sheet_keeps_rgb_colours_and_stacks_panels():
    red_rgb = np.zeros((40, 50, 3), np.uint8)
    red_rgb[..., 0] = 255
    erp = visualize.colorize_invdepth(np.linspace(0, 1, 64, dtype=np.float32).reshape(4, 16), 1.0)
    bar = visualize.colorbar(160, cv2.COLORMAP_TURBO, visualize.depth_ticks(1.0))
    one = visualize.contact_sheet([red_rgb, None], [("a", erp, bar)], width=160)
    two = visualize.contact_sheet([red_rgb, None], [("a", erp, bar), ("b", erp, None)], width=160)
    assert one.shape[1] == two.shape[1] == 160
    assert two.shape[0] - one.shape[0] == 22 + 40  # title strip + ERP enlarged to 160 px wide
    b, g, r = one[40, 40]  # centre of the first (RGB red) fisheye, now BGR
    assert r == 255 and b == 0 and g == 0
    assert one[:64, 80:].mean() < 40  # the absent camera is a dark tile
    # each fisheye named by the rig's cam_id, not its position (a config.yaml listing them 2, 1)
    named = visualize.contact_sheet([red_rgb, None], [("a", erp, bar)], width=160, labels=["cam2", "cam1"])
    assert named.shape == one.shape and not np.array_equal(named[:20], one[:20])
    assert np.array_equal(named[25:], one[25:])  # only the labels differ
    assert np.array_equal(visualize.contact_sheet([red_rgb, None], [("a", erp, bar)], width=160,
                                                  labels=["cam1", "cam2"]), one)
    # near (large inverse depth) is warm, far is dark; evaluate re-uses the same functions
    assert evaluate.colorize_invdepth is visualize.colorize_invdepth
    labels = [label for _, label in visualize.depth_ticks(1 / 1.65)]
    assert labels[0] == "inf" and labels[-1] == "1.6 m" and "2 m" in labels
