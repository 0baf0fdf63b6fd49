"""Self-occlusion masks from a recording: the core estimate and ``omni_bag mask``.

The recordings are made here: a textured scene that moves through each fisheye image from frame to
frame (as when the robot drives and turns), a textured "robot body" fixed in the image, auto
exposure that scales both, and sensor noise.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from freeomnimvs_ros.core.geometry.rig import default_rig_path, load_rig, save_rig
from freeomnimvs_ros.core.self_mask import SelfMaskConfig, SelfMaskError, estimate_self_mask, mask_picture

HEIGHT, WIDTH = 192, 200  # the Sunny rig's 768 x 800, scaled by 1/4


def _texture(rng: np.random.Generator, shape: tuple[int, int], low: float, high: float) -> np.ndarray:
    noise = cv2.GaussianBlur(rng.random(shape).astype(np.float32), (0, 0), 2.0)
    return low + (noise - noise.min()) / (noise.max() - noise.min()) * (high - low)


def _frames(rng, in_view, body, count=40, gain=0.3, static_scene=False):
    """uint8 fisheye frames: the scene shifted at random each frame, ``body`` fixed, all scaled by
    one exposure gain per frame, outside the view black."""
    h, w = in_view.shape
    scene = _texture(rng, (3 * h, 3 * w), 0.1, 0.9)
    body_texture = _texture(rng, (h, w), 0.2, 0.6)
    frames = []
    for _ in range(count):
        dy, dx = (0, 0) if static_scene else (rng.integers(0, 2 * h), rng.integers(0, 2 * w))
        image = scene[dy:dy + h, dx:dx + w].copy()
        image[body] = body_texture[body]
        image = image * rng.uniform(1 - gain, 1 + gain) + rng.normal(0.0, 0.01, image.shape)
        image[~in_view] = 0.0
        frames.append((np.clip(image, 0, 1) * 255).round().astype(np.uint8))
    return frames


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / (a | b).sum())


@pytest.fixture(scope="module")
def in_view():
    return load_rig(default_rig_path()).scaled(HEIGHT, WIDTH).cameras[0].camera.in_view()


@pytest.fixture(scope="module")
def body(in_view):
    """A chassis along the image's bottom and an arm coming in from the right, both from the rim."""
    yy, xx = np.mgrid[0:HEIGHT, 0:WIDTH]
    return in_view & ((yy > 0.78 * HEIGHT) | ((xx > 0.8 * WIDTH) & (yy > 0.45 * HEIGHT)))


def test_in_view_is_the_lens_circle(in_view):
    # the Sunny lenses' 220 deg circle sits inside the image: corners out, centre in
    assert in_view[HEIGHT // 2, WIDTH // 2] and not in_view[0, 0] and not in_view[-1, -1]
    assert 0.5 < in_view.mean() < 0.95


@pytest.mark.parametrize("gain", [0.0, 0.3])
def test_the_still_body_is_found_under_auto_exposure(in_view, body, gain):
    rng = np.random.default_rng(1)
    mask = estimate_self_mask(_frames(rng, in_view, body, gain=gain), in_view, SelfMaskConfig(margin_px=0))
    assert mask.invalid.shape == (HEIGHT, WIDTH) and mask.frames == 40
    assert _iou(mask.invalid, body) > 0.88
    assert mask.regions == 1  # chassis and arm touch: one region
    assert not (mask.invalid & ~in_view).any()  # outside the lens is not "the robot"
    assert mask.share == pytest.approx(body[in_view].mean(), abs=0.02)


def test_the_margin_covers_the_whole_body(in_view, body):
    rng = np.random.default_rng(2)
    mask = estimate_self_mask(_frames(rng, in_view, body), in_view, SelfMaskConfig(margin_px=4))
    assert (mask.invalid & body).sum() / body.sum() > 0.99  # every body pixel masked
    tight = estimate_self_mask(_frames(rng, in_view, body), in_view, SelfMaskConfig(margin_px=0))
    assert mask.invalid.sum() > tight.invalid.sum()


def test_without_gain_matching_exposure_hides_the_body(in_view, body, monkeypatch):
    """The check that the exposure matching does something: with it off, a 30 % auto exposure
    makes the body vary as much as a moving scene, and nothing is found."""
    import freeomnimvs_ros.core.self_mask as self_mask

    monkeypatch.setattr(self_mask, "_gain_matched", lambda stack, reference: stack)
    mask = estimate_self_mask(_frames(np.random.default_rng(1), in_view, body, gain=0.3), in_view)
    assert mask.regions == 0 and not mask.invalid.any()


def test_no_body_no_mask(in_view):
    mask = estimate_self_mask(_frames(np.random.default_rng(3), in_view, np.zeros_like(in_view)), in_view)
    assert mask.regions == 0 and mask.share == 0.0


def test_a_still_patch_inside_the_view_is_kept_only_when_asked(in_view):
    """Lens dirt in the middle of the view is still too; by default only regions that enter from
    the view's rim (a body) are kept, ``border_only=False`` keeps it."""
    yy, xx = np.mgrid[0:HEIGHT, 0:WIDTH]
    spot = (yy - HEIGHT / 2) ** 2 + (xx - WIDTH / 2) ** 2 < 15**2
    frames = _frames(np.random.default_rng(4), in_view, spot)
    assert estimate_self_mask(frames, in_view).regions == 0
    anywhere = estimate_self_mask(frames, in_view, SelfMaskConfig(border_only=False, margin_px=0))
    assert anywhere.regions == 1 and _iou(anywhere.invalid, spot) > 0.7  # a 30 px spot, found at 1/4 size


def test_small_still_specks_are_dropped(in_view):
    yy, xx = np.mgrid[0:HEIGHT, 0:WIDTH]
    rim_speck = in_view & (yy > HEIGHT - 40) & (abs(xx - WIDTH / 2) < 3)  # 6 px wide: under min_area
    mask = estimate_self_mask(_frames(np.random.default_rng(5), in_view, rim_speck), in_view)
    assert mask.regions == 0


def test_a_scene_that_did_not_move_is_refused(in_view, body):
    with pytest.raises(SelfMaskError, match="did not move enough"):
        estimate_self_mask(_frames(np.random.default_rng(6), in_view, body, static_scene=True, gain=0.0), in_view)


def test_bad_input_is_named(in_view, body):
    frames = _frames(np.random.default_rng(7), in_view, body, count=10)
    with pytest.raises(SelfMaskError, match="at least 8"):
        estimate_self_mask(frames[:5], in_view)
    with pytest.raises(SelfMaskError, match="frame 3 is"):
        estimate_self_mask(frames[:3] + [frames[3][:-2]] + frames[4:], in_view)
    with pytest.raises(SelfMaskError, match="in_view is"):
        estimate_self_mask(frames, in_view[:-1])
    with pytest.raises(SelfMaskError, match="max_change"):
        SelfMaskConfig(max_change=0.0)


def test_picture_tints_the_mask(in_view, body):
    mask = estimate_self_mask(_frames(np.random.default_rng(8), in_view, body), in_view)
    picture = mask_picture([mask, mask], width=400)
    assert picture.shape == (round(200 * HEIGHT / WIDTH), 400, 3) and picture.dtype == np.uint8
    tile = cv2.resize(mask.invalid.astype(np.uint8), (200, picture.shape[0]), interpolation=cv2.INTER_NEAREST) > 0
    red_excess = picture[..., 2].astype(int) - picture[..., 1].astype(int)
    assert (red_excess[:, :200][tile] > 0).mean() > 0.99 and (red_excess[:, :200][~tile] > 0).mean() < 0.05


# ------------------------------------------------------------------ omni_bag mask

def _write_bag(path, topics_frames, msgtype="sensor_msgs/msg/Image"):
    from rosbags.rosbag2 import Writer

    from freeomnimvs_ros.ros.bag_tools import array_to_bag_image, typestore

    ts = typestore()
    with Writer(path, version=9) as writer:
        conns = {topic: writer.add_connection(topic, msgtype, typestore=ts) for topic in topics_frames}
        for k in range(len(next(iter(topics_frames.values())))):
            stamp = 1_000_000_000 + k * 100_000_000
            for topic, frames in topics_frames.items():
                msg = array_to_bag_image(frames[k], stamp, topic.split("/")[2])
                writer.write(conns[topic], stamp, ts.serialize_cdr(msg, msgtype))


@pytest.fixture(scope="module")
def robot_bag(tmp_path_factory, in_view, body):
    """Four cameras; cameras 1 and 3 see the body (camera 3's mirrored), 2 and 4 see none; 80
    frames, of which ``omni_bag mask`` reads a spread of 40."""
    pytest.importorskip("rosbags")
    root = tmp_path_factory.mktemp("mask_bag")
    rig_path = root / "rig.yaml"
    save_rig(load_rig(default_rig_path()).scaled(HEIGHT, WIDTH), rig_path)
    views = [cam.camera.in_view() for cam in load_rig(rig_path).cameras]  # the four lenses differ a little
    bodies = [body & views[0], np.zeros_like(body), body[:, ::-1] & views[2], np.zeros_like(body)]
    topics = {f"/omni/cam{v + 1}/image_raw": _frames(np.random.default_rng(10 + v), views[v], b, count=80)
              for v, b in enumerate(bodies)}
    _write_bag(root / "bag", topics)
    return root, rig_path, bodies


def test_omni_bag_mask_writes_a_rig_the_node_loads(robot_bag, tmp_path, capsys):
    from freeomnimvs_ros.ros.bag_tools import main

    root, rig_path, bodies = robot_bag
    out = tmp_path / "masked" / "my_rig.yaml"
    assert main(["mask", str(root / "bag"), "--rig", str(rig_path), "--out", str(out), "--frames", "40",
                 "--margin", "0", "--quiet"]) == 0
    printed = capsys.readouterr().out
    rig = load_rig(out)  # as the node loads it: the PNGs found beside the YAML
    for v, (cam, truth) in enumerate(zip(rig.cameras, bodies)):
        if truth.any():
            assert cam.invalid_mask == f"my_rig_cam{cam.cam_id}_mask.png"
            assert cam.invalid_pixels.shape == (HEIGHT, WIDTH)
            assert _iou(cam.invalid_pixels, truth) > 0.88
            assert f"camera {cam.cam_id} /omni/cam{v + 1}/image_raw:" in printed
        else:
            assert cam.invalid_mask is None and cam.invalid_pixels is None
            assert not (out.parent / f"my_rig_cam{cam.cam_id}_mask.png").exists()
    assert "over 40 frames" in printed and "no mask" in printed
    # the geometry is the input rig's
    source = load_rig(rig_path)
    for cam, src in zip(rig.cameras, source.cameras):
        np.testing.assert_allclose(cam.rotation, src.rotation, atol=1e-6)
        np.testing.assert_allclose(cam.translation, src.translation, atol=1e-6)
    picture = cv2.imread(str(out.parent / "my_rig_masks.png"))
    assert picture is not None and picture.shape[1] == 1600
    assert out.read_text().startswith("# omni_bag mask bag --rig rig.yaml --frames 40")


def test_omni_bag_mask_keeps_the_rigs_own_mask(robot_bag, tmp_path):
    from freeomnimvs_ros.ros.bag_tools import main

    root, rig_path, bodies = robot_bag
    own = np.zeros((HEIGHT // 2, WIDTH // 2), dtype=np.uint8)  # drawn at half size: any size of that aspect
    own[:10, 40:60] = 255  # a strip the user marked at the top of camera 2
    cv2.imwrite(str(tmp_path / "cam2_own.png"), own)
    import yaml

    data = yaml.safe_load(rig_path.read_text())
    data["cameras"][1]["invalid_mask"] = str(tmp_path / "cam2_own.png")
    with_own = tmp_path / "rig_with_own.yaml"
    with_own.write_text(yaml.safe_dump(data))
    out = tmp_path / "out.yaml"
    assert main(["mask", str(root / "bag"), "--rig", str(with_own), "--out", str(out), "--quiet"]) == 0
    cam2 = load_rig(out).cameras[1]
    assert cam2.invalid_mask == "out_cam2_mask.png"
    assert cam2.invalid_pixels[:20, 80:120].all() and cam2.invalid_pixels.mean() < 0.05


def test_omni_bag_mask_errors_are_named(robot_bag, tmp_path, capsys):
    from freeomnimvs_ros.ros.bag_tools import main

    root, rig_path, _ = robot_bag
    out = tmp_path / "out.yaml"
    bag = str(root / "bag")
    cases = [
        (["--image-topics", "/omni/cam1/image_raw", "/omni/cam2/image_raw"], "2 image topics"),
        (["--image-topics", "/a", "/b", "/c", "/d"], "image topics not in the bag: /a"),
        (["--frames", "5"], "at least 8 are needed"),
        (["--max-change", "2"], "--max-change must be in"),
    ]
    for extra, message in cases:
        assert main(["mask", bag, "--rig", str(rig_path), "--out", str(out), "--quiet", *extra]) == 2
        assert message in capsys.readouterr().err
    # images of another aspect ratio than the rig's cameras
    other = tmp_path / "rig_other.yaml"
    save_rig(load_rig(default_rig_path()).scaled(HEIGHT, WIDTH + 40), other)
    assert main(["mask", bag, "--rig", str(other), "--out", str(out), "--quiet"]) == 2
    assert "does not fit the calibration size" in capsys.readouterr().err
    assert not out.exists()
