"""Imaging tests with real offscreen rendering (MUJOCO_GL=egl, set in conftest.py)."""

from __future__ import annotations

import matplotlib.image
import mujoco
import numpy as np
import pytest

from needlesim.imaging import Camera, FrameSchedule, Imager, detect_tip, triangulate
from needlesim.scene import MODELS_DIR, Scene

# Tip positions spread over the obstacle scene's tissue, in and off the plane x = 0.
TIPS = [
    (0.0, 0.0, 0.01),
    (0.0, 0.0, 0.1),
    (0.02, -0.1, 0.2),
    (0.003, -0.149, 0.246),
    (-0.05, 0.1, 0.3),
    (0.08, -0.25, 0.33),
]


@pytest.fixture(scope="module")
def scene():
    return Scene.from_file(MODELS_DIR / "scene_obstacles.xml")


@pytest.fixture(scope="module")
def render_imager(scene):
    im = Imager(scene, mode="render")
    yield im
    im.close()


@pytest.fixture(scope="module")
def analytic_imager(scene):
    return Imager(scene, mode="analytic")


def test_camera_model_matches_mujoco_geometry(scene):
    cam = Camera(scene, "imaging_yz", 640, 480)
    # The camera centre projects nowhere; a point straight ahead (along -z_cam) lands on
    # the principal point, exactly.
    ahead = cam.center - 0.5 * cam.R[:, 2]
    np.testing.assert_allclose(cam.project(ahead), [320, 240], atol=1e-9)
    # imaging_yz looks along -x with image right = -y and image up = -z (scene file).
    np.testing.assert_allclose(cam.R[:, 2], [1, 0, 0], atol=1e-12)
    uv0, uv1 = cam.project(ahead), cam.project(ahead + [0, -0.01, 0])
    assert uv1[0] > uv0[0] and uv1[1] == pytest.approx(uv0[1])
    uv2 = cam.project(ahead + [0, 0, 0.01])
    assert uv2[1] > uv0[1]  # deeper in tissue = lower in the image
    # Ray through a projected point passes through it (to rounding).
    p = np.array([0.01, -0.05, 0.2])
    c, d = cam.ray(cam.project(p))
    np.testing.assert_allclose(np.cross(p - c, d), 0, atol=1e-12)


@pytest.mark.parametrize("p", TIPS)
def test_render_within_one_pixel_of_projection(scene, render_imager, analytic_imager, p):
    rendered = render_imager.pixels_true(p)
    projected = analytic_imager.pixels_true(p)
    for name in ("imaging_yz", "imaging_xz"):
        # Spec: noise-free segmentation within 1 px of the projected truth.
        assert np.all(np.isfinite(rendered[name]))
        assert np.linalg.norm(rendered[name] - projected[name]) < 1.0, name
    p_meas, _ = render_imager.measure(p)
    # 1 px is ~1 mm at these depths (Camera.pixel_size_at); two near-orthogonal views
    # give a 3D error of the order of one pixel size.
    px = max(c.pixel_size_at(p) for c in render_imager.cameras)
    assert np.linalg.norm(p_meas - p) < px
    # Analytic mode with noise off inverts the projection exactly (to rounding).
    p_an, _ = analytic_imager.measure(p)
    np.testing.assert_allclose(p_an, p, atol=1e-9)


def test_tip_outside_image_is_nan(analytic_imager):
    p_meas, pixels = analytic_imager.measure([0.0, 5.0, 0.2])  # far off to the side
    assert np.all(np.isnan(p_meas))
    assert np.all(np.isnan(pixels["imaging_yz"]))


def test_detect_tip_subpixel_on_synthetic_blob():
    img = np.zeros((20, 30, 3), np.uint8)
    img[5:8, 10:14, 0] = 255  # rows 5..7, cols 10..13: centre (u, v) = (12, 6.5)
    np.testing.assert_allclose(detect_tip(img), [12.0, 6.5])
    img[5:8, 10:14, 1] = 255  # now yellow: not the tip
    assert np.all(np.isnan(detect_tip(img)))


def test_triangulate_two_rays_midpoint():
    c1, d1 = np.array([1.0, 0, 0]), np.array([-1.0, 0, 0])
    c2, d2 = np.array([0.0, -1, 0.002]), np.array([0.0, 1, 0])  # skew by 2 mm in z
    np.testing.assert_allclose(triangulate([(c1, d1), (c2, d2)]), [0, 0, 0.001], atol=1e-15)


def test_pixel_noise_statistics_and_determinism(scene):
    p = np.array([0.0, -0.1, 0.2])
    a = Imager(scene, pixel_noise_px=2.0, rng=np.random.default_rng(7))
    b = Imager(scene, pixel_noise_px=2.0, rng=np.random.default_rng(7))
    truth = a.cameras[0].project(p)
    draws = np.array([a.measure(p)[1]["imaging_yz"] - truth for _ in range(2000)])
    # Std of the sample std from 2000 draws is ~1.6 %; 6 % is > 3 sigma.
    np.testing.assert_allclose(draws.std(axis=0), 2.0, rtol=0.06)
    # Mean within 4 sigma of 0: sigma = 2 / sqrt(2000) = 0.045 px.
    assert np.all(np.abs(draws.mean(axis=0)) < 0.18)
    a2 = Imager(scene, pixel_noise_px=2.0, rng=np.random.default_rng(7))
    np.testing.assert_array_equal(a2.measure(p)[0], b.measure(p)[0])


def test_save_frames_writes_pngs_with_mark(render_imager, tmp_path):
    paths = render_imager.save_frame(tmp_path, TIPS[3], 3)
    assert [p.name for p in paths] == ["imaging_yz_0003.png", "imaging_xz_0003.png"]
    img = matplotlib.image.imread(paths[0])
    assert img.shape[:2] == (480, 640)
    green = (img[..., 1] > 0.9) & (img[..., 0] < 0.1) & (img[..., 2] < 0.1)
    assert green.sum() >= 20  # the cross: 4 arms of 6 px


def test_frame_schedule_rate_and_latency(scene):
    im = Imager(scene)
    # 7.5 Hz at 5 mm/s: a frame every 0.6667 mm; latency 0.2 s = 1 mm of insertion.
    sched = FrameSchedule(im, rate_hz=7.5, latency_s=0.2, insertion_speed=0.005)
    got = []
    for k in range(41):  # l = 0 .. 4 mm in 0.1 mm steps
        l = 1e-4 * k
        out = sched.step(l, [0, 0, 0.005 + l])
        got.append(None if out is None else out[1])
    assert got[:10] == [None] * 10  # nothing delivered before l = 1 mm
    captured = sorted({g for g in got if g is not None})
    # Frames are captured on the first control step at or after each 0.667 mm mark.
    np.testing.assert_allclose(captured, [0.0, 7e-4, 1.4e-3, 2e-3, 2.7e-3], atol=1e-12)
    assert got[-1] == pytest.approx(2.7e-3)  # latest delivered at l = 4 mm (3.4 mm frame
    # captured at 3.4 mm arrives at 4.4 mm, not yet)


def test_render_mode_follows_scene_state(scene, render_imager):
    # Render mode images what MuJoCo holds: the tip mocap body is moved to p_true.
    render_imager.measure([0.0, -0.05, 0.15])
    mocap = scene.model.body_mocapid[
        mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_BODY, "needle_tip")
    ]
    np.testing.assert_allclose(scene.data.mocap_pos[mocap], [0.0, -0.05, 0.15])


def test_write_png_round_trips_through_an_independent_decoder(tmp_path):
    # needlesim's own PNG writer, read back by matplotlib (Pillow's decoder): every
    # pixel exactly, odd sizes included.
    from needlesim.imaging import write_png

    rng = np.random.default_rng(3)
    for h, w in ((480, 640), (7, 5), (1, 1)):
        img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        write_png(tmp_path / f"i{h}.png", img)
        back = matplotlib.image.imread(tmp_path / f"i{h}.png")  # floats in [0, 1]
        np.testing.assert_array_equal(np.round(back * 255).astype(np.uint8), img)
    for bad in (np.zeros((4, 4), np.uint8), np.zeros((4, 4, 3)), np.zeros((0, 4, 3), np.uint8)):
        with pytest.raises(ValueError, match="allowed: \\(H, W, 3\\) uint8"):
            write_png(tmp_path / "bad.png", bad)  # no silent wrap of floats or wrong shapes
    assert not list(tmp_path.glob(".*tmp*"))  # nothing half-written left behind
