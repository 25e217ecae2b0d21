"""stage=scenes: drop/settle, pair transfer and kinds, shards, index, skips, preview, end to end."""

from pathlib import Path

import numpy as np
import pytest

import datagen  # noqa: F401
from datagen import geometry as geo
from datagen.catalog import bounding_radius
from datagen.config import Config, ScenesConfig
from datagen.pairs import KIND_COLLIDES, KIND_FAILED, KIND_POSITIVE, assign_kinds, below_floor, repair_contacts, transfer_pairs
from datagen.scene import drop_objects, sample_drop_poses
from datagen.schema import DATASETS, SchemaError
from datagen.shards import ShardReader, read_index, sha256_file, write_shard
from tests.scene_fixtures import BOX_EXTENTS, make_fixture_set

BASE = [
    "objects.name=fixture",
    "executor=serial",
    "progress=false",
    "camera=small",
    "camera.frames=4",
    "volume.keep_after=[2,4]",
    "scenes.num_scenes=2",
    "scenes.scenes_per_shard=1",
    "scenes.object_counts=[3]",
]


@pytest.fixture(scope="module")
def fixture_set(tmp_path_factory):
    out = tmp_path_factory.mktemp("scenes_set")
    records = make_fixture_set(out, pairs=10, angles=8)
    return out, records


@pytest.fixture(scope="module")
def stage_run(fixture_set):
    from datagen.__main__ import main

    out, _ = fixture_set
    assert main(["stage=scenes", f"out={out}", *BASE]) == 0
    return out


# --------------------------------------------------------------------------- drop and settle
def test_drop_settles_in_the_tray_without_warnings(fixture_set):
    _, records = fixture_set
    cfg = ScenesConfig()
    pool = [records[0], records[1], records[0], records[1]]
    drop = drop_objects(pool, np.random.default_rng(3), cfg)
    assert drop.warnings == [] and drop.settled and drop.kept.all()
    T = drop.T_world_object
    assert np.all(np.abs(T[:, :2, 3]) < 0.192) and np.all(T[:, 2, 3] > 0.0)
    assert np.allclose(T[:, :3, :3] @ np.swapaxes(T[:, :3, :3], 1, 2), np.eye(3), atol=1e-6)
    assert np.all(T[:, 2, 3] < 0.1)  # resting, not floating at the drop height
    again = drop_objects(pool, np.random.default_rng(3), cfg)
    assert again.T_world_object.tobytes() == T.tobytes()  # same seed, same bytes


def test_drop_poses_do_not_overlap(fixture_set):
    _, records = fixture_set
    pool = records * 6
    T = sample_drop_poses(pool, np.random.default_rng(0), (0.1, 0.1), (0.37, 0.40))
    r = np.array([bounding_radius(rec) for rec in pool])
    for rec in records:  # the radius contains the mesh about the centre of mass
        assert bounding_radius(rec) == pytest.approx(np.linalg.norm(rec.load_mesh().vertices, axis=1).max())
    d = np.linalg.norm(T[:, None, :3, 3] - T[None, :, :3, 3], axis=-1)
    off = ~np.eye(len(pool), dtype=bool)
    assert np.all(d[off] >= (r[:, None] + r[None, :])[off] - 1e-9)
    assert np.all(T[:, 2, 3] >= 0.37)


def test_objects_that_leave_the_tray_are_removed(fixture_set):
    _, records = fixture_set
    cfg = ScenesConfig(drop_offset_m=[0.6, 0.0])
    drop = drop_objects(records, np.random.default_rng(0), cfg)
    assert not drop.kept.any() and set(drop.reasons) == {"left the tray"}
    # parked removed objects are out of every view
    assert np.all(drop.data.xpos[1:, 2] < -10)


def test_named_addresses_match_mujocos_and_a_missing_name_is_named(fixture_set):
    from datagen.mjcf import Named

    _, records = fixture_set
    drop = drop_objects(records, np.random.default_rng(0), ScenesConfig())
    m, named = drop.model, Named(drop.model)
    for k in range(len(records)):
        j = m.joint(f"obj{k}_joint")
        assert named.qpos(f"obj{k}_joint") == m.jnt_qposadr[j.id] and named.dof(f"obj{k}_joint") == m.jnt_dofadr[j.id]
        assert named.id("body", f"obj{k}") == m.body(f"obj{k}").id
    with pytest.raises(KeyError, match="no joint named 'obj99_joint'"):
        named.qpos("obj99_joint")


# --------------------------------------------------------------------------- pairs
def test_transferred_pair_lands_on_the_posed_mesh(fixture_set):
    _, records = fixture_set
    rng = np.random.default_rng(0)
    for rec in records:
        mesh = rec.load_mesh()
        p, fid = mesh.sample(50, return_index=True, seed=1)
        n = mesh.face_normals[fid]
        T = geo.make_transform(geo.random_rotations(rng, 1)[0], rng.uniform(-0.1, 0.1, 3))
        pw, _, nw, _ = transfer_pairs(T, p, p, n, n)
        posed = mesh.copy()
        posed.apply_transform(T)
        closest, dist, tri = posed.nearest.on_surface(pw)
        assert dist.max() < 1e-9
        assert np.all(np.sum(posed.face_normals[tri] * nw, axis=1) > 0.999)


def test_repaired_contacts_change_direction_and_are_not_antipodal():
    rng = np.random.default_rng(0)
    e = np.asarray(BOX_EXTENTS) / 2
    src = np.array([[-e[0], 0.0, 0.0], [-e[0], 0.005, 0.002]])
    src_n = np.array([[-1.0, 0, 0], [-1.0, 0, 0]])
    src_dir = np.array([[1.0, 0, 0], [1.0, 0, 0]])
    pool = rng.uniform(-1, 1, (400, 3)) * e
    axis = rng.integers(0, 3, 400)
    sign = rng.choice([-1.0, 1.0], 400)
    pool[np.arange(400), axis] = sign * e[axis]
    pool_n = np.zeros((400, 3))
    pool_n[np.arange(400), axis] = sign
    rows, q, nq = repair_contacts(
        src, src_n, src_dir, pool, pool_n, rng, min_width_m=0.002, max_width_m=0.08, antipodal_max=0.5, min_angle_deg=30.0
    )
    assert rows.tolist() == [0, 1]
    g = geo.normalize(q - src[rows])
    assert np.all(np.abs(g[:, 0]) <= np.cos(np.deg2rad(30)) + 1e-9)
    assert np.all(geo.antipodal_score(src[rows], q, src_n[rows], nq) < 0.5)
    w = np.linalg.norm(q - src[rows], axis=1)
    assert np.all((w >= 0.002) & (w <= 0.08))


def test_assign_kinds():
    label = np.array([1, 1, 0, 0], bool)
    tried = np.array([1, 1, 1, 0], bool)
    free = np.array([[0, 1], [0, 0], [1, 1], [1, 1]], bool)
    assert assign_kinds(label, tried, free).tolist() == [KIND_POSITIVE, KIND_COLLIDES, KIND_FAILED, 255]


def test_below_floor_matches_every_hand_vertex():
    from datagen.collision import rot_y
    from datagen.gripper import Gripper, collision_meshes

    g = Gripper()
    hand, finger = collision_meshes(g)
    rng = np.random.default_rng(0)
    p1 = rng.uniform(-0.1, 0.1, (40, 3))
    p1[:, 2] = rng.uniform(0.0, 0.15, 40)
    p2 = p1 + geo.normalize(rng.normal(size=(40, 3))) * rng.uniform(0.01, 0.08, (40, 1))
    width = np.linalg.norm(p2 - p1, axis=1)
    angles = geo.approach_angles(16)
    T0 = geo.grasp_frames(p1, p2, np.zeros(1))[:, 0]
    got = below_floor(g, T0, angles, width)
    left, right = g.finger_transforms(width)
    want = np.zeros_like(got)
    for a, Ra in enumerate(rot_y(angles)):
        Th = T0 @ Ra @ g.T_grasp_hand
        z = np.concatenate(
            [
                geo.transform_points(Th, hand.vertices[None].repeat(40, 0))[..., 2],
                geo.transform_points(Th @ left, finger.vertices[None].repeat(40, 0))[..., 2],
                geo.transform_points(Th @ right, finger.vertices[None].repeat(40, 0))[..., 2],
            ],
            1,
        )
        want[:, a] = z.min(1) < 0
    assert np.array_equal(got, want) and 0 < got.mean() < 1


@pytest.mark.parametrize("name", ["franka", "robotiq_2f85"])
def test_below_floor_decides_touching_poses_by_every_vertex(name):
    """Poses whose lowest vertex is 1e-7 m above or below the floor (inside the bounds' margin
    of error for a box, outside their margin of decision) come out as every vertex says."""
    from datagen.__main__ import compose
    from datagen.collision import rot_y
    from datagen.gripper import collision_meshes

    g = compose([f"gripper={name}"]).gripper.model()
    hand, finger = collision_meshes(g)
    rng = np.random.default_rng(3)
    n = 60
    p1 = rng.uniform(-0.1, 0.1, (n, 3))
    p2 = p1 + geo.normalize(rng.normal(size=(n, 3))) * rng.uniform(0.01, 0.08, (n, 1))
    width = np.linalg.norm(p2 - p1, axis=1)
    angles = geo.approach_angles(8)
    T0 = geo.grasp_frames(p1, p2, np.zeros(1))[:, 0]
    left, right = g.finger_transforms(width)

    def lowest(T0, a):
        Th = T0 @ rot_y(angles)[a] @ g.T_grasp_hand
        parts = [(Th, hand), (Th @ left, finger), (Th @ right, finger)]
        return np.min([geo.transform_points(T, m.vertices[None].repeat(n, 0))[..., 2].min(1) for T, m in parts], axis=0)

    for a in range(len(angles)):
        for gap in (1e-7, -1e-7):
            T = T0.copy()
            T[:, 2, 3] += gap - lowest(T0, a)
            got = below_floor(g, T, angles, width)[:, a]
            assert got.tolist() == [gap < 0] * n, (a, gap)
    # and at random heights, every pose as its vertices say
    T = T0.copy()
    T[:, 2, 3] = rng.uniform(0.0, 0.12, n)
    want = np.stack([lowest(T, a) < 0 for a in range(len(angles))], 1)
    got = below_floor(g, T, angles, width)
    assert np.array_equal(got, want) and 0 < got.mean() < 1


# --------------------------------------------------------------------------- shards
def synthetic_scene(rng, sid="scene-000000", M=7, A=4, V=2, shape=(6, 5, 4)):
    return {
        "id": sid,
        "attrs": {"seed": 123456789012345, "object_set": "fixture", "num_objects": 2},
        "arrays": {
            "objects/id": np.array(["box", "cylinder"], dtype=object),
            "objects/T_world_object": rng.normal(size=(2, 4, 4)),
            "objects/scale": np.array([1.0, 0.5], np.float32),
            "camera/K": geo.intrinsics(64, 48, 42),
            "camera/T_world_camera": rng.normal(size=(3, 4, 4)),
            "camera/depth": rng.random((3, 48, 64)).astype(np.float16),
            "volume/tsdf": rng.uniform(-1, 1, (V,) + shape).astype(np.float16),
            "volume/weight": rng.integers(0, 9, (V,) + shape).astype(np.uint8),
            "volume/frames": np.array([2, 4][:V], np.int16),
            "pairs/p1": rng.normal(size=(M, 3)).astype(np.float32),
            "pairs/p2": rng.normal(size=(M, 3)).astype(np.float32),
            "pairs/n1": rng.normal(size=(M, 3)).astype(np.float32),
            "pairs/n2": rng.normal(size=(M, 3)).astype(np.float32),
            "pairs/object": rng.integers(0, 2, M).astype(np.int16),
            "pairs/label": rng.integers(0, 2, M).astype(np.uint8),
            "pairs/kind": rng.integers(0, 4, M).astype(np.uint8),
            "pairs/quality": rng.random(M).astype(np.float32),
            "pairs/observed": rng.random((V, M)) > 0.5,
            "pairs/approach_free": rng.random((M, A)) > 0.5,
            "pairs/approach_angles": geo.approach_angles(A).astype(np.float32),
        },
        "group_attrs": {"volume": {"origin": np.array([-0.192, -0.192, -0.006]), "voxel_size_m": 0.003, "truncation_m": 0.005}},
    }


def test_shard_round_trips_exactly(tmp_path):
    rng = np.random.default_rng(0)
    scenes = [synthetic_scene(rng, "scene-000000"), synthetic_scene(rng, "scene-000001", M=0)]
    path = write_shard(tmp_path / "shard-00000.h5", scenes, "abc", attrs={"num_scenes": 2})
    assert not list(tmp_path.glob(".*tmp*"))
    with ShardReader(path) as r:
        assert r.scene_ids == ["scene-000000", "scene-000001"]
        assert r.attrs["kind"] == "scenes" and r.attrs["config_hash"] == "abc" and r.attrs["num_scenes"] == 2
        for want in scenes:
            got = r.read_scene(want["id"])
            assert got["attrs"] == want["attrs"]
            assert set(got["arrays"]) == set(want["arrays"])
            for k, v in want["arrays"].items():
                g = got["arrays"][k]
                assert g.dtype == v.dtype and g.shape == v.shape, k
                assert np.array_equal(g, v), k
            for k, v in want["group_attrs"]["volume"].items():
                assert np.array_equal(got["group_attrs"]["volume"][k], v)
        t, w = r.read_volume("scene-000000", 1)
        assert np.array_equal(t, scenes[0]["arrays"]["volume/tsdf"][1])
        assert np.array_equal(w, scenes[0]["arrays"]["volume/weight"][1])
    with pytest.raises(ValueError, match="without scenes"):
        write_shard(tmp_path / "shard-00001.h5", [], "abc")
    assert not (tmp_path / "shard-00001.h5").exists()


def test_reader_refuses_unknown_schema_version(tmp_path):
    import h5py

    path = write_shard(tmp_path / "shard-00000.h5", [synthetic_scene(np.random.default_rng(0))], "abc")
    with h5py.File(path, "a") as f:
        f.attrs["schema_version"] = 999
    with pytest.raises(SchemaError, match="schema_version 999 is not supported"):
        ShardReader(path)
    with h5py.File(path, "a") as f:
        f.attrs["schema_version"] = 1
        f.attrs["kind"] = "labels"
    with pytest.raises(SchemaError, match="expected 'scenes'"):
        ShardReader(path)


def test_documented_datasets(stage_run):
    """Every dataset the stage writes is in DATASETS['scenes'] and in the dataset document."""
    doc = (Path(__file__).resolve().parents[1] / "docs" / "dataset-format.md").read_text()
    section = doc.split("<!-- section: scenes -->")[1].split("<!-- end: scenes -->")[0]
    table = DATASETS["scenes"]
    for name in table:
        assert f"`{name}`" in section, name
    with ShardReader(next((stage_run / "scenes" / "fixture").glob("shard-*.h5"))) as r:
        written = set(r.read_scene(r.scene_ids[0])["arrays"])
    assert written <= set(table), written - set(table)


# --------------------------------------------------------------------------- the stage
def test_stage_end_to_end(stage_run):
    from datagen.catalog import load_catalog

    folder = stage_run / "scenes" / "fixture"
    index = read_index(folder)
    assert [s["path"] for s in index["shards"]] == ["shard-00000.h5", "shard-00001.h5"]
    assert index["totals"]["scenes"] == 2 and index["totals"]["volumes"] == 4
    meshes = {r.id: r.load_mesh() for r in load_catalog(stage_run / "meshes" / "fixture")}
    kinds_seen = set()
    for entry in index["shards"]:
        path = folder / entry["path"]
        assert entry["sha256"] == sha256_file(path)
        with ShardReader(path) as r:
            for sid in r.scene_ids:
                s = r.read_scene(sid)
                a = s["arrays"]
                K = len(a["objects/id"])
                assert s["attrs"]["num_objects"] == K > 0
                assert a["volume/tsdf"].shape == (2, 64, 64, 48) and a["volume/frames"].tolist() == [2, 4]
                assert a["camera/T_world_camera"].shape == (4, 4, 4)
                kind = a["pairs/kind"]
                kinds_seen |= set(kind.tolist())
                assert np.array_equal(a["pairs/label"], (kind == KIND_POSITIVE).astype(np.uint8))
                free = a["pairs/approach_free"]
                # kind 2 may have free angles: physically failed ones (test_scene_kinds_follow_the_per_angle_labels)
                assert np.all(free[kind == KIND_POSITIVE].any(1))
                assert a["pairs/observed"].shape == (2, len(kind))
                # more frames observe at least as much on average
                assert a["pairs/observed"][1].sum() >= a["pairs/observed"][0].sum() * 0.8
                # every contact lies on its posed object (the fixture cylinder's contacts are on the
                # analytic cylinder, its mesh a 48-gon: 4e-5 m chord error)
                for k in range(K):
                    sel = a["pairs/object"] == k
                    m = meshes[str(a["objects/id"][k])].copy()
                    m.apply_transform(a["objects/T_world_object"][k])
                    for p in ("pairs/p1", "pairs/p2"):
                        _, d, _ = m.nearest.on_surface(a[p][sel].astype(np.float64))
                        assert d.max() < 1e-4
                # the volume's documented layout: the floor (z = 0) is the zero crossing
                v = s["group_attrs"]["volume"]
                assert np.allclose(v["origin"], [-0.192, -0.192, -0.012])
    assert {KIND_POSITIVE, KIND_FAILED, 3} <= kinds_seen


def test_rerun_skips_finished_shards_and_is_deterministic(stage_run, fixture_set, tmp_path):
    import shutil

    from datagen.__main__ import main
    from datagen.units import Manifest

    folder = stage_run / "scenes" / "fixture"
    before = {p.name: p.stat().st_mtime_ns for p in folder.glob("shard-*.h5")}
    assert main(["stage=scenes", f"out={stage_run}", *BASE]) == 0
    assert {p.name: p.stat().st_mtime_ns for p in folder.glob("shard-*.h5")} == before
    assert Manifest(folder / "manifest.jsonl").read()[-1]["status"] == "done"
    # a second output root with the same seed gives the same arrays
    other = tmp_path / "again"
    shutil.copytree(stage_run / "meshes", other / "meshes")
    shutil.copytree(stage_run / "labels", other / "labels")
    assert main(["stage=scenes", f"out={other}", *BASE, "scenes.num_scenes=1"]) == 0
    with ShardReader(folder / "shard-00000.h5") as a, ShardReader(other / "scenes/fixture/shard-00000.h5") as b:
        sa, sb = a.read_scene("scene-000000"), b.read_scene("scene-000000")
        assert sa["attrs"] == sb["attrs"]
        for k in sa["arrays"]:
            assert np.array_equal(sa["arrays"][k], sb["arrays"][k]), k


def test_scenes_whose_objects_all_fall_out_are_skipped(fixture_set, tmp_path):
    import shutil

    from datagen.__main__ import main
    from datagen.units import Manifest

    out, _ = fixture_set
    shutil.copytree(out / "meshes", tmp_path / "meshes")
    shutil.copytree(out / "labels", tmp_path / "labels")
    assert (
        main(["stage=scenes", f"out={tmp_path}", *BASE, "scenes.num_scenes=1", "scenes.drop_offset_m=[0.6,0.0]"]) == 1
    )  # its only scene skipped: nothing made
    folder = tmp_path / "scenes" / "fixture"
    assert not list(folder.glob("shard-*.h5"))  # never written empty
    rows = Manifest(folder / "manifest.jsonl").read()
    assert rows[-1]["status"] == "skipped" and "left the scene" in rows[-1]["error"]
    assert read_index(folder)["totals"]["scenes"] == 0


def test_missing_labels_is_a_clear_error(tmp_path, capsys):
    from datagen.__main__ import main

    make_fixture_set(tmp_path, pairs=2)
    shutil_rm = __import__("shutil").rmtree
    shutil_rm(tmp_path / "labels")
    assert main(["stage=scenes", f"out={tmp_path}", *BASE]) == 1
    assert "run `python -m datagen stage=label" in capsys.readouterr().err


def test_preview_writes_pngs(stage_run):
    from datagen.__main__ import main

    assert main(["stage=preview", f"out={stage_run}", *BASE, "scenes.preview_scenes=1"]) == 0
    pngs = sorted((stage_run / "preview" / "fixture").glob("*.png"))
    assert [p.name for p in pngs] == ["scene-000000_depth.png", "scene-000000_surface.png", "scene-000000_tsdf.png"]
    import imageio.v3 as iio

    for p in pngs:
        img = iio.imread(p)
        assert img.ndim == 3 and img.shape[0] > 300 and img[..., :3].std() > 10  # drawn, not blank


def test_config_checks():
    cfg = Config()
    cfg.scenes.compression = "zstd"
    cfg.scenes.drop_offset_m = [0.0]
    keys = [k for k, _ in cfg.check()]
    assert "scenes.compression" in keys and "scenes.drop_offset_m" in keys


def test_scene_collisions_match_one_checker_over_the_whole_scene(fixture_set):
    """Floor plane, cached wall and per-object checkers give what one checker of the whole scene
    (floor as a thick convex slab) gives, for every checked pair and angle."""

    from datagen.pairs import scene_pairs
    from datagen.stages.scenes import load_labels

    out, records = fixture_set
    cfg = Config()
    cfg.objects.name = "fixture"
    cfg.out = str(out)
    cfg.scenes.check_negatives = True
    pool = [records[0], records[1], records[0], records[1]]
    drop = drop_objects(pool, np.random.default_rng(5), cfg.scenes)
    labels = {r.id: load_labels(out / "labels" / "fixture" / f"{r.id}.h5") for r in records}
    gripper = cfg.gripper.model()
    pairs = scene_pairs(cfg, pool, labels, drop, np.random.default_rng(0), gripper)
    p1, p2 = pairs["p1"].astype(np.float64), pairs["p2"].astype(np.float64)
    T0 = pairs["T0"]
    # T0 is a grasp frame of the pair: origin at the midpoint, y along the grasp axis.
    np.testing.assert_allclose(T0[:, :3, 3], 0.5 * (p1 + p2), atol=1e-6)
    axis = (p2 - p1) / np.linalg.norm(p2 - p1, axis=1, keepdims=True)
    np.testing.assert_allclose(np.abs(np.sum(T0[:, :3, 1] * axis, axis=1)), 1.0, atol=1e-5)
    want = scene_fcl_free(cfg, pool, drop, pairs, gripper)
    assert np.array_equal(pairs["approach_free"], want)
    assert 0.05 < want.mean() < 0.95


def scene_fcl_free(cfg, pool, drop, pairs, gripper):
    """Plain FCL's answer for every (pair, angle) of ``pairs`` against the whole scene: floor
    slab, tray walls and every object."""
    import trimesh

    from datagen.collision import HandCollisionChecker
    from datagen.mjcf import tray_walls

    ref = HandCollisionChecker(gripper, cover_spacing_m=0.02)
    walls, walls_T = tray_walls(drop.model)
    slab = [trimesh.creation.box(extents=(1.2, 1.2, 0.4))]
    meshes = [slab] + walls + [pool[k].load_mesh() for k in range(len(pool))]
    transforms = [geo.translation([0, 0, -0.2])] + walls_T + list(drop.T_world_object)
    ref.set_environment(meshes, transforms)
    p1, p2 = pairs["p1"].astype(np.float64), pairs["p2"].astype(np.float64)
    width = np.minimum(np.linalg.norm(p2 - p1, axis=1) + 2 * cfg.gripper.clearance_m, gripper.max_opening_m)
    return ~ref.grasp_collisions(pairs["T0"], pairs["angles"], width)


def test_label_files_are_read_once_per_process_until_rewritten(fixture_set, tmp_path):
    """The scene stage keeps each label file it read (every shard reads the whole set's): the
    same dict again, its arrays read-only, and a file rewritten is read anew; the settings it
    was read under (the run's label hash) are part of what is kept."""
    import shutil

    from datagen.stages.scenes import cached_labels, load_labels
    from tests.scene_fixtures import write_label_file

    out, records = fixture_set
    rec = records[0]
    path = tmp_path / f"{rec.id}.h5"
    shutil.copy(out / "labels" / "fixture" / f"{rec.id}.h5", path)
    first = cached_labels(path)
    assert cached_labels(path) is first
    for k, v in load_labels(path).items():
        assert np.array_equal(first[k], v) and not first[k].flags.writeable, k
    with pytest.raises(ValueError):
        first["label"][0] = not first["label"][0]
    assert cached_labels(path, label_hash="another-run") is not first
    lab = load_labels(path)
    keep = np.arange(len(lab["p1"])) % 2 == 0
    write_label_file(
        path, rec.id, lab["p1"][keep], lab["p2"][keep], lab["n1"][keep], lab["n2"][keep],
        label=lab["label"][keep], tried=lab["tried"][keep], angles=len(lab["approach_angles"]),
    )  # fmt: skip
    again = cached_labels(path)
    assert again is not first and len(again["p1"]) == keep.sum() < len(first["p1"])


def test_scene_takes_the_own_object_answer_of_labels_made_under_its_settings(fixture_set, tmp_path):
    """A label file made under this run's label settings carries the analysis' answer for the
    hand against its own object (``collision_free``), and the scene takes it in place of asking
    again; one made under other settings does not, and the scene asks. A stored answer that says
    "collides" where the scene's FCL says free shows which one was used."""
    from datagen.pairs import object_checker, scene_pairs
    from datagen.stages.scenes import load_labels
    from labeling.antipodal import finger_opening
    from tests.scene_fixtures import write_label_file

    out, records = fixture_set
    cfg = Config()
    cfg.scenes.check_negatives = True
    cfg.scenes.repaired_per_object = 0
    gripper = cfg.gripper.model()
    label_hash = cfg.hash("label")
    rng = np.random.default_rng(4)
    marked = {}
    for rec in records:
        lab = load_labels(out / "labels" / "fixture" / f"{rec.id}.h5")
        a = lab["approach_angles"].astype(np.float64)
        checker = object_checker(gripper, rec, cfg.analyze.collision_geometry, cfg.analyze.cover_spacing_m)
        T0 = geo.grasp_frames(lab["p1"], lab["p2"], np.zeros(1))[:, 0]
        own = ~checker.grasp_collisions(T0, a, finger_opening(lab["width_m"], cfg.gripper.clearance_m, gripper.max_opening_m))
        mark = own & (rng.random(own.shape) < 0.3)  # free for FCL, said to collide
        marked[rec.id] = mark
        for name, h in (("same", label_hash), ("other", "another-run")):
            write_label_file(
                tmp_path / name / f"{rec.id}.h5", rec.id, lab["p1"], lab["p2"], lab["n1"], lab["n2"],
                label=lab["label"], tried=lab["tried"], angles=len(a), config_hash=h, collision_free=own & ~mark,
            )  # fmt: skip
    pool = [records[0], records[1], records[0], records[1]]
    drop = drop_objects(pool, np.random.default_rng(5), cfg.scenes)
    same = {r.id: load_labels(tmp_path / "same" / f"{r.id}.h5", gripper, label_hash) for r in records}
    other = {r.id: load_labels(tmp_path / "other" / f"{r.id}.h5", gripper, label_hash) for r in records}
    assert all("collision_free" in v for v in same.values()) and not any("collision_free" in v for v in other.values())
    asked = scene_pairs(cfg, pool, other, drop, np.random.default_rng(0), gripper)
    taken = scene_pairs(cfg, pool, same, drop, np.random.default_rng(0), gripper)
    want = scene_fcl_free(cfg, pool, drop, asked, gripper)
    assert np.array_equal(asked["approach_free"], want)
    # the stored answer, rows in the order scene_pairs emits them (kept objects, tried rows)
    stored = np.concatenate([marked[pool[k].id][same[pool[k].id]["tried"]] for k in np.flatnonzero(drop.kept)])
    assert stored.any() and (want & stored).any()
    assert np.array_equal(taken["approach_free"], want & ~stored)


def test_scene_kinds_follow_the_per_angle_labels(fixture_set):
    """A transferred pair is positive only with an angle both physically good in the label
    file and free in the scene; the fixture's positives fail at some angles, so a stage that
    took any free angle would fail this test."""
    from datagen.pairs import KIND_REPAIRED, scene_pairs
    from datagen.stages.scenes import load_labels

    out, records = fixture_set
    cfg = Config()
    cfg.objects.name = "fixture"
    cfg.out = str(out)
    pool = [records[0], records[1], records[0], records[1]]
    drop = drop_objects(pool, np.random.default_rng(5), cfg.scenes)
    labels = {r.id: load_labels(out / "labels" / "fixture" / f"{r.id}.h5") for r in records}
    pairs = scene_pairs(cfg, pool, labels, drop, np.random.default_rng(0), cfg.gripper.model())
    good, positive = [], []
    for k in np.flatnonzero(drop.kept):  # the order scene_pairs emits labelled pairs in
        lab = labels[pool[k].id]
        rows = np.flatnonzero(lab["tried"])
        t, s = lab["physics/trials"][rows], lab["physics/success"][rows]
        good.append((t > 0) & (s >= cfg.label.quality_threshold * np.maximum(t, 1)))
        positive.append(lab["label"][rows])
    good, positive = np.concatenate(good), np.concatenate(positive)
    sel = pairs["kind"] != KIND_REPAIRED
    kind, free = pairs["kind"][sel], pairs["approach_free"][sel]
    assert len(kind) == len(good)
    assert np.all((free & good)[kind == KIND_POSITIVE].any(1))
    assert not np.any((free & good)[kind == KIND_COLLIDES].any(1))
    assert np.all(kind[~positive] == KIND_FAILED) and np.all(kind[positive] != KIND_FAILED)
    # the case that tells the rules apart is there: positives with a free but failed angle
    assert np.any(positive & (free & ~good).any(1))
    assert (kind == KIND_FAILED).sum() >= 0.2 * len(kind)  # physically failed pairs are common


def test_kinds_need_one_angle_both_physically_good_and_free_in_the_scene():
    from datagen.pairs import KIND_COLLIDES, KIND_FAILED, KIND_POSITIVE, assign_kinds

    label = np.array([True, True, False, False])
    tried = np.array([True, True, True, False])
    free = np.array([[False, True], [True, True], [True, True], [True, True]])
    good = np.array([[True, False], [False, True], [False, False], [False, False]])
    kind = assign_kinds(label, tried, free, good)
    # pair 0 held only at angle 0, which collides in the scene; pair 1 held at a free angle
    assert kind.tolist() == [KIND_COLLIDES, KIND_POSITIVE, KIND_FAILED, 255]
    assert assign_kinds(label, tried, free).tolist()[:2] == [KIND_POSITIVE, KIND_POSITIVE]


def test_label_file_angles_stand_for_the_analysis_evenly_spaced_angles():
    """A label file stores the analysis' approach angles as float32; the scene stage asks its
    collision checks at the angles they stand for (geo.approach_angles, exactly evenly spaced,
    the poses the analysis asked), which the checkers' certificates paint as runs of angles; the
    float32 values are not evenly spaced to float64 precision and would be tried one by one.
    Angles that are not those rounded are taken as stored."""
    from datagen.collision.certificates import _Painter
    from datagen.pairs import analysis_angles

    nominal = geo.approach_angles(64)
    stored = nominal.astype(np.float32)
    assert not np.array_equal(stored.astype(np.float64), nominal)
    a = analysis_angles(stored)
    assert a.dtype == np.float64 and np.array_equal(a, nominal)
    assert _Painter(a).uniform and not _Painter(stored.astype(np.float64)).uniform
    for other in (geo.approach_angles(64, np.pi).astype(np.float32), stored[:-1], np.float32([0.1, 0.2, 0.4])):
        b = analysis_angles(other)
        assert b.dtype == np.float64 and np.array_equal(b, other.astype(np.float64))
