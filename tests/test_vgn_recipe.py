"""VGN as its authors built it: its grasp frame on our hand (a box between the pads), its grid
(0.30 m, 40^3, 4-voxel truncation, Open3D's values), its camera extrinsics."""

from __future__ import annotations

import numpy as np
import pytest

from datagen import geometry as geo
from datagen import vgngrid as vg
from datagen.gripper import Gripper, collision_meshes


def vgn_frame(point, normal, yaw=0.0):
    """VGN's evaluate_grasp_point frame: z = -normal, x from the world x (y where parallel), the
    unnormalised axes through scipy's ``Rotation.from_matrix`` as VGN's code does, then yaw."""
    from scipy.spatial.transform import Rotation

    z = -np.asarray(normal, dtype=np.float64)
    x = np.array([1.0, 0.0, 0.0])
    if np.isclose(abs(x @ z), 1.0, 1e-4):
        x = np.array([0.0, 1.0, 0.0])
    y = np.cross(z, x)
    x = np.cross(y, z)
    R0 = Rotation.from_matrix(np.vstack((x, y, z)).T).as_matrix()
    R = R0 @ geo.quat_to_mat(geo.quat_about_axis(2, yaw))
    return geo.make_transform(R, np.asarray(point, dtype=np.float64))


def hand_vertices(T_grasp, width):
    """World vertices of the palm and of both fingers of our hand at grasp frame T, opening width."""
    g = Gripper()
    hand, finger = collision_meshes(g)
    T_hand = g.hand_poses(T_grasp)
    left, right = g.finger_transforms(width)
    palm = geo.transform_points(T_hand, hand.vertices)
    fingers = np.vstack(
        [geo.transform_points(T_hand @ left, finger.vertices), geo.transform_points(T_hand @ right, finger.vertices)]
    )
    return palm, fingers


@pytest.mark.parametrize("depth_fraction", [0.1, 0.4, 0.8])
def test_a_vgn_grasp_on_a_box_puts_the_box_between_our_pads_at_the_depth_vgn_means(depth_fraction):
    # a box 4 cm (x) by 5 cm (y) by 6 cm tall on the floor; VGN grasps its top face from above,
    # its origin (the finger root) d above the top: the pads reach finger_depth - d below the top
    half = np.array([0.02, 0.025, 0.03])
    top = 2 * half[2]
    d = depth_fraction * vg.FINGER_DEPTH_M
    T_vgn = vgn_frame([0.0, 0.0, top + d], [0.0, 0.0, 1.0])
    assert np.allclose(T_vgn[:3, 1], [0, -1, 0])  # closing along the box's 5 cm side
    T = vg.vgn_to_grasp_frame(T_vgn)
    assert np.allclose(T[:3, :3], T_vgn[:3, :3])
    assert np.allclose(vg.grasp_frame_to_vgn(T), T_vgn)
    palm, fingers = hand_vertices(T, 0.08)
    # the palm stays above the box (VGN's origin is the finger root: our palm face is 1 mm in
    # front of it, so VGN's depth 0 is the palm on the surface)
    assert palm[:, 2].min() > top
    assert palm[:, 2].min() == pytest.approx(top + d - 0.001, abs=2e-4)
    # the pads reach (finger_depth - d) past the top face (our fingers 47 mm in front of VGN's
    # origin, VGN's 50 mm: within 3 mm)
    assert fingers[:, 2].min() == pytest.approx(top - (vg.FINGER_DEPTH_M - d), abs=0.003)
    # the box lies between the pads: their inner faces outside its sides along the closing axis
    y_in = np.abs(fingers[:, 1]).min()
    assert y_in > half[1]
    # our grasp centre (the fingertip centre, where the closing line runs) is inside the box when
    # the pads reach far enough, above it when VGN's depth leaves them short
    assert (T[2, 3] < top) == (d < Gripper().fingertip_depth_m - vg.TCP_IN_FLANGE_M)
    assert np.allclose(T[:2, 3], 0.0)


def test_a_negative_vgn_depth_puts_the_palm_into_the_box():
    top = 0.06
    T = vg.vgn_to_grasp_frame(vgn_frame([0.0, 0.0, top - 0.1 * vg.FINGER_DEPTH_M], [0.0, 0.0, 1.0]))
    palm, _ = hand_vertices(T, 0.08)
    assert palm[:, 2].min() < top  # VGN's depths below 0 are collisions, labelled failures


def test_the_workspace_is_vgns_cube_centred_on_the_tray_with_the_floor_at_its_table_height():
    g = vg.workspace_grid((0.0, 0.0), floor_z=0.0)
    assert g.resolution == 40 and g.size_m == pytest.approx(0.30) and g.voxel_size_m == pytest.approx(0.0075)
    assert np.allclose(g.origin, [-0.15, -0.15, -0.05])
    assert vg.WORKSPACE_SIZE_M == pytest.approx(6 * vg.FINGER_DEPTH_M)
    vol = vg.vgn_volume(g)
    assert vol.truncation_m == pytest.approx(4 * 0.0075) and vol.shape == (40, 40, 40)


def test_the_fused_grid_has_vgns_band_and_values():
    # a camera 0.5 m straight above a flat floor at z = 0: the band is 4 voxels (3 cm) each side
    g = vg.workspace_grid()
    H, W = 120, 160
    K = np.array([[100.0, 0, W / 2], [0, 100.0, H / 2], [0, 0, 1]])
    T_wc = geo.look_at([0.0, 0.0, 0.5], [0.0, 0.0, 0.0])
    grid = vg.fuse_grid(g, np.full((1, H, W), 0.5, np.float32), K, [T_wc])
    assert grid.shape == (40, 40, 40) and grid.dtype == np.float32
    zc = g.origin[2] + (np.arange(40) + 0.5) * g.voxel_size_m  # world heights of the voxel centres
    col = grid[20, 20]
    sdf = zc  # distance above the floor
    band = np.abs(sdf) < 0.98 * 0.03
    behind = sdf < -0.03  # occluded, never updated
    assert np.allclose(col[band], 0.5 * (sdf[band] / 0.03 + 1), atol=1e-4)
    assert (col[~band] == 0).all() and behind.any() and (col[behind] == 0).all()
    # 3.5 voxels above the floor is still in the band (the earlier 1.25-voxel band read it free)
    k = int(np.argmin(np.abs(zc - 3.5 * g.voxel_size_m)))
    assert 0.9 < col[k] < 1.0


def test_extrinsics_are_the_cube_to_camera_transform_and_invert():
    g = vg.workspace_grid((0.01, -0.02), 0.0)
    rng = np.random.default_rng(0)
    T = geo.sample_viewpoints(rng, 3, np.zeros(3), (0.5, 0.7), (10.0, 40.0), 0.7)
    e = vg.extrinsics_of(g, T)
    assert e.shape == (3, 7) and e.dtype == np.float32
    assert np.allclose(vg.cameras_of(g, e), T, atol=1e-5)
    # the camera centre in the cube's frame is -R^T t of the extrinsic
    from scipy.spatial.transform import Rotation

    R = Rotation.from_quat(e[0, :4].astype(np.float64)).as_matrix()
    assert np.allclose(-R.T @ e[0, 4:], T[0, :3, 3] - np.asarray(g.origin), atol=1e-5)


# ----------------------------------------------------------------------------- detection
def box_depth(half, cam_height=0.5, H=240, W=320, f=300.0):
    """K and the depth image of a camera ``cam_height`` above the floor looking straight down at a
    box of half extents ``half`` standing on the floor at the origin (its top face seen)."""
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]])
    T_wc = geo.look_at([0.0, 0.0, cam_height], [0.0, 0.0, 0.0])
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    rays = np.stack([(u - W / 2) / f, (v - H / 2) / f, np.ones_like(u)], -1) @ T_wc[:3, :3].T  # world directions
    z_top = cam_height - 2 * half[2]
    hit = rays * (z_top / -rays[..., 2:3])  # where each ray meets the top face's plane
    on_top = (np.abs(hit[..., 0]) < half[0]) & (np.abs(hit[..., 1]) < half[1])
    depth = np.where(on_top, z_top, cam_height).astype(np.float32)
    return K, T_wc, depth


def vgn_index(p) -> np.ndarray:
    """The voxel of VGN's workspace cube holding world point p."""
    g = vg.workspace_grid()
    return np.round((np.asarray(p) - np.asarray(g.origin)) / g.voxel_size_m).astype(int)


def top_down_outputs(half, blobs) -> tuple:
    """VGN's outputs (quality, quaternions, widths in voxels) over its 40^3 cube: quality 0.01
    but for 5^3 blobs (smooth enough to survive the Gaussian) of the given (point, value), every
    voxel's orientation a top-down grasp, every width the box's 2 half[1] side."""
    from scipy.spatial.transform import Rotation

    q = np.full((40, 40, 40), 0.01)
    for p, value in blobs:
        i, j, k = vgn_index(p)
        q[i - 2 : i + 3, j - 2 : j + 3, k - 2 : k + 3] = value
    R = vgn_frame(np.zeros(3), [0.0, 0.0, 1.0])[:3, :3]
    quat = np.broadcast_to(Rotation.from_matrix(R).as_quat(), (40, 40, 40, 4)).copy()
    width = np.full((40, 40, 40), 2 * half[1] / vg.workspace_grid().voxel_size_m)
    return q, quat, width


def test_vgn_detection_smooths_masks_thresholds_at_09_and_opens_fully():
    import torch

    from tests.test_detector import box_sdf, floor_sdf, scene
    from tests.test_vgn import FixedOutputs
    from training.vgn import VGNDetector, VGNParams

    half = np.array([0.02, 0.025, 0.03])
    top = 2 * half[2]
    K, T_wc, depth = box_depth(half)
    params = VGNParams(encoding="vgn", grid_voxel_size_m=0.0075)
    g = vg.workspace_grid()
    vs = g.voxel_size_m
    # VGN's output: a blob of quality 0.99 at a VGN origin 2 cm above the box top (a top-down
    # grasp closing along the box's 5 cm side), a blob of 0.99 deep under the floor (masked:
    # VGN's mask is the free side of the band and two voxels around it), one of 0.85 above the
    # floor beside the box (below VGN's 0.9)
    target = np.array([0.0, 0.0, top + 0.02])
    q, quat, width = top_down_outputs(half, [(target, 0.99), ([0.08, 0.08, -0.035], 0.99), ([-0.08, 0.06, 0.02], 0.85)])
    index = vgn_index
    det = VGNDetector(FixedOutputs(params, q, quat, width))
    assert det.min_quality == pytest.approx(0.5)  # the class default; kind_detector gives VGN's 0.9
    det = VGNDetector(FixedOutputs(params, q, quat, width), min_quality=vg.QUALITY_THRESHOLD, nms_voxels=vg.MAX_FILTER_VOXELS)
    with pytest.raises(ValueError, match="integrate"):
        det.detect(scene(floor_sdf, box_sdf([0, 0, half[2]], half)))
    det.reset()
    det.integrate(depth, K, T_wc)
    grid = det.vgn_grid_values()
    assert grid[tuple(index([0.0, 0.0, top + 0.01]))] > 0.5  # free side of the band above the top
    assert grid[tuple(index([0.0, 0.0, top - 0.045]))] == 0  # the box's interior beyond the band
    vol = scene(floor_sdf, box_sdf([0, 0, half[2]], half))
    out = det.detect(vol)
    assert out.stats["candidates"] == 1, out.stats
    assert len(out) == 1
    # VGN puts the grasp at index x voxel; converted to our frame: the fingertip centre 3.84 cm
    # further along the approach, inside the box between the pads
    T = out.T_world_grasp[0]
    vgn_origin = np.asarray(g.origin) + index(target) * vs
    assert np.allclose(vg.grasp_frame_to_vgn(T)[:3, 3], vgn_origin, atol=1e-9)
    assert T[2, 2] < -0.99 and abs(T[1, 1]) > 0.99
    assert 0 < T[2, 3] < top
    assert out.width_m[0] == pytest.approx(0.08)  # opened fully
    assert out.score[0] >= 0.9
    with torch.no_grad():
        det.reset()
    with pytest.raises(ValueError, match="integrate"):
        det.detect(vol)


def test_vgn_raw_is_vgns_own_choice_a_seeded_random_candidate_none_screened():
    """vgn_raw: every candidate above 0.9 in a random order seeded per detection (VGN's own
    code executes the first of a random permutation), the one whose fingers would go through
    the floor kept; vgn, on the same outputs, screens that one out."""
    from tests.test_detector import box_sdf, floor_sdf, scene
    from tests.test_vgn import FixedOutputs
    from training.vgn import VGNDetector, VGNParams

    half = np.array([0.02, 0.025, 0.03])
    K, T_wc, depth = box_depth(half)
    params = VGNParams(encoding="vgn", grid_voxel_size_m=0.0075)
    free, through_floor = np.array([0.0, 0.0, 2 * half[2] + 0.02]), np.array([0.07, -0.07, 0.02])
    # the second: top-down, its fingertips 3.84 cm lower, under the floor
    q, quat, width = top_down_outputs(half, [(free, 0.99), (through_floor, 0.98)])
    g, index = vg.workspace_grid(), vgn_index
    vs = g.voxel_size_m
    vol = scene(floor_sdf, box_sdf([0, 0, half[2]], half))
    origins = {}
    for name in ("screened", "raw"):
        det = VGNDetector(FixedOutputs(params, q, quat, width), min_quality=vg.QUALITY_THRESHOLD, nms_voxels=vg.MAX_FILTER_VOXELS)
        if name == "raw":
            det.unscreened()
            assert det.name == "vgn_raw"
        det.reset()
        det.integrate(depth, K, T_wc)
        out = det.detect(vol)
        assert out.stats["candidates"] == 2, out.stats
        origins[name] = [vg.grasp_frame_to_vgn(T)[:3, 3] for T in out.T_world_grasp]
        assert np.allclose(out.width_m, 0.08)
    at = {k: np.asarray(g.origin) + index(p) * vs for k, p in (("free", free), ("floor", through_floor))}
    assert len(origins["screened"]) == 1 and np.allclose(origins["screened"][0], at["free"], atol=1e-9)
    ranked = [at["free"], at["floor"]]  # by quality, as the max filter leaves them
    order = np.random.default_rng(VGNDetector.seed).permutation(2)
    assert np.allclose(np.array(origins["raw"]), np.array(ranked)[order], atol=1e-9)
    # the same detection twice gives the same order (seeded per detection)
    det.reset()
    det.integrate(depth, K, T_wc)
    again = [vg.grasp_frame_to_vgn(T)[:3, 3] for T in det.detect(vol).T_world_grasp]
    assert np.allclose(np.array(again), np.array(origins["raw"]))
    # only VGN's own grid has VGN's own selection
    old = VGNDetector(FixedOutputs(VGNParams(), q, quat, width))
    with pytest.raises(ValueError, match="own grid"):
        old.unscreened()


# ----------------------------------------------------------------------------- the data recipe
def test_the_recipe_frames_are_vgns_and_the_yaws_span_0_to_pi():
    from datagen import vgnrecipe as vr

    rng = np.random.default_rng(0)
    normals = np.vstack([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], geo.normalize(rng.normal(size=(5, 3)))])
    origins = rng.uniform(-0.1, 0.1, (len(normals), 3))
    T, yaws = vr.yaw_frames(origins, normals, 6)
    assert T.shape == (len(normals), 6, 4, 4)
    assert np.allclose(yaws, np.linspace(0, np.pi, 6))  # VGN's linspace: 0 and pi both tried
    for g in range(len(normals)):
        for y in range(6):
            assert np.allclose(T[g, y], vgn_frame(origins[g], normals[g], yaws[y]), atol=1e-12)
    assert np.allclose(T[..., :3, 2], -normals[:, None])  # approach against the normal
    # rotations, not sheared frames: the tilted normals' x and y axes of unit length
    R = T[..., :3, :3]
    assert np.allclose(R.swapaxes(-1, -2) @ R, np.eye(3), atol=1e-12) and np.allclose(np.linalg.det(R), 1.0)


def test_grasp_points_keep_upward_normals_at_vgns_depths():
    from datagen import vgnrecipe as vr

    rng = np.random.default_rng(1)
    pts = rng.uniform(-0.1, 0.1, (500, 3))
    nrm = geo.normalize(rng.normal(size=(500, 3)))
    o, n = vr.sample_grasp_points(np.random.default_rng(5), pts, nrm, 400)
    assert o.shape == (400, 3) and (n[:, 2] > -0.1).all()
    # a point drawn uniformly among the upward ones, moved along its normal by U(-0.005, 0.055)
    r = np.random.default_rng(5)
    ok = np.flatnonzero(nrm[:, 2] > -0.1)
    idx = ok[r.integers(len(ok), size=400)]
    depth = r.uniform(-0.005, 0.055, 400)
    assert np.allclose(o, pts[idx] + depth[:, None] * nrm[idx], atol=1e-12) and np.allclose(n, nrm[idx])
    o0, _ = vr.sample_grasp_points(rng, pts, np.tile([0.0, 0.0, -1.0], (500, 1)), 10)
    assert o0.shape == (0, 3)


def test_the_label_is_any_yaw_and_the_orientation_the_middle_of_the_widest_run():
    from datagen import vgnrecipe as vr

    s = np.array(
        [
            [0, 1, 1, 1, 0, 1],  # widest run 1..3 -> its middle 2
            [1, 1, 0, 0, 1, 1],  # two runs of 2 (no wrap-around, as VGN): the first, middle rounded down -> 0
            [0, 0, 0, 0, 0, 0],  # failure: the last yaw
            [0, 0, 0, 0, 1, 0],
        ],
        bool,
    )
    w = np.arange(24, dtype=float).reshape(4, 6) / 1000
    label, choice, width = vr.point_label(s, w)
    assert label.tolist() == [1, 1, 0, 1]
    assert choice.tolist() == [2, 0, 5, 4]
    assert np.allclose(width, w[np.arange(4), [2, 0, 5, 4]])


def test_clean_balance_drops_the_border_and_negatives_down_to_the_positives():
    from datagen import vgnrecipe as vr

    rng = np.random.default_rng(2)
    rows = [("s", 0, 0, 0, 1, *rng.uniform(0.03, 0.27, 3), 0.05, int(i < 10)) for i in range(50)]
    rows += [("s", 0, 0, 0, 1, 0.01, 0.1, 0.1, 0.05, 1), ("s", 0, 0, 0, 1, 0.1, 0.1, 0.29, 0.05, 0)]
    out = vr.clean_balance(rows, 0.30, np.random.default_rng(0))
    lab = [r[9] for r in out]
    assert lab.count(1) == lab.count(0) == 10
    assert all(0.02 <= x <= 0.28 for r in out for x in r[5:8])
    assert vr.clean_balance(rows, 0.30, np.random.default_rng(0)) == out  # seeded


def test_viewpoints_lie_on_vgns_sphere_looking_at_the_cube_bottom_centre():
    from datagen import vgnrecipe as vr

    g = vg.workspace_grid()
    T = vr.vgn_viewpoints(np.random.default_rng(3), 200, g)
    centre = np.asarray(g.origin) + [0.15, 0.15, 0.0]
    v = T[:, :3, 3] - centre
    r = np.linalg.norm(v, axis=1)
    assert r.min() >= 1.6 * 0.3 - 1e-9 and r.max() <= 2.4 * 0.3 + 1e-9
    polar = np.arccos(v[:, 2] / r)
    assert polar.max() <= np.pi / 4 + 1e-9
    assert np.allclose(np.einsum("ij,ij->i", T[:, :3, 2], -v / r[:, None]), 1.0)  # looking at the centre


# ----------------------------------------------------------------------------- VGN's own reader
# Written from VGN's code's description (io.py read_setup / read_sensor_data / read_df,
# perception.py create_tsdf + get_grid, construct_dataset.py, dataset.py __getitem__), not from
# ours: a plain projective TSDF in numpy, the files read with csv and numpy only.
def vgn_read_setup(root):
    import json

    d = json.loads((root / "setup.json").read_text())
    K = d["intrinsic"]["K"]
    intrinsic = {
        "width": d["intrinsic"]["width"],
        "height": d["intrinsic"]["height"],
        "fx": K[0],
        "fy": K[4],
        "cx": K[2],
        "cy": K[5],
    }
    return d["size"], intrinsic, d["max_opening_width"], d["finger_depth"]


def vgn_read_df(root):
    import csv

    with open(root / "grasps.csv", newline="") as fh:
        rows = list(csv.reader(fh))
    return rows[0], rows[1:]


def vgn_create_grid(size, resolution, depth_imgs, intrinsic, extrinsics):
    """UniformTSDFVolume(length=size, resolution, sdf_trunc=4 voxels) integrated with each
    (depth, T_eye_task), then get_grid: (tsdf + 1) / 2 where observed and |tsdf| < 0.98, else 0."""
    from scipy.spatial.transform import Rotation

    v = size / resolution
    trunc = 4 * v
    idx = np.stack(np.meshgrid(*[np.arange(resolution)] * 3, indexing="ij"), -1).reshape(-1, 3)
    c = (idx + 0.5) * v
    tsdf = np.zeros(len(c))
    weight = np.zeros(len(c))
    for depth, e in zip(depth_imgs, extrinsics, strict=True):
        R = Rotation.from_quat(np.asarray(e[:4], dtype=np.float64)).as_matrix()
        p = c @ R.T + np.asarray(e[4:], dtype=np.float64)
        z = p[:, 2]
        front = z > 1e-6
        u = np.floor(intrinsic["fx"] * p[:, 0] / np.where(front, z, 1) + intrinsic["cx"]).astype(int)
        w = np.floor(intrinsic["fy"] * p[:, 1] / np.where(front, z, 1) + intrinsic["cy"]).astype(int)
        inside = front & (u >= 0) & (u < intrinsic["width"]) & (w >= 0) & (w < intrinsic["height"])
        d = np.zeros(len(c))
        d[inside] = depth[w[inside], u[inside]]
        sdf = d - z
        upd = inside & (d > 0) & (sdf >= -trunc)
        val = np.minimum(1.0, sdf / trunc)
        tsdf[upd] = (tsdf[upd] * weight[upd] + val[upd]) / (weight[upd] + 1)
        weight[upd] += 1
    grid = np.where((weight > 0) & (np.abs(tsdf) < 0.98), 0.5 * (tsdf + 1), 0.0)
    return grid.reshape(1, resolution, resolution, resolution).astype(np.float32)


@pytest.fixture(scope="module")
def vgndata(tmp_path_factory):
    from datagen.__main__ import main

    out = tmp_path_factory.mktemp("vgndata")
    args = [
        "stage=vgndata",
        f"out={out}",
        "vgndata.num_scenes=2",
        "vgndata.grasps_per_scene=12",
        "vgndata.object_count_lambda=1",
        "vgndata.max_views=2",
        "camera=small",
        "executor=serial",
        "progress=false",
    ]
    assert main(args) == 0
    return out / "vgndata" / "demo", args


@pytest.mark.slow  # the fixture runs stage=vgndata on two scenes (~35 s on 2 cores)
def test_vgndata_writes_vgns_raw_layout_that_vgns_reader_constructs(vgndata):
    root, _ = vgndata
    size, intrinsic, max_open, finger_depth = vgn_read_setup(root)
    assert np.isclose(size, 6.0 * finger_depth)  # construct_dataset's assert
    assert (intrinsic["width"], intrinsic["height"]) == (320, 240) and max_open == pytest.approx(0.08)
    header, rows = vgn_read_df(root)
    assert tuple(header) == ("scene_id", "qx", "qy", "qz", "qw", "x", "y", "z", "width", "label")
    scenes = sorted({r[0] for r in rows})
    assert len(rows) == 24 and len(scenes) == 2
    voxel = size / 40
    cheader, crow = vgn_read_df(root / "constructed")
    assert tuple(cheader) == ("scene_id", "qx", "qy", "qz", "qw", "i", "j", "k", "width", "label")
    for sid in scenes:
        with np.load(root / "scenes" / f"{sid}.npz") as z:
            depth_imgs, extrinsics = z["depth_imgs"], z["extrinsics"]
        assert depth_imgs.dtype == np.float32 and extrinsics.shape == (len(depth_imgs), 7)
        grid = vgn_create_grid(size, 40, depth_imgs, intrinsic, extrinsics)
        with np.load(root / "constructed" / "scenes" / f"{sid}.npz") as z:
            ours = z["grid"]
        assert ours.shape == grid.shape == (1, 40, 40, 40)
        both = (grid > 0) | (ours > 0)
        agree = np.abs(grid - ours)[both] < 0.05
        assert both.sum() > 500 and agree.mean() > 0.97, agree.mean()
        # every grasp origin (VGN's finger root) sits at most 1.1 finger depths off the surface
        # VGN's own grid shows (its surface voxels: values near 0.5), on the free side
        surf = np.argwhere(np.abs(grid[0] - 0.5) < 0.06) * voxel + 0.5 * voxel
        mine = np.array([[float(x) for x in r[5:8]] for r in rows if r[0] == sid])
        dist = np.linalg.norm(mine[:, None] - surf[None], axis=-1).min(axis=1)
        assert dist.max() < 1.1 * finger_depth + 2 * voxel, dist
        pos = np.floor(mine / voxel).astype(int)
        assert (pos >= 0).all() and (pos < 40).all()
    # the constructed table: VGN's clean and balance of the raw rows, positions in voxels
    raw = {tuple(np.round([float(x) for x in r[1:5]], 6)): r for r in rows}
    for r in crow:
        src = raw[tuple(np.round([float(x) for x in r[1:5]], 6))]
        assert np.allclose([float(x) for x in r[5:9]], [float(x) / voxel for x in src[5:9]], rtol=1e-6)
        assert 0.02 / voxel <= min(float(x) for x in r[5:8]) and max(float(x) for x in r[5:8]) <= 0.28 / voxel
    lab = [int(r[9]) for r in crow]
    assert lab.count(0) == lab.count(1)


@pytest.mark.slow  # the fixture runs stage=vgndata on two scenes (~35 s on 2 cores)
def test_vgndata_is_resumable_and_says_its_trial_rate(vgndata):
    import json

    from datagen.__main__ import main

    root, args = vgndata
    units = sorted((root / "units").glob("*.json"))
    assert len(units) == 2
    c = json.loads(units[0].read_text())["counts"]
    assert c["trials"] == 72 and 0 <= c["collision_free_trials"] <= 72 and c["points"] == 12
    setup = json.loads((root / "setup.json").read_text())
    assert setup["counts"]["trials"] == 144 and setup["counts"]["trials_per_s"] > 0
    before = (root / "grasps.csv").read_text()
    stamps = [u.stat().st_mtime_ns for u in units]
    assert main(args) == 0  # a second run finds both scenes done and redoes none
    assert [u.stat().st_mtime_ns for u in units] == stamps
    assert (root / "grasps.csv").read_text() == before


# ----------------------------------------------------------------------------- training
@pytest.mark.slow  # the fixture runs stage=vgndata on two scenes (~35 s on 2 cores)
def test_stage_train_vgn_on_its_recipe_data_and_its_detector_sees_the_training_grid(vgndata, tmp_path):
    import json

    import torch

    from datagen.__main__ import main
    from datagen.tsdf import TSDFVolume
    from training.kinds import get_kind
    from training.vgntrain import VGNRecipeDataset, apply_transform, read_table

    root, _ = vgndata
    _, crow = vgn_read_df(root / "constructed")
    assert any(int(r[9]) == 1 for r in crow)  # the fixture's scenes hold a positive (seeded)
    out = tmp_path / "out"
    args = [
        "stage=train",
        "train.model=vgn",
        "train.name=vgn",
        f"data={root}",
        f"out={out}",
        "train.epochs=2",
        "train.batch_volumes=4",
    ]
    assert main([*args, "train.val_fraction=0", "progress=false"]) == 0
    run = out / "train" / "vgn"
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [x["epoch"] for x in lines] == [1, 2] and all(np.isfinite(x["train_loss"]) for x in lines)
    # resumed: the two epochs are done, nothing runs again
    assert main([*args, "train.val_fraction=0", "progress=false"]) == 0
    assert len((run / "metrics.jsonl").read_text().splitlines()) == 2
    # a recipe folder that has changed since the run began (here: the run's record of it) is refused
    recorded = json.loads((run / "data.json").read_text())
    (run / "data.json").write_text(json.dumps({**recorded, "grasps": recorded["grasps"] - 1}))
    assert main([*args, "train.val_fraction=0", "train.epochs=3", "progress=false"]) == 1
    assert len((run / "metrics.jsonl").read_text().splitlines()) == 2
    (run / "data.json").write_text(json.dumps(recorded))
    # the checkpoint is an eval detector on VGN's own grid, fed the frames the eval renders
    cfg_detector = get_kind("vgn").detector
    from datagen.config import Config

    det = cfg_detector(str(run / "checkpoints" / "best.pt"), Config(), "cpu")
    assert det.own_grid and det.min_quality == pytest.approx(0.9) and det.nms_voxels == 4
    assert det.model.params.upsample == "nearest" and det.model.params.labels == "recipe"  # VGN's ConvNet
    # the eval's label says which recipe a VGN checkpoint was trained on
    from training.methods import default_checkpoint
    from training.report import VGN_EARLIER_LABEL, VGN_EARLIER_NOTE, method_labels
    from training.vgn import checkpoint_recipe

    assert checkpoint_recipe(run / "checkpoints" / "best.pt") == "vgn"
    # the eval keeps its own volume for a VGN on its own grid (eval.volume=checkpoint changes nothing)
    from datagen.stages import eval as eval_stage

    cfg = Config()
    assert eval_stage.volume_of_checkpoint(cfg, str(run / "checkpoints" / "best.pt"), [], "vgn") is cfg
    assert method_labels(["vgn"], [])["vgn"] == "VGN (trained here on VGN's own data recipe)"
    shipped = default_checkpoint("vgn")
    if shipped is not None:  # the repository ships VGN of its own recipe (checkpoints/vgn-default.json)
        assert checkpoint_recipe(shipped) == "vgn"
    assert method_labels(["vgn", "cpn"], [f"{VGN_EARLIER_NOTE} (x.pt)"])["vgn"] == VGN_EARLIER_LABEL
    sid = crow[0][0]
    with np.load(root / "scenes" / f"{sid}.npz") as z:
        depth, ext = z["depth_imgs"], z["extrinsics"]
    setup = json.loads((root / "setup.json").read_text())
    K = np.asarray(setup["intrinsic"]["K"]).reshape(3, 3)
    T_wc = vg.cameras_of(vg.workspace_grid(), ext)
    det.reset()
    vol = TSDFVolume(np.array([-0.192, -0.192, -0.012]), 0.006, (64, 64, 48), 0.018)
    for d, T in zip(depth, T_wc, strict=True):
        det.integrate(d, K, T)
        vol.integrate(d, K, T)
    with np.load(root / "constructed" / "scenes" / f"{sid}.npz") as z:
        # what it was trained on (up to the float32 extrinsics of the file: a pixel here and there)
        diff = np.abs(det.vgn_grid_values() - z["grid"][0])
        assert (diff < 0.05).mean() > 0.995 and diff.mean() < 0.005
    g = det.detect(vol.copy(floor_z=0.0))
    assert {"resample", "network", "select", "total"} <= set(g.timings) and "candidates" in g.stats
    # VGN's augmentation: the grid and the grasp move together (a turn about z, a z shift)
    ids, num = read_table(root / "constructed")
    ds = VGNRecipeDataset(root / "constructed", ids, num, np.arange(len(ids)), True, 0, "train")
    grid = ds.grid(ids[0])
    marked = np.zeros_like(grid)
    p0 = np.round(num[0, 4:7]).astype(int)
    marked[tuple(p0)] = 1.0
    rng = np.random.default_rng(0)
    for _ in range(8):
        m2, R2, p2 = apply_transform(marked, np.eye(3), num[0, 4:7].round(), rng)
        assert m2[tuple(np.round(p2).astype(int))] == 1.0 and 6 <= p2[2] <= 34
        assert np.allclose(R2[:, 2], [0, 0, 1]) and np.isclose(abs(R2[0, 0]) + abs(R2[0, 1]), 1.0)
    item = ds[(0, 0)]
    assert item["grid"].shape == (1, 40, 40, 40) and item["rotations"].shape == (2, 4)
    assert torch.allclose(item["rotations"].norm(dim=1), torch.ones(2))


@pytest.mark.slow  # the fixture runs stage=vgndata on two scenes (~35 s on 2 cores)
def test_the_eval_feeds_vgns_own_fusion_every_frame_it_renders(vgndata):
    from datagen.catalog import load_catalog
    from datagen.cli import compose
    from datagen.scene import drop_objects
    from datagen.world import ClutterWorld
    from training.evaluate import Evaluator
    from training.vgn import VGNDetector, VGNParams, build_vgn

    root, _ = vgndata
    out = root.parents[1]
    cfg = compose([f"out={out}", "camera=small", "volume.keep_after=[6]", "eval.frames=3"])
    records = load_catalog(out / "meshes" / "demo")[:2]
    rng = np.random.default_rng(0)
    drop = drop_objects(records, rng, cfg.scenes, cfg.camera)
    world = ClutterWorld(records, drop.T_world_object, drop.kept, cfg)
    try:
        import torch

        torch.manual_seed(0)
        model = build_vgn(VGNParams(encoding="vgn")).eval()
        with torch.no_grad():  # widths of about 4 cm, inside VGN's width bounds
            model.width.bias.fill_(0.04 / 0.0075)
        det = VGNDetector(model, world.gripper, cfg.eval, min_quality=0.0)
        det.integrate(np.full((240, 320), 0.5, np.float32), world.K, geo.look_at([0, 0, 0.5], [0, 0, 0]))
        ev = Evaluator(world, det, "single", cfg)
        acq = ev.acquire(np.random.default_rng(1))
        assert det._vol.frames == 3  # reset at the start of the acquisition, then every view fused
        assert (det.vgn_grid_values() > 0).sum() > 100
        assert "candidates" in acq.stats and acq.stats["candidates"] > 0
    finally:
        world.close()


def test_format_vgn_from_shards_with_depth_frames_is_vgns_raw_layout_and_its_reader_agrees(tmp_path):
    import shutil

    import h5py

    from datagen.__main__ import main
    from tests.train_fixtures import make_shards

    src = make_shards(tmp_path / "scenes" / "fixture", shards=1, scenes_per_shard=2, seed=5)
    half = np.array([0.02, 0.025, 0.03])
    K, T_wc, depth = box_depth(half)
    with h5py.File(src / "shard-00000.h5", "a") as f:
        for sid in f:
            g = f[sid]
            g["camera/K"] = K
            g["camera/T_world_camera"] = T_wc[None]
            g["camera/depth"] = depth[None].astype(np.float16)
    out = tmp_path / "out"
    args = ["stage=export", "format=vgn", f"data={src}", f"out={out}", "objects=primitive", "executor=serial", "progress=false"]
    assert main(args) == 0
    root = out / "export" / "vgn" / "primitive"
    size, intrinsic, _, finger_depth = vgn_read_setup(root)
    assert np.isclose(size, 6 * finger_depth) and intrinsic["fx"] == pytest.approx(K[0, 0])
    header, rows = vgn_read_df(root)
    assert tuple(header) == ("scene_id", "qx", "qy", "qz", "qw", "x", "y", "z", "width", "label") and rows
    for sid in sorted({r[0] for r in rows}):
        with np.load(root / "scenes" / f"{sid}.npz") as z:
            assert sorted(z.files) == ["depth_imgs", "extrinsics"]
            grid = vgn_create_grid(size, 40, z["depth_imgs"], intrinsic, z["extrinsics"])
        with np.load(root / "constructed" / "scenes" / f"{sid}.npz") as z:
            ours = z["grid"]
        both = (grid > 0) | (ours > 0)
        assert both.sum() > 500 and (np.abs(grid - ours)[both] < 0.05).mean() > 0.97
        # the box's top face is where VGN's reader puts the surface: 6 cm above the floor
        k = np.argmin(np.abs(grid[0, 20, 20] - 0.5) + 10 * (grid[0, 20, 20] == 0))
        assert abs((k + 0.5) * size / 40 - (0.05 + 2 * half[2])) < size / 40
    ch, crow = vgn_read_df(root / "constructed")
    assert tuple(ch)[5:8] == ("i", "j", "k") and len(crow) == len(rows)
    setup = vgn_read_setup(root / "constructed")
    assert setup[0] == size
    assert main(["stage=verify", f"data={root}", f"out={out}", "executor=serial", "progress=false"]) == 0
    assert main(["stage=verify", f"data={root / 'constructed'}", f"out={out}", "executor=serial", "progress=false"]) == 0
    # a raw scene without its extrinsics fails the check
    shutil.copy(root / "scenes" / f"{rows[0][0]}.npz", tmp_path / "keep.npz")
    with np.load(tmp_path / "keep.npz") as z:
        np.savez(root / "scenes" / f"{rows[0][0]}.npz", depth_imgs=z["depth_imgs"])
    assert main(["stage=verify", f"data={root}", f"out={out}", "executor=serial", "progress=false"]) == 1


def test_surface_cloud_leaves_out_vertices_without_a_normal(monkeypatch):
    """A zero-level vertex whose gradient vanishes has no normal; VGN's cloud normals always have
    one. Such a vertex is left out, never a zero frame (scene-level failure before: a zero
    rotation at the export)."""
    import datagen.tsdf
    import datagen.vgngrid
    from datagen import vgnrecipe as vr

    grid = vg.workspace_grid()
    mid = np.asarray(grid.origin) + 0.5 * grid.size_m
    verts = np.tile(mid, (4, 1)) + np.array([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [0.0, 0.01, 0.0], [0.0, 0.0, 0.01]])
    normals = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, 0.0], [np.nan, 0.0, 1.0], [3.0, 0.0, 4.0]])
    monkeypatch.setattr(datagen.vgngrid, "fused_volume", lambda *a, **k: type("V", (), {"tsdf": None, "weight": None})())
    monkeypatch.setattr(datagen.tsdf, "surface_mesh", lambda *a, **k: (verts, None, normals))
    pts, nrm = vr.surface_cloud(grid, None, None, None, floor_z=float(mid[2]) - 0.05)
    assert np.allclose(pts, verts[[0, 3]]) and np.allclose(nrm, [[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]])
    T, _ = vr.yaw_frames(pts, nrm, 6)
    assert np.allclose(np.linalg.det(T[..., :3, :3]), 1.0)


def test_a_set_made_with_the_sheared_frames_is_recognised_and_never_extended():
    """The sets made before the frames were normalised hash as before at recipe_version=1 (so a
    resume finds them), the current default hashes as another recipe, and version 1 is refused
    at start-up with one line naming the key."""
    from datagen.cli import UsageError, compose
    from datagen.config import Config, config_hash, stage_values

    cfg = Config()
    d = cfg.to_dict()
    del d["vgndata"]["recipe_version"]
    before = config_hash(stage_values("vgndata", d))
    assert cfg.hash("vgndata") != before
    cfg.vgndata.recipe_version = 1
    assert cfg.hash("vgndata") == before
    with pytest.raises(UsageError, match=r"^vgndata.recipe_version: 1: this code makes version 2 only"):
        compose(["stage=vgndata", "vgndata.recipe_version=1"])


def test_the_loss_at_one_voxel_per_sample_equals_the_full_forward_there_with_its_gradients():
    """Training reads the heads at one labelled voxel per grasp (VGN's loss): ``at_voxels``
    computes only what that voxel needs. Same values and same gradients as reading the full
    forward there, at the corners and faces of the grid (zero padding) and at odd and even
    voxels (the nearest 2x upsampling)."""
    import copy

    import torch

    from training.vgn import VGNParams, build_vgn

    torch.manual_seed(0)
    model = build_vgn(VGNParams(labels="recipe", encoding="vgn", upsample="nearest"))
    full = copy.deepcopy(model)
    grid = torch.rand(8, 1, 40, 40, 40)
    idx = torch.tensor([[0, 0, 0], [39, 39, 39], [1, 38, 2], [20, 21, 19], [3, 4, 5], [37, 36, 35], [0, 39, 20], [19, 20, 1]])
    q, r, w = model.at_voxels(grid, idx)
    Q, Rq, W = full(grid)
    ar, (i, j, k) = torch.arange(8), idx.T
    torch.testing.assert_close(q, Q[ar, 0, i, j, k], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(r, Rq[ar, :, i, j, k], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(w, W[ar, 0, i, j, k], rtol=1e-5, atol=1e-6)
    weights = torch.randn(8, 6)
    (torch.cat([q[:, None], r, w[:, None]], 1) * weights).sum().backward()
    (torch.cat([Q[ar, 0, i, j, k][:, None], Rq[ar, :, i, j, k], W[ar, 0, i, j, k][:, None]], 1) * weights).sum().backward()
    for (name, a), b in zip(model.named_parameters(), full.parameters(), strict=True):
        torch.testing.assert_close(a.grad, b.grad, rtol=1e-4, atol=1e-6, msg=name)
    # a change at a voxel the window does not reach leaves the answer alone; one inside moves it
    far = grid.clone()
    far[3, 0, 39, 0, 39] += 5.0
    torch.testing.assert_close(model.at_voxels(far, idx)[0][3], q[3])
    near = grid.clone()
    near[3, 0, 20, 21, 19] += 5.0
    assert not torch.isclose(model.at_voxels(near, idx)[0][3], q[3])


def _synthetic_constructed(root, scenes=6, per_scene=8, seed=0):
    """A constructed layout as stage=vgndata writes it (setup.json, grasps.csv, scenes/*.npz)."""
    import csv
    import json

    from training.vgntrain import COLUMNS

    rng = np.random.default_rng(seed)
    (root / "scenes").mkdir(parents=True)
    setup = {"size": 0.3, "finger_depth": 0.05, "max_opening_width": 0.08, "voxel_size_m": 0.0075, "layout": "constructed"}
    (root / "setup.json").write_text(json.dumps(setup))
    with open(root / "grasps.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(COLUMNS)
        for s in range(scenes):
            np.savez(root / "scenes" / f"scene-{s:05d}.npz", grid=rng.random((1, 40, 40, 40)).astype(np.float32))
            for g in range(per_scene):
                q = rng.normal(size=4)
                q /= np.linalg.norm(q)
                w.writerow([f"scene-{s:05d}", *q, *rng.uniform(8, 32, 3), rng.uniform(1, 10), g % 2])


def test_max_scenes_trains_vgn_on_a_nested_subset_with_the_same_validation_rows(tmp_path, capsys):
    """A learning curve's rows: VGN on the first N training scenes of a seeded order, validated
    on the same rows as the full run; more scenes asked than there are is a one-line error."""
    import json

    from datagen.__main__ import main

    data = tmp_path / "constructed"
    _synthetic_constructed(data)
    base = [
        "stage=train",
        "train.model=vgn",
        f"data={data}",
        f"out={tmp_path}",
        "train.epochs=1",
        "train.batch_volumes=8",
        "train.val_fraction=0.25",
        "train.threads=1",
        "progress=false",
    ]
    runs = {}
    for n in (0, 2, 4):
        assert main([*base, f"train.name=n{n}", f"train.max_scenes={n}"]) == 0
        runs[n] = json.loads((tmp_path / "train" / f"n{n}" / "data.json").read_text())
    assert [runs[n]["train_scenes"] for n in (2, 4, 0)] == [2, 4, 6]
    assert len({runs[n]["val_grasps"] for n in runs}) == 1 and runs[0]["val_grasps"] == 12
    assert runs[2]["train_grasps"] < runs[4]["train_grasps"] < runs[0]["train_grasps"] == 36
    assert main([*base, "train.name=n7", "train.max_scenes=7"]) == 1
    assert "train.max_scenes=7: the data has only 6 training scenes" in capsys.readouterr().err
