"""eval.on_no_grasp: what the eval does at a "no grasp" stop beside the plain protocol
(training/nograsp.py): the blocking neighbour and its grasp, the push off the wall in MuJoCo, and
stage=eval with each option reported apart from the plain figures, which stay unchanged."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from datagen import geometry as geo
from datagen.__main__ import main
from datagen.config import Config, stage_hash
from tests.test_eval import eval_args, small_cfg

# demo set, objects.count=3: 0 a box (5.9 x 8.9 x 12 cm), 1 a cylinder (3.35 cm across, 10 cm
# tall), 2 a sphere (6.8 cm)


@pytest.fixture(scope="module")
def object_set(tmp_path_factory):
    out = tmp_path_factory.mktemp("nograsp")
    assert main(["stage=meshes", "objects=demo", "objects.count=3", f"out={out}", "executor=serial", "progress=false"]) == 0
    return out


def placed(object_set, which, xy):
    """(cfg, records, world) with demo objects ``which`` upright at ``xy`` on the tray floor."""
    from datagen.catalog import load_catalog
    from datagen.world import ClutterWorld

    cfg = small_cfg(object_set)
    recs = [load_catalog(Path(object_set) / "meshes" / "demo")[i] for i in which]
    pos = np.array([[x, y, 0.5 * r.extents_m[2]] for (x, y), r in zip(xy, recs, strict=True)])
    T = geo.make_transform(np.broadcast_to(np.eye(3), (len(xy), 3, 3)), pos)
    return cfg, recs, ClutterWorld(recs, T, np.ones(len(xy), bool), cfg)


def test_the_neighbour_is_the_object_in_the_blocked_fingers_way_and_its_grasp_is_found(object_set):
    from training.detector import AntipodalScorer, PairDetector, top_down_angles
    from training.evaluate import AttemptResult, Evaluator
    from training.nograsp import blocking_object, focus_box

    # the box with the cylinder 8 mm beside its +x face: closing across the box along x puts a
    # finger where the cylinder stands, at every approach angle about that axis
    box_half = 0.5 * 0.058613143
    cfg, recs, w = placed(object_set, [0, 1], [(0.0, 0.0), (box_half + 0.0168 + 0.008, 0.0)])
    try:
        det = PairDetector(AntipodalScorer(), w.gripper, cfg.eval)
        ev = Evaluator(w, det, "single", cfg)
        cfg.eval.frames = 3
        ev.frames = 3
        ev.acquire(np.random.default_rng(0))  # the views fused into ev.volume
        vol = ev._grid()
        z = 0.08
        frames = geo.grasp_frames(np.array([[-box_half, 0, z]]), np.array([[box_half, 0, z]]), top_down_angles(8))
        opening = np.array([0.058613143 + cfg.eval.width_margin_m])
        b = blocking_object(w, vol, det.points, (frames, opening))
        assert b["object"] == 1 and b["candidate"] == 0 and b["votes"].get(1, 0) > 0 and 0 not in b["votes"]
        # a candidate the other way round (across the box along y is wider than the hand: along x
        # from the free side only) is blocked by nothing else: no neighbour
        assert blocking_object(w, vol, det.points, None)["object"] == -1
        # the detector restricted to the neighbour's region grasps only the neighbour
        inside = focus_box(w, 1)
        assert inside(w.object_poses()[[1], :3, 3])[0] and not inside(w.object_poses()[[0], :3, 3])[0]
        det.focus = inside
        g = det.detect(vol)
        det.focus = None
        assert len(g) >= 1 and 0 < g.stats["in_focus"] < det.detect(vol).stats["pairs"]
        assert inside(0.5 * (g.p1 + g.p2)).all()
        # a stop whose best candidate is that blocked one: the eval goes on by grasping the
        # cylinder (executed in MuJoCo), then the box, now free, with the plain attempts
        cfg.eval.on_no_grasp = "neighbour"
        stop = AttemptResult(False, 3, 0.0, blocked=(frames, opening))
        after = ev._go_on(np.random.default_rng(1), stop, 0, 6, cfg.eval.max_failures)
        act = after["actions"][0]
        assert act["action"] == "neighbour" and act["done"] and act["object"] == recs[1].id and act["tried"] == [recs[1].id]
        first = after["attempts"][0]
        assert first["on_no_grasp"] == "neighbour" and first["target_id"] == recs[1].id and "detect_s" not in first
        assert first["success"] and act["success"] and act["resolved"]
        assert after["cleared"] == sum(a["success"] for a in after["attempts"]) == 2
        assert after["end"] == "cleared" and after["left"] == 0 and after["stops"] == 1
    finally:
        w.close()


def test_a_view_along_the_approach_shows_the_space_that_alone_blocked_the_best_candidate(object_set):
    from training.detector import AntipodalScorer, PairDetector, top_down_angles
    from training.evaluate import AttemptResult, Evaluator
    from training.nograsp import unobserved_view

    # the box alone, seen once from +x at 45 degrees: the space beside its -x face lies in its
    # shadow, so closing across the box along x (top-down) puts a finger in space no view saw
    box_half = 0.5 * 0.058613143
    cfg, recs, w = placed(object_set, [0], [(0.0, 0.0)])
    try:
        det = PairDetector(AntipodalScorer(), w.gripper, cfg.eval)
        ev = Evaluator(w, det, "single", cfg)
        T_wc = geo.look_at([0.4, 0.0, 0.46], [0.0, 0.0, 0.06])
        w.set_hand(T_wc @ geo.invert(w.T_hand_camera), w.gripper.max_opening_m)
        ev.volume.reset()
        depth, T = w.render_depth(np.random.default_rng(0))
        ev.volume.integrate(depth, w.K, T)
        vol = ev._grid()
        z = 0.08
        frames = geo.grasp_frames(np.array([[-box_half, 0, z]]), np.array([[box_half, 0, z]]), top_down_angles(8))
        opening = np.array([0.058613143 + cfg.eval.width_margin_m])
        v = unobserved_view(vol, det.points, (frames, opening), cfg.camera)
        assert v["candidate"] == 0 and v["unobserved_points"] > 0
        assert v["target"][0] < -box_half and vol.observed(v["target"][None])[0] < 0.5  # in the shadow, unseen
        # looked at from back along that pose's approach, tilted up to the camera's largest polar
        # angle (45 degrees) where lower, from the radius range's middle (0.6 m)
        eye = v["T_world_camera"][:3, 3]
        d = eye - v["target"]
        back = -frames[0, v["angle"], :3, 2]
        assert np.linalg.norm(d) == pytest.approx(0.6) and np.degrees(np.arccos(d[2] / 0.6)) <= 45.0 + 1e-6
        assert np.degrees(np.arccos(np.clip(back[2], -1, 1))) > 45.0  # this pose's approach is lower: tilted up
        np.testing.assert_allclose(d[:2] / np.linalg.norm(d[:2]), back[:2] / np.linalg.norm(back[:2]), atol=1e-9)
        np.testing.assert_allclose(v["T_world_camera"][:3, 2], -d / 0.6, atol=1e-9)  # looking at the target
        # a candidate whose fingers go through the box's seen top face (opened 2 cm at its middle)
        # cannot be freed by a view
        inside = geo.grasp_frames(np.array([[-0.01, 0, z]]), np.array([[0.01, 0, z]]), top_down_angles(8))
        miss = unobserved_view(vol, det.points, (inside, np.array([0.02])), cfg.camera)
        assert miss["candidate"] == -1 and "unobserved space alone" in miss["reason"]
        assert unobserved_view(vol, det.points, None, cfg.camera)["candidate"] == -1
        # a stop whose best candidate is the shadowed one: the eval takes that view, fuses it, and
        # the same detector's grasp lifts the box (executed in MuJoCo)
        cfg.eval.on_no_grasp = "view"
        stop = AttemptResult(False, 1, 0.0, blocked=(frames, opening))
        after = ev._go_on(np.random.default_rng(1), stop, 0, 3, cfg.eval.max_failures)
        act = after["actions"][0]
        assert act["action"] == "view" and act["done"] and act["blocked_candidate"] == 0
        np.testing.assert_allclose(act["camera"], np.round(eye, 4), atol=1e-4)
        assert ev._grid().observed(v["target"][None])[0] > 0.5  # the extra view saw it
        first = after["attempts"][0]
        assert first["on_no_grasp"] == "view" and first["target_id"] == recs[0].id and first["success"]
        assert after["end"] == "cleared" and after["left"] == 0
        # the pretrained Contact-GraspNet reads its own views: the option does nothing for it
        det.reads_views = True
        info, best = ev._view(stop, np.random.default_rng(2))
        assert not info["done"] and best is None and "its own depth views" in info["reason"]
    finally:
        w.close()


def test_a_push_moves_an_object_off_the_wall_in_mujoco(object_set):
    from datagen.collision import HandCollisionChecker
    from training.nograsp import NEAR_WALL_M, free_descent, push_frames, push_start

    # the sphere 16 mm from the -x wall's inner face; the box in the middle of the tray is at no wall
    half = 0.192
    r = 0.5 * 0.067712573
    cfg, recs, w = placed(object_set, [2, 0], [(-half + 0.016 + r, 0.05), (0.05, -0.05)])
    try:
        st = push_start(w)
        assert st["at_wall"] == 1 and st["object"] == 0 and st["gap_m"] == pytest.approx(0.016, abs=2e-3)
        assert st["gap_m"] <= NEAR_WALL_M
        np.testing.assert_allclose(st["normal"], [1.0, 0.0, 0.0])
        T = st["T_world_grasp"]
        assert T[:3, 2] @ [0, 0, -1] == pytest.approx(1.0) and T[0, 3] > -half  # straight down, inside the tray
        # every start the search offers for it that a check calls free is free (and one is not:
        # at the sphere's middle the closed fingers cannot fit between it and the wall)
        starts = push_frames(w, 0, st["normal"])
        free = free_descent(w, HandCollisionChecker(w.gripper), starts)
        assert free.any() and not free[0]
        # an object the wall blocked the candidates of comes first, wherever it stands: the box
        # in the middle is pushed towards the tray's centre from its nearest wall (-y)
        st_box = push_start(w, [1])
        assert st_box["object"] == 1 and st_box["at_wall"] == 2 and st_box["gap_m"] > NEAR_WALL_M
        np.testing.assert_allclose(st_box["normal"], [0.0, 1.0, 0.0])
        x0 = w.object_poses()[0, 0, 3]
        res = w.push(T, 0.04, st["normal"])
        assert res["finite"] and res["moved_m"][0, 0] > 0.01 and w.object_poses()[0, 0, 3] > x0 + 0.01
        assert abs(res["moved_m"][1]).max() < 0.005  # the box in the middle was not touched
        assert w.finger_gap() <= 0.01  # the fingers were closed
    finally:
        w.close()
    # the sphere 4 mm from the wall, closed across along x: the finger on the wall side stands
    # where the wall is, so the screen says the wall blocked that candidate, and whose it is
    from training.approach import GripperPoints
    from training.detector import top_down_angles
    from training.evaluate import Evaluator
    from training.nograsp import wall_blocked_objects

    cfg, recs, w = placed(object_set, [2, 1], [(-half + 0.004 + r, 0.0), (0.08, 0.08)])
    try:
        ev = Evaluator(w, None, "single", cfg)
        ev.volume.reset()
        for _ in range(2):  # two views fused from above
            depth, T_wc = w.render_depth(np.random.default_rng(0))
            ev.volume.integrate(depth, w.K, T_wc)
        c = w.object_poses()[0, :3, 3]
        frames = geo.grasp_frames((c - [r, 0, 0])[None], (c + [r, 0, 0])[None], top_down_angles(8))
        gp = GripperPoints(w.gripper, cfg.eval.point_spacing_m)
        blocked = (frames, np.array([2 * r + cfg.eval.width_margin_m]))
        assert wall_blocked_objects(w, ev._grid(), gp, blocked) == [0]
        across_y = geo.grasp_frames((c - [0, r, 0])[None], (c + [0, r, 0])[None], top_down_angles(8)[3:5])
        assert wall_blocked_objects(w, ev._grid(), gp, (across_y, blocked[1])) == []  # along the wall: free of it
        assert wall_blocked_objects(w, ev._grid(), gp, None) == []
    finally:
        w.close()
    # nothing at a wall: no push
    cfg, recs, w = placed(object_set, [2], [(0.0, 0.0)])
    try:
        st = push_start(w)
        assert st["object"] == -1 and st["at_wall"] == 0 and st["T_world_grasp"] is None
    finally:
        w.close()


def test_an_object_against_the_wall_is_pushed_off_it_from_its_top_in_mujoco(object_set):
    """eval.push_from=side_top: the sphere 1 mm from the -x wall leaves the closed fingers no room
    beside it (no side start); from its top, the fingers' lowest point pressed 4 mm below the
    surface under them on its wall side, the push rolls it off the wall in MuJoCo."""
    from training.nograsp import TOP_CLEAR_M, TOP_PRESS_M, push_start, top_frames

    half, r = 0.192, 0.5 * 0.067712573
    cfg, recs, w = placed(object_set, [2], [(-half + 0.001 + r, 0.0)])
    try:
        side = push_start(w)
        assert side["at_wall"] == 1 and side["object"] == -1 and side["start"] is None
        st = push_start(w, top=True)
        assert st["object"] == 0 and st["start"] == "top"
        np.testing.assert_allclose(st["normal"], [1.0, 0.0, 0.0])
        pressed, above = top_frames(w, 0, st["normal"])
        assert len(pressed) == len(above) > 0
        np.testing.assert_allclose(above[:, 2, 3] - pressed[:, 2, 3], TOP_PRESS_M + TOP_CLEAR_M)
        T = st["T_world_grasp"]
        c = w.object_poses()[0, :3, 3]
        assert (
            T[0, 3] < c[0] and T[2, 3] - 0.0088 < c[2] + r
        )  # on the wall side, the pads (8.8 mm below the tip centre) below its top
        res = w.push(T, 0.04, st["normal"])
        assert res["finite"] and res["moved_m"][0, 0] > 0.01  # off the wall by more than a centimetre
        assert w.finger_gap() <= 0.01
    finally:
        w.close()


@pytest.mark.parametrize(
    "key, other, extra, extra_value, bad, hint",
    [
        ("on_no_grasp", "push", "push_m", 0.05, "wiggle", "neighbour"),
        ("push_from", "side_top", "push_m", 0.05, "above", "side_top"),
        ("unobserved", "far_free", "unobserved_margin_m", 0.03, "free", "far_free"),
    ],
)
def test_the_option_is_in_the_eval_hash_only_away_from_its_default(key, other, extra, extra_value, bad, hint):
    """An eval option and its parameter: an eval made before them hashes the same, either away
    from its default changes the hash, and an unknown value is refused naming the choices."""
    from datagen.config import stage_hash_of

    cfg = Config()
    d = cfg.to_dict()
    base = stage_hash(cfg, "eval")
    del d["eval"][key], d["eval"][extra]
    assert stage_hash_of("eval", d) == base  # an eval made before the option hashes the same
    default, default_extra = getattr(cfg.eval, key), getattr(cfg.eval, extra)
    setattr(cfg.eval, key, other)
    assert stage_hash(cfg, "eval") != base and not cfg.eval.check()
    setattr(cfg.eval, key, default)
    setattr(cfg.eval, extra, extra_value)
    assert stage_hash(cfg, "eval") != base
    setattr(cfg.eval, extra, default_extra)
    setattr(cfg.eval, key, bad)
    assert any(k == f"eval.{key}" and hint in m for k, m in cfg.eval.check())


@pytest.mark.slow
@pytest.mark.parametrize("option", ["neighbour", "view", "push"])
def test_stage_eval_reports_the_option_beside_unchanged_plain_figures(object_set, option):
    # the analytic detector with one candidate and two approach angles stops on 3 objects of the
    # demo set; the plain run and the run with the option give the same plain figures
    out = Path(object_set)
    common = [
        "eval.frames=2",
        "eval.rounds=1",
        "eval.object_counts=[3]",
        "eval.methods=[antipodal]",
        "eval.min_candidates=1",
        "eval.max_candidates=1",
        "eval.approach_angles=2",
        "eval.strip=false",
        "eval.failure_strips=0",
        "eval.ceiling=false",
    ]
    assert main(eval_args(out, *common, f"eval.name=plain-{option}")) == 0
    assert main(eval_args(out, *common, f"eval.on_no_grasp={option}", f"eval.name={option}")) == 0
    plain = json.loads((out / "eval" / f"plain-{option}" / "results.json").read_text())
    res = json.loads((out / "eval" / option / "results.json").read_text())
    assert "on_no_grasp" not in plain and res["config_hash"] != plain["config_hash"]
    assert res["aggregates"] == plain["aggregates"] and res["single_grasp"] == plain["single_grasp"]
    for a, b in zip(plain["rounds"], res["rounds"], strict=True):
        for name, v in a["variants"].items():
            mine = dict(res_v := b["variants"][name])
            after = mine.pop("after_stop", None)
            assert mine == v  # the plain round, byte for byte
            assert (after is not None) == (v["end"] == "no_grasp" and v["left"] > 0)
            if after is not None:
                assert after["option"] == option and after["stops"] == len(after["actions"]) >= 1
                assert after["actions"][0]["action"] == option
                assert after["left"] <= v["left"] and after["cleared"] + v["cleared"] <= v["objects"]
                assert res_v["objects"] == v["objects"]
    stopped = [v for r in plain["rounds"] for v in r["variants"].values() if v["end"] == "no_grasp" and v["left"]]
    stopped += [v for r in plain["rounds"] for v in r["single_grasp"].values() if v["no_grasp"]]
    assert stopped, "the setting must produce a stop to exercise the option"
    tot = res["on_no_grasp"]
    assert tot["option"] == option
    if any(v["end"] == "no_grasp" and v["left"] for r in plain["rounds"] for v in r["variants"].values()):
        c = tot["variants"]["antipodal"]["clutter_removal"]
        assert c["rounds"] == 1 and c["GCR_plain"]["k"] == c["cleared_plain"] <= c["cleared_with_option"]
        assert c["resolved"]["n"] == c["actions"] and c["GCR_with_option"]["n"] == c["objects"] == 3
    report = (out / "eval" / option / "report.md").read_text()
    assert f"eval.on_no_grasp={option}" in report and "GCR with the option" in report


@pytest.mark.slow
def test_stage_eval_with_unseen_space_far_from_surfaces_free(object_set):
    """``eval.unobserved=far_free`` reaches the volume the screen reads (its margin), and a
    stage eval with it runs the same seeded scenes under another config hash."""
    from datagen.catalog import load_catalog
    from datagen.world import ClutterWorld
    from training.evaluate import Evaluator
    from training.methods import make_detector

    out = Path(object_set)
    cfg = small_cfg(object_set, frames=2)
    recs = load_catalog(out / "meshes" / "demo")[:1]
    T = geo.translation([0.0, 0.0, 0.5 * recs[0].extents_m[2]])[None]
    w = ClutterWorld(recs, T, np.array([True]), cfg)
    try:
        for rule, margin in (("occupied", None), ("far_free", 0.03)):
            cfg.eval.unobserved, cfg.eval.unobserved_margin_m = rule, 0.03
            grid = Evaluator(w, make_detector("antipodal", cfg), "single", cfg)._grid()
            assert grid.unseen_free_beyond_m == margin and grid.outside_free_above_z > 0
    finally:
        w.close()
    common = [
        "eval.frames=2",
        "eval.rounds=1",
        "eval.object_counts=[3]",
        "eval.methods=[antipodal]",
        "eval.strip=false",
        "eval.failure_strips=0",
        "eval.ceiling=false",
    ]
    assert main(eval_args(out, *common, "eval.name=unseen-plain")) == 0
    assert main(eval_args(out, *common, "eval.unobserved=far_free", "eval.name=unseen-far")) == 0
    plain = json.loads((out / "eval" / "unseen-plain" / "results.json").read_text())
    far = json.loads((out / "eval" / "unseen-far" / "results.json").read_text())
    assert far["config_hash"] != plain["config_hash"]
    assert [r["objects"] for r in far["rounds"]] == [r["objects"] for r in plain["rounds"]]


@pytest.mark.parametrize("skip", [False, True])
def test_an_object_a_push_left_in_place_is_not_pushed_again_with_push_skip_unmoved(object_set, skip):
    """eval.push_skip_unmoved: the box 1 mm from the -x wall (no side start) is pushed from its
    flat top, which the fingers only rub (in MuJoCo it moves less than LEFT_IN_PLACE_M off the
    wall); at the next stop the option pushes the sphere at the +x wall instead, where without it
    the same box is pushed again."""
    from training.evaluate import Evaluator
    from training.nograsp import LEFT_IN_PLACE_M

    half, r = 0.192, 0.5 * 0.067712573
    box_half = 0.5 * 0.058613143
    cfg, recs, w = placed(object_set, [0, 2], [(-half + 0.001 + box_half, 0.0), (half - 0.012 - r, 0.0)])
    try:
        cfg.eval.push_from = "side_top"
        cfg.eval.push_skip_unmoved = skip
        ev = Evaluator(w, None, "single", cfg)
        ev._left_in_place = set()
        ev.volume.reset()
        depth, T_wc = w.render_depth(np.random.default_rng(0))
        ev.volume.integrate(depth, w.K, T_wc)
        acq = type("Stop", (), {"blocked": None})()
        first = ev._push(acq)
        assert first["done"] and first["object"] == recs[0].id and first["start"] == "top"
        assert first["moved_off_wall_m"] < LEFT_IN_PLACE_M and first.get("left_in_place")
        second = ev._push(acq)
        assert second["done"]
        if skip:
            assert second["object"] == recs[1].id and second["skipped_left_in_place"] == 1
        else:
            assert second["object"] == recs[0].id and "skipped_left_in_place" not in second
    finally:
        w.close()


def test_push_skip_unmoved_is_in_the_eval_hash_only_when_on():
    from datagen.config import stage_hash_of

    cfg = Config()
    d = cfg.to_dict()
    base = stage_hash(cfg, "eval")
    del d["eval"]["push_skip_unmoved"]
    assert stage_hash_of("eval", d) == base  # an eval made before the option hashes the same
    cfg.eval.push_skip_unmoved = True
    assert stage_hash(cfg, "eval") != base
