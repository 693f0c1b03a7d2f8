"""Simulated biplane imaging of the needle tip.

Two fixed imaging cameras of the scene (``imaging_yz`` looks along -x and sees the
y-z plane, ``imaging_xz`` looks along +y and sees x-z) each give the tip's pixel
position; the 3D tip position is triangulated from the two viewing rays.

Camera model (pinhole, read from the compiled model, nothing hand-set):

- extrinsics: ``data.cam_xpos`` (centre) and ``data.cam_xmat`` (columns = camera x, y,
  z axes in world). A MuJoCo camera looks along its -z axis, with +y up and +x right.
- intrinsics: ``model.cam_fovy`` is the vertical field of view in degrees; focal length
  in pixels f = (H / 2) / tan(fovy / 2), square pixels, principal point at the image
  centre (W / 2, H / 2). Cameras that set ``sensorsize``/``focal`` are refused.
- pixel coordinates (u, v): u to the right from the left edge of the image, v down from
  its top edge, both in pixels; the centre of pixel (row i, column j) is (j + 0.5, i + 0.5).
  ``mujoco.Renderer.render`` returns rows top first, matching v.
  For a point with camera coordinates (xc, yc, zc), zc < 0 in front of the camera:
  u = W/2 + f xc / (-zc),  v = H/2 - f yc / (-zc).

Modes:

- ``"render"``: render both cameras offscreen (MUJOCO_GL=egl), segment the red tip
  marker by colour, take the intensity-weighted (sub-pixel) centroid.
- ``"analytic"``: project the true tip with the same camera model (pure numpy, for
  Monte Carlo). With noise off the two modes agree within 1 px (tests/test_imaging.py).

Both add the same i.i.d. Gaussian pixel noise (std ``pixel_noise_px``) to u and v before
triangulating. In ``needlesim run`` frames come at the control rate and the closed loop
(:mod:`needlesim.sensors`) applies the latency itself; :class:`FrameSchedule` is for a loop
of one's own whose control runs faster than its frames.

A tip outside a camera's image, or not found by segmentation, gives NaN pixels for that
camera and a NaN 3D measurement: the caller treats it as a missed frame.
"""

from __future__ import annotations

import math
from pathlib import Path

import mujoco
import numpy as np

from needlesim.errors import ModelError
from needlesim.scene import Scene

IMAGING_CAMERAS = ("imaging_yz", "imaging_xz")
#: Geom group rendered for measurement: 0 = the needle. Tissue (1) is radiolucent here
#: and obstacles (2) are hidden so they cannot occlude the tip; frames show everything.
MEASURE_GEOMGROUPS = (0,)
#: Segmentation: a pixel's redness r - max(g, b) in [0, 1]; pixels above this are tip.
#: The tip marker is pure red and fully emissive (needle.xml): 1.0 in its interior, lower
#: on anti-aliased edges; the grey shaft and black background give ~0.
REDNESS_MIN = 0.2


class Camera:
    """Pinhole model of one MuJoCo camera at a given image size (see module docstring)."""

    def __init__(self, scene: Scene, name: str, width: int, height: int):
        m, d = scene.model, scene.data
        cid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, name)
        if cid < 0:
            raise ModelError(f"no camera named '{name}'; required for imaging", file=scene.file)
        if np.any(m.cam_sensorsize[cid] > 0):
            raise ModelError(
                "camera sets sensorsize/focal; allowed: fovy only", file=scene.file, field=name
            )
        mujoco.mj_camlight(m, d)  # camera poses; fixed cameras never move afterwards
        self.name = name
        self.id = cid
        self.width = int(width)
        self.height = int(height)
        self.center = d.cam_xpos[cid].copy()
        self.R = d.cam_xmat[cid].reshape(3, 3).copy()  # columns: camera axes in world
        self.fovy = float(np.deg2rad(m.cam_fovy[cid]))
        self.f = 0.5 * self.height / np.tan(0.5 * self.fovy)
        self.cx = 0.5 * self.width
        self.cy = 0.5 * self.height
        self._R = tuple(tuple(float(v) for v in row) for row in self.R)  # for project, ray
        self._c = tuple(float(v) for v in self.center)

    def project(self, p) -> np.ndarray:
        """Pixel (u, v) of the world point p (3,); NaN behind the camera or off-image.

        Plain floats (one point per control step: numpy's per-call cost would be most of
        it)."""
        px, py, depth = self._camera_coords(p)
        if not depth > 0:
            return np.array([np.nan, np.nan])
        u = self.cx + self.f * px / depth
        v = self.cy - self.f * py / depth
        if not (0 <= u <= self.width and 0 <= v <= self.height):
            return np.array([np.nan, np.nan])
        return np.array([u, v])

    def _camera_coords(self, p) -> tuple[float, float, float]:
        """World point p (3,) in camera coordinates, R^T (p - c) (the columns of R are the
        camera axes), as (x, y, depth) with depth = -z along the viewing direction."""
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = self._R
        x, y, z = (float(p[0]) - self._c[0], float(p[1]) - self._c[1],
                   float(p[2]) - self._c[2])  # fmt: skip
        return (r00 * x + r10 * y + r20 * z, r01 * x + r11 * y + r21 * z,
                -(r02 * x + r12 * y + r22 * z))  # fmt: skip

    def ray(self, uv) -> tuple[np.ndarray, np.ndarray]:
        """Viewing ray of pixel uv: (origin (3,), unit direction (3,)) in world."""
        a, b = (float(uv[0]) - self.cx) / self.f, -(float(uv[1]) - self.cy) / self.f
        R = self._R  # direction R (a, b, -1), normalised
        d = [R[i][0] * a + R[i][1] * b - R[i][2] for i in range(3)]
        n = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
        return self.center, np.array([d[0] / n, d[1] / n, d[2] / n])

    def pixel_size_at(self, p) -> float:
        """Metres per pixel at the depth of point p."""
        p = np.asarray(p, dtype=float).reshape(3)
        return float(self._camera_coords(p)[2] / self.f)


def triangulate(rays: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """Least-squares point closest to all rays (origin, unit direction).

    Minimises the sum of squared perpendicular distances: sum_i (I - d_i d_i^T)(p - c_i) = 0,
    the 3 x 3 system A p = b solved by Cramer's rule in plain floats (A is symmetric and
    positive definite unless there is one ray or the rays are parallel: then NaN). For
    two rays this is the midpoint of their common perpendicular (det A = 2 sin^2 of the
    angle between them: nearly parallel rays give a poorly conditioned point).
    """
    # (the sums and the determinants written out term by term, in the order of the
    # loops they replace: the same numbers, without ~10 us of list-building a frame)
    a00 = a01 = a02 = a10 = a11 = a12 = a20 = a21 = a22 = 0.0
    b0 = b1 = b2 = 0.0
    for c, d in rays:
        c0, c1, c2 = float(c[0]), float(c[1]), float(c[2])
        d0, d1, d2 = float(d[0]), float(d[1]), float(d[2])
        dc = d0 * c0 + d1 * c1 + d2 * c2
        a00 += 1.0 - d0 * d0
        a01 += 0.0 - d0 * d1
        a02 += 0.0 - d0 * d2
        b0 += c0 - d0 * dc
        a10 += 0.0 - d1 * d0
        a11 += 1.0 - d1 * d1
        a12 += 0.0 - d1 * d2
        b1 += c1 - d1 * dc
        a20 += 0.0 - d2 * d0
        a21 += 0.0 - d2 * d1
        a22 += 1.0 - d2 * d2
        b2 += c2 - d2 * dc

    def det(m00, m01, m02, m10, m11, m12, m20, m21, m22):
        return (m00 * (m11 * m22 - m12 * m21)
                - m01 * (m10 * m22 - m12 * m20)
                + m02 * (m10 * m21 - m11 * m20))  # fmt: skip

    den = det(a00, a01, a02, a10, a11, a12, a20, a21, a22)
    if not (den != 0.0 and math.isfinite(den)):  # one ray, or parallel ones: no single point
        return np.full(3, np.nan)
    return np.array([
        det(b0, a01, a02, b1, a11, a12, b2, a21, a22) / den,
        det(a00, b0, a02, a10, b1, a12, a20, b2, a22) / den,
        det(a00, a01, b0, a10, a11, b1, a20, a21, b2) / den,
    ])  # fmt: skip


def detect_tip(image: np.ndarray) -> np.ndarray:
    """Sub-pixel (u, v) of the red tip marker in an (H, W, 3) uint8 image; NaN if absent."""
    img = image.astype(np.float32) / 255.0
    redness = img[..., 0] - np.maximum(img[..., 1], img[..., 2])
    w = np.where(redness > REDNESS_MIN, redness, 0.0)
    total = w.sum()
    if total <= 0:
        return np.array([np.nan, np.nan])
    rows, cols = np.indices(w.shape)
    # Pixel centres at +0.5 (module docstring).
    return np.array([(w * (cols + 0.5)).sum() / total, (w * (rows + 0.5)).sum() / total])


class Imager:
    """Biplane tip measurement.

    Parameters
    ----------
    scene : Scene with cameras ``imaging_yz`` and ``imaging_xz``
    mode : "analytic" (project the true tip, pure numpy) or "render" (render + segment)
    width, height : image size (px); at most the model's offscreen buffer (1920 x 1440)
    pixel_noise_px : std of Gaussian noise added to u and v (px), >= 0
    rng : numpy Generator for the noise; default ``np.random.default_rng(0)``
    """

    def __init__(
        self,
        scene: Scene,
        mode: str = "analytic",
        width: int = 640,
        height: int = 480,
        pixel_noise_px: float = 0.0,
        rng: np.random.Generator | None = None,
        cameras: tuple[str, str] = IMAGING_CAMERAS,
    ):
        if mode not in ("analytic", "render"):
            raise ValueError(f"mode: {mode!r}; allowed: 'analytic', 'render'")
        if not (np.isfinite(pixel_noise_px) and pixel_noise_px >= 0):
            raise ValueError(f"pixel_noise_px: {pixel_noise_px}; allowed: finite, >= 0")
        self.scene = scene
        self.mode = mode
        self.width = int(width)
        self.height = int(height)
        self.pixel_noise_px = float(pixel_noise_px)
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.cameras = [Camera(scene, c, self.width, self.height) for c in cameras]
        self._renderer: mujoco.Renderer | None = None
        self._measure_opt = mujoco.MjvOption()
        self._measure_opt.geomgroup[:] = 0
        for g in MEASURE_GEOMGROUPS:
            self._measure_opt.geomgroup[g] = 1
        self._measure_opt.sitegroup[:] = 0

    # --------------------------------------------------------------- rendering
    @property
    def renderer(self) -> mujoco.Renderer:
        if self._renderer is None:  # (no shadow map: these renders draw no shadows)
            quality = self.scene.model.vis.quality
            shadowsize, quality.shadowsize = quality.shadowsize, 0
            try:
                self._renderer = mujoco.Renderer(self.scene.model, self.height, self.width)
            finally:
                quality.shadowsize = shadowsize
        return self._renderer

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def render(self, camera: str, scene_option: mujoco.MjvOption | None = None) -> np.ndarray:
        """(H, W, 3) uint8 image of one camera in the scene's current state, without
        shadows: on the CPU (Mesa's llvmpipe) the shadow map took ~70 % of a 640 x 480
        render (45 -> 13 ms) and ~40 ms of the renderer's start; the tip detection gives
        the same pixels without it (80 detections checked), and the saved frames look
        the same but for the organ's self-shadow."""
        r = self.renderer
        r.update_scene(self.scene.data, camera=camera, scene_option=scene_option)
        r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        return r.render()

    # --------------------------------------------------------------- measuring
    def pixels_true(self, p_true) -> dict[str, np.ndarray]:
        """Noise-free pixel of the tip in each camera: projected (analytic) or detected."""
        p_true = np.asarray(p_true, dtype=float).reshape(3)
        if self.mode == "analytic":
            return {c.name: c.project(p_true) for c in self.cameras}
        self.scene.move_tip(p_true)
        return {c.name: detect_tip(self.render(c.name, self._measure_opt)) for c in self.cameras}

    def measure(self, p_true) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """One imaging frame of the tip at p_true (3,).

        Returns (p_measured (3,), pixels) where pixels maps camera name to the noisy (u, v)
        used for triangulation. NaN (all three components) if the tip is not seen in
        both cameras.
        """
        pixels = self.pixels_true(p_true)
        if self.pixel_noise_px > 0:
            for name in pixels:
                pixels[name] = pixels[name] + self.rng.normal(0.0, self.pixel_noise_px, 2)
        return self.triangulate(pixels), pixels

    def triangulate(self, pixels: dict[str, np.ndarray]) -> np.ndarray:
        """3D point from one pixel per imaging camera (NaN if any pixel is NaN)."""
        uvs = [pixels[c.name] for c in self.cameras]
        if not all(math.isfinite(uv[0]) and math.isfinite(uv[1]) for uv in uvs):
            return np.full(3, np.nan)
        return triangulate([c.ray(uv) for c, uv in zip(self.cameras, uvs, strict=True)])

    # --------------------------------------------------------------- frames
    def frame(self, p_true) -> list[tuple[str, np.ndarray, np.ndarray]]:
        """Render every imaging camera with the tip at ``p_true``.

        Returns [(camera name, HxWx3 uint8 image of the whole scene, the tip's pixel
        (u, v) as this imager finds it, noise-free: projected in analytic mode, detected
        in the masked render in render mode; NaN when not found)]. Analytic mode renders
        each camera once, render mode twice (the detection, then the whole scene).
        """
        p_true = np.asarray(p_true, dtype=float).reshape(3)
        pixels = self.pixels_true(p_true)  # the tip as this imager measures it
        self.scene.move_tip(p_true)
        return [(c.name, self.render(c.name).copy(), pixels[c.name]) for c in self.cameras]

    def save_frame(self, folder: str | Path, p_true, index: int) -> list[Path]:
        """Save one PNG per imaging camera showing the whole scene with the detected tip
        marked by a green cross; returns the file paths (``<camera>_<index:04d>.png``).
        """
        return write_frames(folder, self.frame(p_true), index)


def write_png(path: str | Path, rgb: np.ndarray, level: int = 6) -> None:
    """An (H, W, 3) uint8 image as an 8-bit RGB PNG (no filter, zlib), written atomically.

    ~4 ms for 640 x 480 where matplotlib's imsave takes ~45 ms and ~0.3 s to import.
    """
    import struct
    import zlib

    from ._io import atomic_open

    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3 or 0 in rgb.shape:
        raise ValueError(f"an image of shape {rgb.shape}, {rgb.dtype}; allowed: (H, W, 3) "
                         "uint8, H, W >= 1")  # fmt: skip
    rgb = np.ascontiguousarray(rgb)
    h, w = rgb.shape[:2]
    rows = np.zeros((h, 1 + 3 * w), np.uint8)  # each row: filter type 0, then its pixels
    rows[:, 1:] = rgb.reshape(h, 3 * w)

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (
            struct.pack(">I", len(data))
            + kind
            + data
            + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
        )

    header = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)  # 8 bits, truecolour, no interlace
    data = chunk(b"IDAT", zlib.compress(rows.tobytes(), level))
    with atomic_open(path, "wb") as fh:
        fh.write(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + data + chunk(b"IEND", b""))


def write_frames(folder: str | Path, frames, index: int) -> list[Path]:
    """Write frames from :meth:`Imager.frame` as ``<camera>_<index:04d>.png``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for name, img, uv in frames:
        img = img.copy()
        if np.all(np.isfinite(uv)):
            _draw_cross(img, uv, color=(0, 255, 0))
        path = folder / f"{name}_{index:04d}.png"
        write_png(path, img)
        out.append(path)
    return out


def _draw_cross(img: np.ndarray, uv: np.ndarray, color, half: int = 8, gap: int = 3) -> None:
    """Draw a '+' centred on pixel uv, leaving a gap so the tip itself stays visible."""
    h, w = img.shape[:2]
    j, i = int(uv[0]), int(uv[1])
    for k in range(gap, half + 1):
        for di, dj in ((k, 0), (-k, 0), (0, k), (0, -k)):
            if 0 <= i + di < h and 0 <= j + dj < w:
                img[i + di, j + dj] = color


class FrameSchedule:
    """Frame rate and latency on the insertion-length axis.

    At insertion speed v (m/s) a camera at rate_hz gives one frame every v / rate_hz of
    insertion, delivered latency_s * v later. Defaults: 7.5 Hz stereo [R11] at 5 mm/s
    (model.md section 5: 1-10 mm/s), i.e. a frame every 0.667 mm, no latency.

    Use: ``schedule.step(l, p_true)`` once per control step with the insertion length l;
    it captures a frame when one is due and returns the newest delivered measurement
    (p_measured (3,), l_captured) or None before the first delivery.
    """

    def __init__(
        self,
        imager: Imager,
        rate_hz: float = 7.5,
        latency_s: float = 0.0,
        insertion_speed: float = 0.005,
    ):
        if not (rate_hz > 0 and insertion_speed > 0 and latency_s >= 0):
            raise ValueError("rate_hz, insertion_speed: allowed > 0; latency_s: allowed >= 0")
        self.imager = imager
        self.frame_interval = insertion_speed / rate_hz  # m of insertion per frame
        self.latency_length = latency_s * insertion_speed  # m of insertion
        self._next = None
        self._pending: list[tuple[float, np.ndarray]] = []
        self._latest: tuple[np.ndarray, float] | None = None

    def step(self, l: float, p_true) -> tuple[np.ndarray, float] | None:
        if self._next is None:
            self._next = l
        # A small slack so floating-point accumulation in l does not skip a frame.
        if l >= self._next - 1e-12:
            p_meas, _ = self.imager.measure(p_true)
            self._pending.append((l, p_meas))
            self._next += self.frame_interval * max(
                1, int(np.floor((l - self._next) / self.frame_interval + 1e-9)) + 1
            )
        while self._pending and self._pending[0][0] + self.latency_length <= l + 1e-12:
            l_cap, p = self._pending.pop(0)
            self._latest = (p, l_cap)
        return self._latest
