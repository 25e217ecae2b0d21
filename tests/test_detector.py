"""The TSDF grasp detector against analytic volumes: trilinear lookups, the ray march on a sphere,
a single box on the floor, an empty tray, the normal baseline, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from datagen import geometry as geo
from datagen.gripper import Gripper
from datagen.tsdf import TSDFVolume, volume_from_sdf
from training.approach import GripperPoints, feasible_poses
from training.config import EvalConfig
from training.detector import AntipodalScorer, NormalDetector, PairDetector, march_pairs, surface_contacts, top_down_angles

VS = 0.006
TRUNC = 0.018
SHAPE = (64, 64, 48)
ORIGIN = np.array([-0.192, -0.192, -3 * VS])  # three voxel layers below the floor (z = 0)


def box_sdf(centre, half, R=None):
    R = np.eye(3) if R is None else R
    centre, half = np.asarray(centre, float), np.asarray(half, float)

    def f(x):
        q = np.abs((x - centre) @ R) - half
        return np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0)

    return f


def floor_sdf(x):
    return x[..., 2]


def scene(*sdfs, **kw):
    return volume_from_sdf(lambda x: np.minimum.reduce([f(x) for f in sdfs]), ORIGIN, SHAPE, VS, TRUNC, floor_z=0.0, **kw)


@pytest.fixture(scope="module")
def gripper():
    return Gripper()


# ----------------------------------------------------------------------------- pure functions
def test_trilinear_lookup_is_exact_on_a_linear_field():
    rng = np.random.default_rng(0)
    a, b = np.array([0.3, -1.2, 2.0]), 0.1
    vol = volume_from_sdf(lambda x: (x @ a + b) * 0.01, ORIGIN, (8, 9, 10), VS, 1.0)
    lo = vol.origin + 0.5 * VS
    hi = vol.origin + (np.array(vol.shape) - 0.5) * VS
    pts = rng.uniform(lo, hi, size=(500, 3))
    v, inside = vol.sample(pts)
    assert inside.all()
    np.testing.assert_allclose(v, (pts @ a + b) * 0.01, atol=2e-6)
    g = vol.gradient(pts[(pts > lo + VS).all(1) & (pts < hi - VS).all(1)])
    np.testing.assert_allclose(g, np.broadcast_to(a * 0.01, g.shape), atol=1e-4)
    # Outside the box: the fill value and inside=False.
    v, inside = vol.sample(np.array([[10.0, 0, 0]]), fill=0.7)
    assert not inside[0] and v[0] == pytest.approx(0.7)


def test_free_space_outside_the_volume_follows_the_height_rule():
    vol = scene(floor_sdf, outside_free_above_z=0.06)  # e.g. the top of the tray walls
    pts = np.array(
        [
            [0.0, 0.0, 0.1],  # inside, above the floor: free
            [0.0, 0.0, -0.01],  # inside, below the floor: not free
            [0.5, 0.0, 0.1],  # outside, above the walls: free
            [0.5, 0.0, 0.03],  # outside, below the wall top: not free
            [0.0, 0.0, 1.0],  # far above: free
            [0.0, 0.0, -1.0],
        ]
    )  # far below: not free
    assert vol.free(pts).tolist() == [True, False, True, False, True, False]
    # Unobserved voxels are not free; marching cubes ignores them.
    w = np.ones(SHAPE, np.float32)
    w[:, :, 20:] = 0
    seen = scene(floor_sdf, weight=w)
    z_unseen = ORIGIN[2] + 30.5 * VS
    assert seen.free(np.array([[0.0, 0.0, z_unseen]])).tolist() == [False]
    p, _ = surface_contacts(seen)
    assert len(p) > 0 and np.abs(p[:, 2]).max() < VS  # only the floor, no frontier surface


def test_volume_rejects_bad_input():
    with pytest.raises(ValueError, match="shape"):
        TSDFVolume.from_arrays(np.zeros((4, 4)), np.zeros(3), VS, TRUNC)
    with pytest.raises(ValueError, match="non-finite"):
        TSDFVolume.from_arrays(np.full((4, 4, 4), np.nan), np.zeros(3), VS, TRUNC)
    with pytest.raises(ValueError, match="weight"):
        TSDFVolume.from_arrays(np.zeros((4, 4, 4)), np.zeros(3), VS, TRUNC, weight=np.zeros((3, 3, 3)))


def test_ray_march_finds_the_antipode_on_a_sphere():
    centre, r = np.array([0.01, -0.02, 0.12]), 0.03
    vol = volume_from_sdf(lambda x: np.linalg.norm(x - centre, axis=-1) - r, ORIGIN, SHAPE, VS, TRUNC)
    p, n = surface_contacts(vol)
    assert len(p) > 200
    # Marching-cubes vertices and gradient normals of the sphere.
    np.testing.assert_allclose(np.linalg.norm(p - centre, axis=1), r, atol=0.1 * VS)
    radial = geo.normalize(p - centre)
    assert np.min(np.sum(n * radial, axis=1)) > 0.99
    p2, matched = march_pairs(vol, p, n, 0.08)
    assert matched.mean() > 0.99
    err = np.linalg.norm(p2[matched] - (2 * centre - p[matched]), axis=1)
    assert np.median(err) < 0.1 * VS and err.max() < 0.4 * VS
    # A sphere wider than the opening has no matched pair.
    big = volume_from_sdf(lambda x: np.linalg.norm(x - centre, axis=-1) - 0.05, ORIGIN, SHAPE, VS, TRUNC)
    pb, nb = surface_contacts(big)
    _, mb = march_pairs(big, pb, nb, 0.08)
    assert len(pb) > 0 and not mb.any()


def test_top_down_angles_span_pi_around_straight_down():
    a = top_down_angles(32)
    assert len(a) == 32 and 0.0 in a
    assert a.min() == pytest.approx(-np.pi / 2) and np.allclose(np.diff(a), np.pi / 32)
    # At angle 0 a horizontal grasp axis approaches from straight above.
    T = geo.grasp_frames(np.array([[0, -0.02, 0.05]]), np.array([[0, 0.02, 0.05]]), a)
    np.testing.assert_allclose(T[0, a == 0.0, :3, 2], [[0, 0, -1]], atol=1e-12)
    assert (T[0, :, 2, 2] <= 1e-12).all()  # no approach from below


def test_feasibility_of_poses_around_a_box(gripper):
    vol = scene(floor_sdf, box_sdf([0, 0, 0.02], [0.025, 0.015, 0.02]))
    gp = GripperPoints(gripper, 0.006)
    assert len(gp.palm) > 500 and len(gp.finger) > 100
    T = geo.grasp_frames(np.array([[0, -0.015, 0.02]]), np.array([[0, 0.015, 0.02]]), np.array([0.0]))[0]
    down = T.copy()
    down[0, 2, 3] -= 0.05  # fingertips 3 cm into the floor
    wide = np.array([0.04, 0.04])
    ok = feasible_poses(vol, gp, np.concatenate([T, down]), wide)
    assert ok.tolist() == [True, False]
    # Closed too far: the fingers cut the box.
    assert not feasible_poses(vol, gp, T, np.array([0.01]))[0]
    # eval.clearance_m: fingers 2 mm off the box's sides are free, but not with 3 mm of clearance;
    # at 5 mm off they keep 3 mm.
    near = np.array([0.034])
    assert feasible_poses(vol, gp, T, near)[0]
    assert not feasible_poses(vol, gp, T, near, clearance_m=0.003)[0]
    assert feasible_poses(vol, gp, T, np.array([0.04]), clearance_m=0.003)[0]
    with pytest.raises(ValueError, match="eval.clearance_m"):
        feasible_poses(vol, gp, T, near, clearance_m=TRUNC)


# ----------------------------------------------------------------------------- detectors
@pytest.mark.parametrize("yaw", [0.0, 0.6])
def test_box_gives_a_grasp_across_two_faces(gripper, yaw):
    half = np.array([0.03, 0.0175, 0.025])
    R = geo.axis_angle_to_mat(np.array([0, 0, 1.0]), yaw)
    vol = scene(floor_sdf, box_sdf([0.02, -0.01, half[2]], half, R))
    params = EvalConfig()
    g = PairDetector(AntipodalScorer(), gripper, params).detect(vol)
    assert len(g) >= 1
    y = g.T_world_grasp[0, :3, 1]
    dims = 2 * half
    axis = int(np.argmax(np.abs(R.T @ y)))  # box axis the grasp closes along
    assert abs((R.T @ y)[axis]) > 0.97
    assert axis in (0, 1)  # across side faces (top-bottom is on the floor)
    assert abs(np.linalg.norm(g.p2[0] - g.p1[0]) - dims[axis]) < 0.5 * VS
    assert g.width_m[0] == pytest.approx(min(dims[axis] + params.width_margin_m, 0.08), abs=0.5 * VS)
    assert g.score[0] > 0.99
    # The pose is above the floor, approaching from above, centred on the box.
    assert g.T_world_grasp[0, 2, 2] < -0.5
    assert np.linalg.norm(g.T_world_grasp[0, :2, 3] - [0.02, -0.01]) < 0.03
    assert set(g.timings) >= {"contacts", "ray_march", "score", "select", "approach", "cluster", "total"}


def test_empty_tray_gives_no_grasp(gripper):
    vol = scene(floor_sdf)
    assert len(surface_contacts(vol)[0]) > 1000  # the floor is a surface...
    assert len(PairDetector(AntipodalScorer(), gripper).detect(vol)) == 0  # ...but not a grasp
    assert len(NormalDetector(gripper).detect(vol)) == 0
    # A volume with no surface at all.
    free = TSDFVolume.from_arrays(np.ones(SHAPE, np.float32), ORIGIN, VS, TRUNC)
    assert len(PairDetector(AntipodalScorer(), gripper).detect(free)) == 0


def test_a_box_too_wide_for_the_hand_gives_no_grasp(gripper):
    vol = scene(floor_sdf, box_sdf([0, 0, 0.03], [0.05, 0.05, 0.03]))
    assert len(PairDetector(AntipodalScorer(), gripper).detect(vol)) == 0


def test_normal_baseline_approaches_a_box_face_along_its_inverse_normal(gripper):
    half = np.array([0.02, 0.015, 0.03])
    centre = np.array([0.0, 0.0, half[2]])
    vol = scene(floor_sdf, box_sdf(centre, half))
    g = NormalDetector(gripper).detect(vol)
    assert len(g) >= 1
    for T, p in zip(g.T_world_grasp, g.p1, strict=False):
        z = T[:3, 2]
        face = int(np.argmax(np.abs(z)))
        assert abs(z[face]) > 0.99  # along -n of one face (no edge normals)
        assert z[face] * (p - centre)[face] < 0  # pointing into the box
        np.testing.assert_allclose(T[:3, 3], p + 0.02 * z, atol=1e-9)
        assert abs(abs(p - centre)[face] - half[face]) < 0.5 * VS
        assert z[2] < 0.5  # never from below
    assert g.width_m == pytest.approx(0.08)
    # the fixed width (eval.normal_width_m) is capped at the hand's largest opening
    narrow = NormalDetector(Gripper(max_opening_m=0.06), EvalConfig()).detect(vol)
    assert len(narrow) >= 1 and np.all(narrow.width_m == 0.06)


def test_detection_is_deterministic_and_ranked(gripper):
    vol = scene(floor_sdf, box_sdf([0.05, 0.05, 0.02], [0.02, 0.015, 0.02]), box_sdf([-0.07, -0.02, 0.025], [0.012, 0.03, 0.025]))
    det = PairDetector(AntipodalScorer(), gripper)
    a, b = det.detect(vol), det.detect(vol)
    assert len(a) >= 2
    for k in ("T_world_grasp", "width_m", "score", "p1", "p2", "cluster_size"):
        assert np.array_equal(getattr(a, k), getattr(b, k))
    # One grasp per cluster: the returned centres are at least a cluster radius apart.
    c = a.T_world_grasp[:, :3, 3]
    d = np.linalg.norm(c[:, None] - c[None], axis=-1) + np.eye(len(c))
    assert d.min() > EvalConfig().cluster_radius_m
    # Every returned pose is feasible.
    gp = GripperPoints(gripper, EvalConfig().point_spacing_m)
    assert feasible_poses(vol, gp, a.T_world_grasp, a.width_m).all()


def test_cpn_scorer_from_a_checkpoint_drives_the_detector(gripper, tmp_path):
    """The CPN path end to end on a tiny random network: whatever its scores, every pair of a lone
    box crosses two faces, so the grasp must too."""
    import torch

    from training.checkpoint import save_checkpoint
    from training.cpn import CPNParams, build_cpn
    from training.detector import CPNScorer

    torch.manual_seed(0)
    params = CPNParams(channels=[4, 8, 16], feature_scales=2, head_hidden=[16], voxel_size_m=VS)
    model = build_cpn(params)
    path = save_checkpoint(
        tmp_path / "tiny.pt",
        {
            "epoch": 0,
            "model_params": params.to_dict(),
            "model_state": model.state_dict(),
            "volume": {"shape": list(SHAPE), "voxel_size_m": VS, "truncation_m": TRUNC},
        },
    )
    scorer = CPNScorer(str(path), min_score=0.0)
    half = np.array([0.02, 0.015, 0.025])
    vol = scene(floor_sdf, box_sdf([0.0, 0.0, half[2]], half))
    g = PairDetector(scorer, gripper).detect(vol)
    assert len(g) >= 1 and np.all((g.score >= 0) & (g.score <= 1))
    w = np.linalg.norm(g.p2[0] - g.p1[0])
    assert min(abs(w - 2 * half[0]), abs(w - 2 * half[1])) < 0.5 * VS
    # Order invariance of the network carries through: swapping the contacts keeps the score.
    f = scorer.bind(vol)
    np.testing.assert_allclose(f(g.p1, g.p2, None, None), f(g.p2, g.p1, None, None), atol=1e-6)


def test_cpn_antipodal_gates_on_both_scores_and_ranks_by_their_product(gripper, tmp_path):
    """``cpn_antipodal``: a pair below either method's gate scores 0 (never grasped); the rest rank
    by CPN probability x antipodal score, so an antipodal pair beats a likelier but skewed one."""
    from training.detector import GatedScorer

    class Fixed(AntipodalScorer):
        def __init__(self, values, min_score):
            self.values, self.min_score = np.asarray(values, float), min_score

        def bind(self, volume):
            return lambda p1, p2, n1, n2: self.values

    cpn = Fixed([0.9, 0.8, 0.4, 0.99], 0.5)
    ant = Fixed([0.95, 0.99, 0.99, 0.90], 0.93)
    f = GatedScorer(cpn, ant).bind(None)
    z = np.zeros((4, 3))
    np.testing.assert_allclose(f(z, z, z, z), [0.9 * 0.95, 0.8 * 0.99, 0.0, 0.0])
    # the method from the config, on a lone box with a tiny random CPN: the grasps it returns
    # pass the antipodal gate, and their scores are the product of the two
    import torch

    from datagen.config import Config
    from training.checkpoint import save_checkpoint
    from training.cpn import CPNParams, build_cpn
    from training.detector import CPNScorer
    from training.methods import make_detector

    torch.manual_seed(0)
    params = CPNParams(channels=[4, 8, 16], feature_scales=2, head_hidden=[16], voxel_size_m=VS)
    path = save_checkpoint(
        tmp_path / "tiny.pt",
        {
            "epoch": 0,
            "model_params": params.to_dict(),
            "model_state": build_cpn(params).state_dict(),
            "volume": {"shape": list(SHAPE), "voxel_size_m": VS, "truncation_m": TRUNC},
        },
    )
    cfg = Config()
    cfg.eval.cpn_min_score = 0.0
    det = make_detector("cpn_antipodal", cfg, str(path))
    half = np.array([0.02, 0.015, 0.025])
    vol = scene(floor_sdf, box_sdf([0.0, 0.0, half[2]], half))
    g = det.detect(vol)
    assert len(g) >= 1
    (n1, _), (n2, _) = vol.normals(g.p1), vol.normals(g.p2)
    a = geo.antipodal_score(g.p1, g.p2, n1, n2)
    assert np.all(a >= cfg.analyze.antipodal_threshold)
    c = CPNScorer(str(path), min_score=0.0).bind(vol)(g.p1, g.p2, n1, n2)
    np.testing.assert_allclose(g.score, c * a, rtol=1e-5)
    with pytest.raises(FileNotFoundError, match="cpn_antipodal needs the CPN checkpoint"):
        make_detector("cpn_antipodal", cfg, None)


def test_no_surface_where_observed_inside_meets_unobserved_space():
    """A box seen from above: its inside is observed only near its top face (as in a fused view,
    where voxels far behind the surface are never updated). The edge between those observed
    inside voxels and the unobserved ones below (tsdf 1) is no surface."""
    top = 0.075
    vol = scene(floor_sdf, box_sdf([0.0, 0.0, top / 2], [0.04, 0.04, top / 2]))
    w = np.ones(SHAPE, np.float32)
    z = ORIGIN[2] + (np.arange(SHAPE[2]) + 0.5) * VS
    inside_xy = np.zeros(SHAPE[:2], bool)
    inside_xy[27:37, 27:37] = True
    deep = z < top - 3 * VS  # more than a truncation below the top face
    w[inside_xy[:, :, None] & deep[None, None, :]] = 0
    t = vol.tsdf.copy()
    t[w == 0] = 1.0  # never-updated voxels keep their initial value
    seen = TSDFVolume.from_arrays(t, vol.origin, vol.voxel_size_m, vol.truncation_m, weight=w, floor_z=0.0)
    p, _ = surface_contacts(seen)
    above_box = (np.abs(p[:, 0]) < 0.03) & (np.abs(p[:, 1]) < 0.03)
    assert above_box.any()
    assert np.abs(p[above_box, 2] - top).max() < VS, "a contact below the top face: spurious surface"
