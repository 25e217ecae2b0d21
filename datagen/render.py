"""Offscreen depth rendering with MuJoCo and a Kinect-style depth-sensor noise model.

Cameras are given as ``T_world_camera`` in the OpenCV convention (x right, y down, z forward;
see :func:`datagen.geometry.look_at`) with a pinhole ``K`` from
:func:`datagen.geometry.intrinsics` (square pixels, principal point at the image centre).
MuJoCo cameras look along their -z axis with +y up (the OpenGL convention), so the camera
frame is turned half a turn about its x axis: ``R_mujoco = R_opencv @ diag(1, -1, -1)``.

Depth images are (H,W) float32 metres along the optical axis (z of the camera frame), row 0
at the top of the image, pixel (v, u) covering ``[u, u+1) x [v, v+1)`` in the coordinates of
``K`` (its centre at ``u + 0.5``). 0 marks a pixel without a return (nothing within the far
plane, or a dropout of the noise model).

mujoco is imported inside the functions (the module is imported by the scenes stage only).
"""

from __future__ import annotations

import contextlib
import sys
import threading
from functools import lru_cache

import numpy as np

from datagen.geometry import intrinsics

CAMERA_NAME = "datagen_depth"

# OpenCV camera axes -> MuJoCo camera axes (x stays, y and z flip).
CV_TO_MJ = np.diag([1.0, -1.0, -1.0])


def camera_xml(fov_y_deg: float) -> str:
    """A fixed world camera whose pose is set per frame by :class:`DepthCamera`."""
    return f'<camera name="{CAMERA_NAME}" mode="fixed" pos="0 0 1" fovy="{float(fov_y_deg):.9g}"/>'


def opencv_to_mujoco(T_world_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(4,4) OpenCV T_world_camera -> MuJoCo camera position (3,) and orientation matrix (3,3)."""
    T = np.asarray(T_world_camera, dtype=np.float64)
    return T[:3, 3].copy(), T[:3, :3] @ CV_TO_MJ


def check_intrinsics(K: np.ndarray, width: int, height: int, fov_y_deg: float) -> None:
    """MuJoCo's camera model is a symmetric frustum from fovy: refuse a K it cannot render."""

    expect = intrinsics(width, height, fov_y_deg)
    if not np.allclose(K, expect, rtol=1e-6, atol=1e-6):
        raise ValueError(
            f"camera K {np.asarray(K).tolist()} is not the centred square-pixel pinhole of "
            f"{width}x{height} at fov_y {fov_y_deg} deg that MuJoCo renders"
        )


_GL: dict = {}  # (pid, width, height) -> the process's GL context, made once and kept


def _gl_context(width: int, height: int):
    """The process's offscreen GL context (MuJoCo's ``MUJOCO_GL`` backend), made on first use and
    kept: a scene's camera is made per model, the context need not be. None without a backend.
    Rendering goes to the model's own offscreen framebuffer, so the context's size is nominal."""
    import os

    from mujoco.rendering.classic import gl_context

    if gl_context.GLContext is None:
        return None
    key = (os.getpid(), int(width), int(height))
    ctx = _GL.get(key)
    if ctx is None:
        ctx = _GL[key] = gl_context.GLContext(int(width), int(height))
    return ctx


class DepthCamera:
    """Renders depth images of a MuJoCo model from OpenCV camera poses.

    The model must contain :func:`camera_xml` and an offscreen buffer of at least
    ``width x height`` (``datagen.mjcf.world(offscreen=...)``). ``near_m``/``far_m`` set the
    clipping planes (written into the model's visual map, which also sets how MuJoCo linearises
    the depth buffer).

    The depth of a frame is exactly what ``mujoco.Renderer`` in depth mode returns (the same
    scene flags, read-back and float64 linearisation, the rows flipped), made with less around
    it: the GL context is the process's (:func:`_gl_context`), only the model's render context
    is made per camera, and the read-back and linearisation reuse buffers."""

    def __init__(self, model, width: int, height: int, near_m: float = 0.1, far_m: float = 2.0):
        import mujoco

        self.model = model
        self.width, self.height = int(width), int(height)
        self.cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, CAMERA_NAME)
        if self.cam_id < 0:
            raise ValueError(f"model has no camera {CAMERA_NAME!r}; add datagen.render.camera_xml()")
        buf_w, buf_h = model.vis.global_.offwidth, model.vis.global_.offheight
        if self.width > buf_w or self.height > buf_h:
            raise ValueError(f"depth image {self.width}x{self.height} exceeds the model's offscreen buffer {buf_w}x{buf_h}")
        # near/far are fractions of the model extent in MuJoCo: make them metres.
        model.stat.extent = 1.0
        model.vis.map.znear = float(near_m)
        model.vis.map.zfar = float(far_m)
        self.near_m, self.far_m = float(near_m), float(far_m)
        self.fov_y_deg = float(model.cam_fovy[self.cam_id])
        self._gl = _gl_context(self.width, self.height)
        if self._gl is not None:
            self._gl.make_current()
        self._con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150.value)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._con)
        self._con.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        # room for every geom and site of the model and MuJoCo's decorations (checked per frame)
        self._scene = mujoco.MjvScene(model=model, maxgeom=1000 + 2 * (model.ngeom + model.nsite))
        self._option = mujoco.MjvOption()
        self._rect = mujoco.MjrRect(0, 0, self.width, self.height)
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._cam.fixedcamid = self.cam_id
        self._raw = np.empty((self.height, self.width), dtype=np.float32)
        self._f64 = np.empty((self.height, self.width), dtype=np.float64)
        # mujoco.Renderer's reversed-z linearisation constants, in float32 as it computes them
        zfar, znear = np.float32(model.vis.map.zfar * model.stat.extent), np.float32(model.vis.map.znear * model.stat.extent)
        c_coef = -(zfar + znear) / (zfar - znear)
        d_coef = -(np.float32(2) * zfar * znear) / (zfar - znear)
        self._c, self._d = np.float32(-0.5) * c_coef - np.float32(0.5), np.float32(-0.5) * d_coef

    @property
    def K(self) -> np.ndarray:

        return intrinsics(self.width, self.height, self.fov_y_deg)

    def render(self, data, T_world_camera: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Noise-free depth (H,W) float32 metres, 0 where nothing is within the far plane.

        ``data`` must hold current kinematics (mj_forward or a step); the camera pose is
        written straight into ``data.cam_xpos``/``cam_xmat`` so no kinematics pass is needed.
        ``out``: an (H,W) float32 array the depth is written into (and returned), else a new one."""
        import mujoco

        if self._con is None:
            raise RuntimeError("DepthCamera.render called after close")
        pos, xmat = opencv_to_mujoco(T_world_camera)
        data.cam_xpos[self.cam_id] = pos
        data.cam_xmat[self.cam_id] = xmat.ravel()
        if self._gl is not None:
            self._gl.make_current()
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._con)  # cameras share the GL context
        mujoco.mjv_updateScene(self.model, data, self._option, None, self._cam, mujoco.mjtCatBit.mjCAT_ALL.value, self._scene)
        if self._scene.ngeom >= self._scene.maxgeom:
            raise RuntimeError(f"depth render: the scene holds more than {self._scene.maxgeom} geoms")
        flags = self._scene.flags
        before = flags.copy()
        flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = True  # as mujoco.Renderer's depth mode
        flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = True
        try:
            mujoco.mjr_render(self._rect, self._scene, self._con)
            mujoco.mjr_readPixels(None, self._raw, self._rect, self._con)
        finally:
            np.copyto(flags, before)
        f64 = self._f64
        np.copyto(f64, self._raw)
        f64 += self._c
        np.divide(self._d, f64, out=f64)
        depth = np.empty((self.height, self.width), dtype=np.float32) if out is None else out
        if depth.shape != (self.height, self.width) or depth.dtype != np.float32:
            raise ValueError(f"render: out must be ({self.height}, {self.width}) float32, got {depth.shape} {depth.dtype}")
        np.copyto(depth, f64[::-1] if self._gl is not None else f64, casting="same_kind")  # GL rows are bottom-up
        depth[depth >= self.far_m * 0.999] = 0.0
        return depth

    def close(self) -> None:
        if self._con is not None:
            if self._gl is not None:
                self._gl.make_current()
            self._con.free()
            self._con = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        with contextlib.suppress(Exception):  # interpreter shutdown: the GL library may be gone
            self.close()


@lru_cache(maxsize=1)
def _gauss_table() -> np.ndarray:
    """Standard normal quantiles at the 65536 uniform 16-bit levels (inverse CDF lookup)."""
    from scipy.special import ndtri

    return ndtri((np.arange(65536, dtype=np.float64) + 0.5) / 65536.0).astype(np.float32)


@lru_cache(maxsize=16)
def _shift_table(sigma_px: float) -> np.ndarray:
    """Pixel shifts round(N(0, sigma)) at the 256 uniform 8-bit levels (int32)."""
    from scipy.special import ndtri

    return np.rint(ndtri((np.arange(256) + 0.5) / 256.0) * sigma_px).astype(np.int32)


@lru_cache(maxsize=8)
def _lateral_plan(H: int, W: int, sigma_px: float) -> tuple:
    """What the lateral shifts of an (H,W) image need besides the random bytes: each pixel's flat
    index, the flat offset per (8-bit v level, 8-bit u level) split in two 256-entry tables, and
    the border pixels (within the largest shift of an edge) whose shifted index is clipped."""
    table = _shift_table(sigma_px)
    reach = int(np.abs(table).max())
    base = np.arange(H * W, dtype=np.int32)
    rows, cols = np.divmod(base, W)
    border = np.flatnonzero((rows < reach) | (rows >= H - reach) | (cols < reach) | (cols >= W - reach)).astype(np.int32)
    return base, table * np.int32(W), table, border, rows[border], cols[border]


def random_bytes(rng: np.random.Generator, n: int) -> np.ndarray:
    """``n`` random bytes (uint8), the very bytes ``rng.bytes(n)`` returns, leaving ``rng`` where
    that call leaves it. ``Generator.bytes`` draws full-range uint32 values, which PCG64 serves
    as the low then the high half of each 64-bit output; with no half buffered and ``n`` a
    multiple of 8 those are the little-endian bytes of ``n / 8`` raw outputs, read here in one
    call (about 19x faster for a 640x480 image's 1.8 MB). Any other case asks ``rng.bytes``."""
    bg = rng.bit_generator
    if n % 8 == 0 and type(bg) is np.random.PCG64 and sys.byteorder == "little" and not bg.state["has_uint32"]:
        return bg.random_raw(n // 8).view(np.uint8)
    return np.frombuffer(rng.bytes(n), dtype=np.uint8)


_SCRATCH = threading.local()  # per thread: (H, W) -> the noise's work arrays, reused frame after frame


def _scratch(H: int, W: int) -> tuple:
    """(pixel index int32, its second part int32, axial factor float32, normal deviates float32),
    each (H*W,), kept per thread and image size: fresh megabyte arrays each frame cost their
    page faults again (several times the arithmetic on some machines)."""
    cache = getattr(_SCRATCH, "arrays", None)
    if cache is None:
        cache = _SCRATCH.arrays = {}
    key = (int(H), int(W))
    if key not in cache:
        if len(cache) >= 4:
            cache.clear()
        n = H * W
        cache[key] = (np.empty(n, np.int32), np.empty(n, np.int32), np.empty(n, np.float32), np.empty(n, np.float32))
    return cache[key]


def add_depth_noise(
    depth: np.ndarray,
    rng: np.random.Generator,
    axial_m: float = 0.0012,
    lateral_px: float = 0.5,
    dropout: float = 0.01,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """Kinect-style noise on a depth image (H,W) float32 metres (0 = no return) -> new image.

    * lateral: every pixel takes the depth of a neighbour offset by round(N(0, lateral_px))
      pixels in u and v, which jitters depth edges as a structured-light sensor does;
    * axial: N(0, axial_m * z^2) added along the ray (``axial_m`` is the sigma at 1 m);
    * dropout: each pixel is lost (0) with probability ``dropout``.
    Random numbers come from one ``rng.bytes`` draw per image (:func:`random_bytes`), turned into normal deviates by
    inverse-CDF tables (8-bit for the pixel shifts, 16-bit for the axial noise): several times
    faster than per-pixel normal sampling. ``out``: an (H,W) float32 C-contiguous array, not
    ``depth`` itself, the noisy image is written into (and returned), else a new one."""
    depth = np.asarray(depth, dtype=np.float32)
    H, W = depth.shape
    if out is None:
        out = np.empty((H, W), dtype=np.float32)
    elif out.shape != (H, W) or out.dtype != np.float32 or not out.flags.c_contiguous or np.shares_memory(out, depth):
        raise ValueError(f"add_depth_noise: out must be a ({H}, {W}) float32 C-contiguous array apart from depth")
    flat = out.reshape(-1)  # a view
    idx, part, t, g = _scratch(H, W)
    raw = random_bytes(rng, 6 * H * W)
    shifts = np.frombuffer(raw, dtype=np.uint8, count=2 * H * W).reshape(2, H * W)
    levels = np.frombuffer(raw, dtype=np.uint16, offset=2 * H * W, count=2 * H * W).reshape(2, H * W)
    if lateral_px > 0:
        # pixel (v, u) reads (clip(v + dv), clip(u + du)): away from the edges no clipping is
        # needed and the flat index is the pixel's plus dv W + du (every index in range:
        # "clip" takes no copy and changes none)
        base, table_vw, table, border, brow, bcol = _lateral_plan(H, W, float(lateral_px))
        np.take(table_vw, shifts[1], out=idx, mode="clip")
        idx += np.take(table, shifts[0], out=part, mode="clip")
        idx += base
        vv = np.clip(brow + table[shifts[1, border]], 0, H - 1)
        uu = np.clip(bcol + table[shifts[0, border]], 0, W - 1)
        idx[border] = vv * W + uu
        np.take(depth.reshape(-1), idx, out=flat, mode="clip")
    else:
        np.copyto(out, depth)
    if axial_m > 0:
        # out + N * (axial z^2), evaluated as ((axial * z) * z) * N, as ever
        np.multiply(np.float32(axial_m), flat, out=t)
        t *= flat
        np.take(_gauss_table(), levels[0], out=g, mode="clip")
        g *= t
        flat += g
    if dropout > 0:
        np.copyto(flat, np.float32(0.0), where=levels[1] < np.uint16(min(65535, int(round(dropout * 65536)))))
    np.fmax(flat, 0.0, out=flat)  # no negative (or NaN) depths; 0 stays "no return"
    return out
