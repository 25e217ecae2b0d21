"""Depth rendering: the OpenCV -> MuJoCo camera convention, depth values, the noise model."""

import numpy as np
import pytest

import datagen  # noqa: F401  (MUJOCO_GL before mujoco)
from datagen import geometry as geo
from datagen import mjcf
from datagen.render import CV_TO_MJ, DepthCamera, add_depth_noise, camera_xml, check_intrinsics, opencv_to_mujoco

W, H, FOV = 320, 240, 42.0
BOX_CENTRE = np.array([0.05, -0.03, 0.02])  # off-centre so a mirrored image would be caught
BOX_HALF = 0.02


@pytest.fixture(scope="module")
def box_world():
    import mujoco

    body = (
        mjcf.floor(1.0) + f'<geom type="box" pos="{BOX_CENTRE[0]} {BOX_CENTRE[1]} {BOX_CENTRE[2]}" '
        f'size="{BOX_HALF} {BOX_HALF} {BOX_HALF}"/>' + camera_xml(FOV)
    )
    model = mujoco.MjModel.from_xml_string(mjcf.world(body, offscreen=(W, H)))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    cam = DepthCamera(model, W, H, near_m=0.1, far_m=2.0)
    yield model, data, cam
    cam.close()


def backproject(depth, K, T_world_camera):
    """World points (P,3) of every pixel with a return (pixel centres at u + 0.5, v + 0.5)."""
    v, u = np.nonzero(depth > 0)
    z = depth[v, u].astype(np.float64)
    pc = np.stack([(u + 0.5 - K[0, 2]) / K[0, 0] * z, (v + 0.5 - K[1, 2]) / K[1, 1] * z, z], -1)
    return geo.transform_points(T_world_camera, pc)


def scene_distance(p):
    """Distance of world points to the union of the floor plane z = 0 and the box surface."""
    q = np.abs(p - BOX_CENTRE) - BOX_HALF
    box = np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0)
    return np.minimum(np.abs(p[:, 2]), np.abs(box))


def test_opencv_to_mujoco_axes():
    T = geo.look_at(np.array([0.1, 0.2, 0.7]), np.array([0.0, 0.0, 0.0]))
    pos, R = opencv_to_mujoco(T)
    assert np.allclose(pos, [0.1, 0.2, 0.7])
    # MuJoCo looks along its -z and has +y up: -z_mj is the OpenCV forward axis, +y_mj is -y_cv (up)
    assert np.allclose(-R[:, 2], T[:3, 2])
    assert np.allclose(R[:, 1], -T[:3, 1])
    assert np.allclose(R[:, 0], T[:3, 0])
    assert np.isclose(np.linalg.det(R), 1.0)
    assert np.allclose(CV_TO_MJ @ CV_TO_MJ, np.eye(3))


def test_depth_straight_down_matches_analytic(box_world):
    _, data, cam = box_world
    height = 0.67
    T = geo.look_at(np.array([0.0, 0.0, height]), np.zeros(3))
    depth = cam.render(data, T)
    K = cam.K
    # the box top's centre projects where K and T say, at the analytic depth
    top = BOX_CENTRE + [0, 0, BOX_HALF]
    pc = geo.transform_points(geo.invert(T), top[None])[0]
    u, v = K[0, 0] * pc[0] / pc[2] + K[0, 2], K[1, 1] * pc[1] / pc[2] + K[1, 2]
    assert depth[int(v), int(u)] == pytest.approx(height - top[2], abs=1e-4)
    # the mirrored position (a flipped image would put the box there) shows the floor
    um, vm = 2 * K[0, 2] - u, 2 * K[1, 2] - v
    assert depth[int(vm), int(um)] == pytest.approx(height, abs=1e-4)
    # image-up is world +y for a straight-down camera (geometry.look_at): the box at y < 0 is low
    assert v > K[1, 2] and u > K[0, 2]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_backprojected_pixels_lie_on_the_scene(box_world, seed):
    """Every pixel of tilted cameras, lifted with K and T_world_camera, lands on the floor or box."""
    _, data, cam = box_world
    Ts = geo.sample_viewpoints(np.random.default_rng(seed), 3, np.zeros(3), (0.5, 0.7), (20.0, 45.0), None)
    for T in Ts:
        depth = cam.render(data, T)
        assert (depth > 0).mean() > 0.5
        pts = backproject(depth, cam.K, T)
        assert scene_distance(pts).max() < 1e-4
        on_box = scene_distance(pts) < np.abs(pts[:, 2]) - 1e-4  # nearer the box than the floor
        assert on_box.sum() > 50


def test_no_return_is_zero(box_world):
    _, data, cam = box_world
    T = geo.look_at(np.array([0.0, 0.0, 0.3]), np.array([0.0, 0.0, 1.0]))  # looking up at the sky
    assert np.all(cam.render(data, T) == 0)


def test_intrinsics_check():
    K = geo.intrinsics(W, H, FOV)
    check_intrinsics(K, W, H, FOV)
    bad = K.copy()
    bad[0, 2] += 3
    with pytest.raises(ValueError, match="pinhole"):
        check_intrinsics(bad, W, H, FOV)


def test_missing_camera_is_a_clear_error():
    import mujoco

    model = mujoco.MjModel.from_xml_string(mjcf.world(mjcf.floor(1.0), offscreen=(W, H)))
    with pytest.raises(ValueError, match="camera_xml"):
        DepthCamera(model, W, H)


def test_noise_axial_grows_with_depth_squared():
    rng = np.random.default_rng(0)
    for z in (0.5, 1.0, 1.5):
        depth = np.full((240, 320), z, np.float32)
        noisy = add_depth_noise(depth, rng, axial_m=0.002, lateral_px=0.0, dropout=0.0)
        assert noisy.std() == pytest.approx(0.002 * z * z, rel=0.05)
        assert abs(noisy.mean() - z) < 1e-4


def test_noise_dropout_lateral_and_determinism():
    rng = np.random.default_rng(1)
    depth = np.tile(np.linspace(0.5, 1.0, 320, dtype=np.float32), (240, 1))
    depth[:, :10] = 0.0
    noisy = add_depth_noise(depth, rng, axial_m=0.0, lateral_px=0.7, dropout=0.05)
    lost = noisy == 0
    assert 0.04 < lost[:, 20:].mean() < 0.06
    # lateral shifts take the value of a nearby column (the image varies along u only)
    col_step = depth[0, 11] - depth[0, 10]
    shift = np.abs(noisy - depth)[:, 20:-20][~lost[:, 20:-20]] / col_step
    assert np.allclose(shift, np.round(shift), atol=1e-2) and shift.max() <= 5 and (shift > 0.5).mean() > 0.2
    again = add_depth_noise(depth, np.random.default_rng(1), axial_m=0.0, lateral_px=0.7, dropout=0.05)
    assert again.tobytes() == noisy.tobytes()
    assert np.all(add_depth_noise(np.zeros((8, 8), np.float32), rng) == 0)


def test_depth_is_mujoco_renderers_bit_for_bit_with_cameras_sharing_the_gl_context(box_world):
    """The camera's own read-back and linearisation give exactly what mujoco.Renderer's depth
    mode gives (then the far plane as no return), also with two cameras on two models alive at
    once in the process's one GL context, rendered in turn."""
    import mujoco

    model, data, cam = box_world
    body = mjcf.floor(1.0) + '<geom type="sphere" pos="0.02 0.04 0.03" size="0.03"/>' + camera_xml(FOV)
    model2 = mujoco.MjModel.from_xml_string(mjcf.world(body, offscreen=(W, H)))
    data2 = mujoco.MjData(model2)
    mujoco.mj_forward(model2, data2)
    rng = np.random.default_rng(4)
    poses = geo.sample_viewpoints(rng, 4, [0.0, 0.0, 0.0], (0.4, 0.7), (0.0, 60.0), 0.6)
    with DepthCamera(model2, W, H, near_m=0.1, far_m=2.0) as cam2:
        ours = [(cam.render(data, T), cam2.render(data2, T)) for T in poses]
    for m, d, k in ((model, data, 0), (model2, data2, 1)):
        cid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "datagen_depth")
        view = mujoco.MjvCamera()
        view.type, view.fixedcamid = mujoco.mjtCamera.mjCAMERA_FIXED, cid
        with mujoco.Renderer(m, height=H, width=W) as r:
            r.enable_depth_rendering()
            for f, T in enumerate(poses):
                pos, xmat = opencv_to_mujoco(T)
                d.cam_xpos[cid], d.cam_xmat[cid] = pos, xmat.ravel()
                r.update_scene(d, camera=view)
                ref = r.render().copy()
                ref[ref >= 2.0 * 0.999] = 0.0
                assert ref.dtype == ours[f][k].dtype == np.float32
                assert (ref > 0).mean() > 0.5
                np.testing.assert_array_equal(ours[f][k], ref)
    for box_view, sphere_view in ours:  # the two cameras saw their own models
        assert (box_view != sphere_view).sum() > 100
    with pytest.raises(RuntimeError, match="after close"):
        cam2.render(data2, poses[0])


def _noise_reference(depth, rng, axial_m, lateral_px, dropout):
    """The noise model written plainly: every pixel's shifted neighbour clipped at the edges."""
    from scipy.special import ndtri

    H, W = depth.shape
    raw = rng.bytes(6 * H * W)
    shifts = np.frombuffer(raw, dtype=np.uint8, count=2 * H * W).reshape(2, H, W)
    levels = np.frombuffer(raw, dtype=np.uint16, offset=2 * H * W, count=2 * H * W).reshape(2, H, W)
    out = depth.copy()
    if lateral_px > 0:
        table = np.rint(ndtri((np.arange(256) + 0.5) / 256.0) * lateral_px).astype(np.int32)
        vv = np.clip(np.arange(H)[:, None] + table[shifts[1]], 0, H - 1)
        uu = np.clip(np.arange(W)[None, :] + table[shifts[0]], 0, W - 1)
        out = depth[vv, uu]
    if axial_m > 0:
        gauss = ndtri((np.arange(65536, dtype=np.float64) + 0.5) / 65536.0).astype(np.float32)
        out = out + gauss[levels[0]] * (np.float32(axial_m) * out * out)
    if dropout > 0:
        out[levels[1] < np.uint16(min(65535, int(round(dropout * 65536))))] = 0.0
    return np.fmax(out, 0.0)


@pytest.mark.parametrize("shape", [(48, 64), (5, 7)])
@pytest.mark.parametrize("params", [(0.0012, 0.5, 0.01), (0.003, 1.5, 0.2), (0.0, 0.5, 0.0), (0.002, 0.0, 0.05)])
def test_noise_is_the_plain_models_bytes(shape, params):
    """The lateral shifts unclipped away from the edges give the same bytes as clipping every
    pixel (shifts of up to several pixels, images smaller than the shift reach included)."""
    rng = np.random.default_rng(2)
    depth = rng.uniform(0.3, 1.5, shape).astype(np.float32)
    depth[rng.random(shape) < 0.1] = 0.0
    got = add_depth_noise(depth, np.random.default_rng(9), *params)
    ref = _noise_reference(depth, np.random.default_rng(9), *params)
    assert got.dtype == ref.dtype == np.float32 and got.shape == shape
    assert got.tobytes() == ref.tobytes()
    assert (got != depth).mean() > 0.3


def test_frames_written_in_place_are_the_fresh_frames(box_world):
    """Depth rendered into a given array and noise written into another (the scenes stage's
    frames, no new image per frame; the noise's work arrays kept per image size) are the images
    a fresh call returns, whatever size was noised in between; a target that is the input, or
    of another shape or type, is refused."""
    model, data, cam = box_world
    T = geo.sample_viewpoints(np.random.default_rng(5), 1, [0.0, 0.0, 0.0], (0.5, 0.6), (10.0, 40.0), 0.6)[0]
    fresh = cam.render(data, T)
    buf = np.full((H, W), 7.0, np.float32)
    assert cam.render(data, T, out=buf) is buf and buf.tobytes() == fresh.tobytes()
    want = add_depth_noise(fresh, np.random.default_rng(3))
    add_depth_noise(np.ones((5, 7), np.float32), np.random.default_rng(0))  # another size between
    into = np.empty((H, W), np.float32)
    assert add_depth_noise(buf, np.random.default_rng(3), out=into) is into and into.tobytes() == want.tobytes()
    assert add_depth_noise(fresh, np.random.default_rng(3)).tobytes() == want.tobytes()
    for bad in (buf, np.empty((H, W + 1), np.float32), np.empty((H, W), np.float64), np.empty((W, H), np.float32).T):
        with pytest.raises(ValueError, match="out must be"):
            add_depth_noise(buf, np.random.default_rng(3), out=bad)
    with pytest.raises(ValueError, match="out must be"):
        cam.render(data, T, out=np.empty((H, W), np.float64))


def test_random_bytes_are_generator_bytes_and_leave_the_generator_where_bytes_does():
    """The noise's raw draw gives ``Generator.bytes``' very bytes on every path (a fresh PCG64, one
    with half a 64-bit output buffered, a length not a multiple of 8, another bit generator) and
    the draws after it are the same."""
    from datagen.render import random_bytes

    def pair(make, n, before=None):
        a, b = make(), make()
        if before:
            before(a), before(b)
        got, want = random_bytes(a, n), np.frombuffer(b.bytes(n), np.uint8)
        assert got.dtype == np.uint8 and got.tobytes() == want.tobytes()
        assert (
            a.random(5).tolist() == b.random(5).tolist()
            and a.integers(0, 2**32, 3, dtype=np.uint32).tolist() == b.integers(0, 2**32, 3, dtype=np.uint32).tolist()
        )

    pcg = lambda: np.random.default_rng(11)  # noqa: E731
    for n in (8, 6 * 48 * 64, 6 * 480 * 640):
        pair(pcg, n)
        pair(pcg, n, before=lambda g: g.integers(0, 10, dtype=np.uint32))  # half an output buffered
    pair(pcg, 210)
    pair(lambda: np.random.Generator(np.random.MT19937(3)), 6 * 48 * 64)


_DEPTH_DIGEST = """
import hashlib, sys
import numpy as np
import datagen
from datagen import geometry as geo, mjcf
from datagen.render import DepthCamera, camera_xml
import mujoco
body = mjcf.floor(1.0) + ''.join(
    f'<geom type="{t}" pos="{x} {y} 0.03" size="0.03 0.02 0.025"/>'
    for t, x, y in (("box", 0.05, -0.03), ("sphere", -0.04, 0.02), ("capsule", 0.0, 0.06), ("ellipsoid", -0.06, -0.05))
) + camera_xml(42.0)
model = mujoco.MjModel.from_xml_string(mjcf.world(body, offscreen=(320, 240)))
data = mujoco.MjData(model)
mujoco.mj_forward(model, data)
poses = geo.sample_viewpoints(np.random.default_rng(2), 6, [0.0, 0.0, 0.0], (0.4, 0.7), (0.0, 60.0), 0.6)
h = hashlib.sha256()
with DepthCamera(model, 320, 240) as cam:
    for T in poses:
        d = cam.render(data, T)
        assert (d > 0).mean() > 0.5
        h.update(d.tobytes())
print(h.hexdigest())
"""


def test_depth_is_the_same_with_the_software_rasteriser_in_the_calling_thread(tmp_path):
    """Workers run Mesa's software rasteriser without its thread pool (``LP_NUM_THREADS=0`` in
    the workers' environment): the depth frames are byte for byte those of its default pool of
    threads (a GPU's EGL driver ignores the variable, and the frames agree there too)."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    from datagen.runtime import SINGLE_THREAD_ENV

    assert SINGLE_THREAD_ENV["LP_NUM_THREADS"] == "0"
    root = Path(__file__).resolve().parents[1]
    digests = []
    for threads in ("0", "4"):
        env = {**os.environ, "LP_NUM_THREADS": threads, "PYTHONPATH": str(root), "HOME": str(tmp_path)}
        out = subprocess.run([sys.executable, "-c", _DEPTH_DIGEST], cwd=tmp_path, env=env, capture_output=True, text=True)
        assert out.returncode == 0, out.stderr[-2000:]
        digests.append(out.stdout.strip())
    assert len(digests[0]) == 64 and digests[0] == digests[1]
