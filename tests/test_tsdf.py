"""TSDF fusion: a rendered sphere against its analytic signed distance, layout, kept volumes."""

import numpy as np
import pytest

import datagen  # noqa: F401
from datagen import geometry as geo
from datagen import mjcf
from datagen.config import VolumeConfig
from datagen.render import DepthCamera, camera_xml
from datagen.tsdf import TSDFVolume, fuse_frames, observed_cubes, surface_mesh, volume_origin

W, H = 320, 240
CENTRE, RADIUS = np.array([0.02, -0.01, 0.06]), 0.05


@pytest.fixture(scope="module")
def sphere_frames():
    """8 noise-free depth frames of a sphere on the floor, cameras as in the scenes stage."""
    import mujoco

    body = mjcf.floor(1.0) + f'<geom type="sphere" pos="{" ".join(map(str, CENTRE))}" size="{RADIUS}"/>' + camera_xml(42)
    model = mujoco.MjModel.from_xml_string(mjcf.world(body, offscreen=(W, H)))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    Ts = geo.sample_viewpoints(np.random.default_rng(0), 8, np.zeros(3), (0.5, 0.7), (0.0, 45.0), 0.67)
    with DepthCamera(model, W, H) as cam:
        depths = np.stack([cam.render(data, T) for T in Ts])
        K = cam.K
    return depths, K, Ts


def small_cfg(voxel=0.004, trunc=0.008):
    return VolumeConfig(size_m=[0.24, 0.24, 0.16], voxel_size_m=voxel, truncation_m=trunc)


@pytest.mark.parametrize("voxel,trunc", [(0.004, 0.008), (0.003, 0.005)])
def test_fused_sphere_matches_analytic_distance(sphere_frames, voxel, trunc):
    depths, K, Ts = sphere_frames
    vol = TSDFVolume.from_config(small_cfg(voxel, trunc), "cpu")
    for d, T in zip(depths, Ts, strict=False):
        vol.integrate(d, K, T)
    tsdf, weight = vol.tsdf, vol.weight
    P = vol.voxel_centres()
    sd_sphere = np.linalg.norm(P - CENTRE, axis=-1) - RADIUS
    normal_z = (P[..., 2] - CENTRE[2]) / np.linalg.norm(P - CENTRE, axis=-1)
    # voxels within a voxel of the sphere's upper cap (seen by every camera) ...
    cap = (np.abs(sd_sphere) < voxel) & (normal_z > 0.7)
    assert cap.sum() > 300 and weight[cap].min() > 0
    assert np.abs(tsdf[cap] * trunc - sd_sphere[cap]).max() < voxel
    # ... and of the floor away from the sphere's shadow
    floor = (np.abs(P[..., 2]) < voxel) & (np.linalg.norm(P[..., :2] - CENTRE[:2], axis=-1) > RADIUS + 3 * trunc)
    floor &= weight > 0
    assert floor.sum() > 1000
    assert np.abs(tsdf[floor] * trunc - P[..., 2][floor]).max() < voxel
    # the fused zero level of the whole observed sphere lies within a voxel of the sphere
    verts, faces, normals = surface_mesh(tsdf, weight, vol.origin, voxel)
    on_sphere = np.linalg.norm(verts - CENTRE, axis=1) < RADIUS + 3 * voxel
    on_sphere &= verts[:, 2] > 2 * voxel  # not the floor
    assert on_sphere.sum() > 300
    assert np.abs(np.linalg.norm(verts[on_sphere] - CENTRE, axis=1) - RADIUS).max() < voxel
    outward = (verts[on_sphere] - CENTRE) / np.linalg.norm(verts[on_sphere] - CENTRE, axis=1, keepdims=True)
    assert np.mean(np.sum(normals[on_sphere] * outward, axis=1)) > 0.9  # normals point to free space


def test_signs_and_unobserved(sphere_frames):
    depths, K, Ts = sphere_frames
    vol = TSDFVolume.from_config(small_cfg(), "cpu")
    for d, T in zip(depths, Ts, strict=False):
        vol.integrate(d, K, T)
    tsdf, weight = vol.tsdf, vol.weight
    P = vol.voxel_centres()
    sd = np.minimum(np.linalg.norm(P - CENTRE, axis=-1) - RADIUS, P[..., 2])
    assert np.all(tsdf[(sd > 0.03) & (weight > 0)] == 1.0)  # free space far from surfaces
    deep = sd < -0.02
    assert np.all(weight[deep] == 0) and np.all(tsdf[deep] == 1.0)  # never observed: weight 0, tsdf 1
    assert weight.max() <= len(depths) and tsdf.min() >= -1.0


def test_layout_slabs_and_device_agree(sphere_frames):
    """Slab size changes nothing; the index order is x, y, z with centres at origin + (ijk+.5) v."""
    depths, K, Ts = sphere_frames
    cfg = small_cfg()
    results = []
    for slab in (1, 8, cfg.shape[0]):
        vol = TSDFVolume(volume_origin(cfg), cfg.voxel_size_m, cfg.shape, cfg.truncation_m, "cpu", slab_voxels=slab)
        for d, T in zip(depths[:3], Ts[:3], strict=False):
            vol.integrate(d, K, T)
        results.append((vol.tsdf.copy(), vol.weight.copy()))
    for t, w in results[1:]:
        assert np.array_equal(t, results[0][0]) and np.array_equal(w, results[0][1])
    vol = TSDFVolume.from_config(cfg, "cpu")
    c = vol.voxel_centres()
    assert c.shape == cfg.shape + (3,)
    assert np.allclose(c[2, 5, 7], vol.origin + (np.array([2, 5, 7]) + 0.5) * cfg.voxel_size_m)


def test_compiled_fusion_matches_the_array_code(sphere_frames, monkeypatch):
    """The compiled CPU loop (datagen.kernels) fuses the very volume the torch passes do, bit for
    bit, over slabs culled, slabs in front of the camera and slabs partly too near it (a camera
    inside the volume), noisy frames with holes, weights past 2 (lerp's fused-multiply-add side)."""
    from datagen import kernels
    from datagen.render import add_depth_noise

    if not kernels.enabled():
        pytest.skip("numba is not installed")
    depths, K, Ts = sphere_frames
    cfg = small_cfg()
    rng = np.random.default_rng(5)
    frames = [(add_depth_noise(d, rng), T) for d, T in zip(depths, Ts, strict=False)]
    inside = geo.look_at(np.array([0.0, 0.0, 0.05]), CENTRE + [0.1, 0.0, 0.0])  # in the volume, looking out along x
    edge = geo.look_at(np.array([0.3, 0.2, 0.3]), np.array([0.12, 0.12, 0.0]))  # sees a corner only
    for T in (inside, edge):
        d = rng.uniform(0.02, 0.4, (H, W)).astype(np.float32)
        d[rng.random((H, W)) < 0.2] = 0.0
        frames.append((d, T))
    out, modes = [], set()
    for flag in ("0", "1"):
        monkeypatch.setenv("DATAGEN_KERNELS", flag)
        vol = TSDFVolume.from_config(cfg, "cpu")
        assert vol._kernel == (flag == "1")
        for d, T in frames:
            vol.integrate(d, K, T)
            M = K @ T[:3, :3].T
            near = max(1e-3, 1.01 * vol.truncation_m)
            ramps = [r.numpy() for r in vol._ramp]
            modes.update(vol._slab_modes(M, M @ (vol.origin - T[:3, 3]), ramps, near, W, H).tolist())
        out.append((vol.tsdf.copy(), vol.weight.copy()))
    assert modes == {0, 1, 2}  # every kind of slab was met
    assert out[0][1].max() > 2  # running averages past the lerp's exact half
    assert np.array_equal(out[0][1], out[1][1])
    assert np.array_equal(out[0][0], out[1][0])


@pytest.mark.skipif(not __import__("torch").cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu(sphere_frames):
    depths, K, Ts = sphere_frames
    out = []
    for dev in ("cpu", "cuda"):
        vol = TSDFVolume.from_config(small_cfg(), dev)
        for d, T in zip(depths, Ts, strict=False):
            vol.integrate(d, K, T)
        out.append(vol.snapshot())
    assert np.abs(out[0][0].astype(np.float32) - out[1][0].astype(np.float32)).max() < 2e-3
    assert np.array_equal(out[0][1], out[1][1])


def test_paper_volume_geometry():
    cfg = VolumeConfig(voxel_size_m=0.003, truncation_m=0.005)
    assert cfg.shape == (128, 128, 96)
    assert np.allclose(volume_origin(cfg), [-0.192, -0.192, -0.006])


def test_fuse_frames_keeps_volumes_after_counts(sphere_frames):
    depths, K, Ts = sphere_frames
    vol = TSDFVolume.from_config(small_cfg(), "cpu")
    tsdf, weight, frames = fuse_frames(vol, depths[:5], K, Ts[:5], [2, 4, 11])
    assert frames.tolist() == [2, 4] and frames.dtype == np.int16
    assert tsdf.dtype == np.float16 and weight.dtype == np.uint8 and tsdf.shape == (2,) + small_cfg().shape
    again = TSDFVolume.from_config(small_cfg(), "cpu")
    for d, T in zip(depths[:2], Ts[:2], strict=False):
        again.integrate(d, K, T)
    t2, w2 = again.snapshot()
    assert np.array_equal(tsdf[0], t2) and np.array_equal(weight[0], w2)
    assert weight[0].max() == 2 and weight[1].max() == 4
    # none of the counts reached: the volume after every frame
    _, _, frames = fuse_frames(vol, depths[:3], K, Ts[:3], [6, 11])
    assert frames.tolist() == [3]


def test_empty_frame_changes_nothing():
    vol = TSDFVolume.from_config(small_cfg(), "cpu")
    vol.integrate(np.zeros((H, W), np.float32), geo.intrinsics(W, H, 42), geo.look_at(np.array([0, 0, 0.6]), np.zeros(3)))
    assert float(vol.weight.sum()) == 0 and float(vol.tsdf.min()) == 1.0


def test_sample_with_weight_is_trilinear_and_observed_needs_weight():
    cfg = small_cfg()
    origin = volume_origin(cfg)
    c = TSDFVolume.from_config(cfg, "cpu").voxel_centres()
    field = (0.3 * c[..., 0] - 0.2 * c[..., 1] + 0.5 * c[..., 2]).astype(np.float32)  # linear: exact
    weight = np.ones(cfg.shape, np.uint8)
    vol = TSDFVolume.from_arrays(field, origin, cfg.voxel_size_m, cfg.truncation_m, weight=weight)
    pts = np.random.default_rng(0).uniform(origin + 0.01, origin + np.array(cfg.size_m) - 0.01, size=(200, 3))
    val, w = vol.sample_with_weight(pts)
    assert np.allclose(val, pts @ [0.3, -0.2, 0.5], atol=1e-6) and np.all(w == 1)
    val, w = vol.sample_with_weight(np.array([[5.0, 0, 0]]))
    assert val[0] == 1.0 and w[0] == 0  # outside
    weight[:, :, : cfg.shape[2] // 2] = 0
    zero = TSDFVolume.from_arrays(np.zeros(cfg.shape, np.float32), origin, cfg.voxel_size_m, cfg.truncation_m, weight=weight)
    low, high = np.array([[0.0, 0.0, 0.02]]), np.array([[0.0, 0.0, 0.12]])
    assert not zero.pairs_observed(low, high, 0.5)[0]
    assert zero.pairs_observed(high, high, 0.5)[0]


def _trilinear_reference(tsdf, weight, origin, voxel, pts):
    """Point by point (no vectorisation): the float64 trilinear value and the smallest of the 8
    corner weights, 1 and 0 outside the cell grid."""
    vals, ws = [], []
    for p in pts:
        f = (p - origin) / voxel - 0.5
        i = np.floor(f).astype(int)
        if np.any(i < 0) or np.any(i + 1 >= tsdf.shape):
            vals.append(1.0), ws.append(0.0)
            continue
        t = f - i
        v, w = 0.0, np.inf
        for dx in (0, 1):
            for dy in (0, 1):
                for dz in (0, 1):
                    c = (t[0] if dx else 1 - t[0]) * (t[1] if dy else 1 - t[1]) * (t[2] if dz else 1 - t[2])
                    v += c * float(tsdf[i[0] + dx, i[1] + dy, i[2] + dz])
                    w = min(w, float(weight[i[0] + dx, i[1] + dy, i[2] + dz]))
        vals.append(v), ws.append(w)
    return np.asarray(vals), np.asarray(ws)


def test_one_volume_class_fuses_and_reads_the_stored_arrays_alike(sphere_frames):
    """The scene stage reads the stored (float16, uint8) volume, the eval loop a copy of the live
    one: both reads of one class, each matching a point-by-point reference."""
    depths, K, Ts = sphere_frames
    cfg = small_cfg()
    vol = TSDFVolume.from_config(cfg, "cpu")
    for d, T in zip(depths[:3], Ts[:3], strict=False):
        vol.integrate(d, K, T)
    t16, w8 = vol.snapshot()
    stored = TSDFVolume.from_arrays(t16, vol.origin, vol.voxel_size_m, vol.truncation_m, weight=w8)
    rng = np.random.default_rng(1)
    pts = vol.origin + rng.uniform(-0.01, np.array(cfg.size_m) + 0.01, size=(300, 3))
    val, w = stored.sample_with_weight(pts)
    ref_v, ref_w = _trilinear_reference(t16, w8, vol.origin, vol.voxel_size_m, pts)
    assert np.allclose(val, ref_v, atol=1e-6) and np.array_equal(w, ref_w.astype(np.float32))
    # the live volume's copy: what fusion holds, read by grid_sample (unobserved = -1)
    live = vol.copy(floor_z=0.0)
    assert np.array_equal(live.tsdf, vol.tsdf) and live.tsdf is not vol.tsdf and live.floor_z == 0.0
    eff = np.where(vol.weight > 0, vol.tsdf, -1.0)
    inner = np.all(
        (pts > vol.origin + 0.5 * vol.voxel_size_m) & (pts < vol.origin + (np.array(cfg.shape) - 0.5) * vol.voxel_size_m), axis=1
    )
    s, inside = live.sample(pts[inner])
    ref_s, _ = _trilinear_reference(eff, np.ones(cfg.shape), vol.origin, vol.voxel_size_m, pts[inner])
    assert inside.all() and np.allclose(s, ref_s, atol=1e-5)
    # fusing more frames changes the live volume, not the copy; a stored volume is read-only
    vol.integrate(depths[3], K, Ts[3])
    assert not np.array_equal(live.weight, vol.weight)
    with pytest.raises(ValueError, match="read-only"):
        stored.integrate(depths[0], K, Ts[0])


def test_observed_cubes_erodes():
    w = np.zeros((6, 6, 6), np.uint8)
    w[1:5, 1:5, 1:5] = 1
    m = observed_cubes(w)
    assert m.sum() == 8 and m[2:4, 2:4, 2:4].all()


def test_unseen_space_far_from_seen_surfaces_counts_as_free_only_when_asked():
    """``unseen_free_beyond_m`` (eval.unobserved=far_free): unseen voxels farther than the margin
    from every seen occupied voxel, above the floor, are free for the free-space tests; nearer
    ones and those below the floor stay occupied; without it every unseen voxel is occupied and
    seen voxels read their TSDF either way."""
    from datagen.tsdf import TSDFVolume

    v = 0.01
    tsdf = np.ones((30, 10, 20), np.float32)
    weight = np.ones_like(tsdf)
    tsdf[:, :, :2] = -0.5  # a seen occupied floor slab, z < 2 cm
    tsdf[10:12, :, 2:8] = -0.5  # a seen occupied wall at x = 10-12 cm
    weight[14:, :, 2:] = 0.0  # unseen beyond x = 14 cm
    origin = np.zeros(3)
    plain = TSDFVolume.from_arrays(tsdf, origin, v, 0.03, weight=weight, floor_z=0.02)
    lever = plain.copy(unseen_free_beyond_m=0.035)
    assert lever.unseen_free_beyond_m == 0.035 and plain.unseen_free_beyond_m is None
    y = 0.055
    near = np.array([[0.145, y, 0.055]])  # unseen, 2.5 cm from the wall's seen voxels
    far = np.array([[0.255, y, 0.155]])  # unseen, far from every seen occupied voxel
    seen_free, seen_wall = np.array([[0.055, y, 0.105]]), np.array([[0.105, y, 0.045]])
    assert not plain.free(near)[0] and not plain.free(far)[0]
    assert not lever.free(near)[0] and lever.free(far)[0]
    assert plain.free(seen_free)[0] and lever.free(seen_free)[0] and not lever.free(seen_wall)[0]
    # unseen below the floor stays occupied whatever its distance
    deep = tsdf.copy()
    deep[:, :, :2] = 1.0
    w2 = weight.copy()
    w2[:, :, :2] = 0.0
    low = TSDFVolume.from_arrays(deep, origin, v, 0.03, weight=w2, floor_z=0.05, unseen_free_beyond_m=0.001)
    assert not low.free(np.array([[0.255, y, 0.035]]))[0] and low.free(np.array([[0.255, y, 0.155]]))[0]
