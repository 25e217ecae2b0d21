"""Closed-loop clutter removal: metrics on the true meshes, the MuJoCo world's contracts, the
report, and one small round of stage=eval end to end."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from datagen import geometry as geo
from datagen.__main__ import main
from datagen.config import Config
from training.evaluate import aggregate, interpolate_pose, summarise, true_antipodal_score

SMALL_CAMERA = ["camera=small", "camera.width=160", "camera.height=120"]


@pytest.fixture(scope="module")
def object_set(tmp_path_factory):
    out = tmp_path_factory.mktemp("eval")
    assert main(["stage=meshes", "objects=demo", "objects.count=3", f"out={out}", "executor=serial",
                 "progress=false"]) == 0
    return out


def small_cfg(out, **eval_kw) -> Config:
    cfg = Config()
    cfg.out = str(out)
    cfg.objects.name = "demo"
    cfg.camera.width, cfg.camera.height = 160, 120
    cfg.executor.name = "serial"
    cfg.progress = False
    cfg.eval.frames = 2
    for k, v in eval_kw.items():
        setattr(cfg.eval, k, v)
    return cfg


# ----------------------------------------------------------------------------- pure functions
def test_true_antipodal_score_on_a_box():
    import trimesh

    box = trimesh.creation.box(extents=(0.04, 0.06, 0.05))
    box.apply_translation([0.0, 0.0, 0.025])
    across = geo.grasp_frames(np.array([[-0.02, 0.0, 0.03]]), np.array([[0.02, 0.0, 0.03]]), np.array([0.0]))[0, 0]
    s, obj = true_antipodal_score([box], across, 0.05)
    assert s == pytest.approx(1.0) and obj == 0
    # Closing line at 30 deg to the faces' normals: |cos 30|^2.
    R = geo.axis_angle_to_mat(np.array([0, 0, 1.0]), np.deg2rad(30))
    tilted = geo.make_transform(R @ across[:3, :3], across[:3, 3])
    s, _ = true_antipodal_score([box], tilted, 0.07)
    assert s == pytest.approx(np.cos(np.deg2rad(30)) ** 2, abs=1e-6)
    # Closing beside the box: nothing between the pads.
    beside = across.copy()
    beside[:3, 3] += [0.0, 0.1, 0.0]
    assert true_antipodal_score([box], beside, 0.05) == (0.0, -1)


def test_interpolate_pose_endpoints_and_midpoint():
    T0 = geo.make_transform(np.eye(3), [0.0, 0.0, 0.5])
    T1 = geo.make_transform(geo.axis_angle_to_mat(np.array([1.0, 0, 0]), np.pi / 2), [0.2, 0.0, 0.1])
    np.testing.assert_allclose(interpolate_pose(T0, T1, 0.0), T0, atol=1e-12)
    np.testing.assert_allclose(interpolate_pose(T0, T1, 1.0), T1, atol=1e-12)
    mid = interpolate_pose(T0, T1, 0.5)
    np.testing.assert_allclose(mid[:3, 3], [0.1, 0.0, 0.3])
    np.testing.assert_allclose(mid[:3, :3], geo.axis_angle_to_mat(np.array([1.0, 0, 0]), np.pi / 4), atol=1e-12)


def test_metrics_aggregate_attempts_and_rounds():
    a = lambda s, cf, AS: {"success": s, "collision_free": cf, "AS": AS}  # noqa: E731
    m = summarise([a(True, True, 1.0), a(False, True, 0.5), a(True, False, 0.9), a(False, False, 0.0)], 5, 2)
    assert m["GSR"] == 0.5 and m["CFR"] == 0.5 and m["AS"] == pytest.approx(0.6) and m["GCR"] == 0.4
    rounds = [{"objects_dropped": 5, "variants": {"x": {"attempts": [a(True, True, 1.0)], "objects": 5, "cleared": 1}}},
              {"objects_dropped": 5, "variants": {"x": {"attempts": [a(False, True, 0.0)], "objects": 4, "cleared": 0}}},
              {"objects_dropped": 10, "variants": {"x": {"attempts": [], "objects": 10, "cleared": 0}}}]
    agg = aggregate(rounds)
    assert agg["x"]["5"]["GSR"] == 0.5 and agg["x"]["5"]["GCR"] == pytest.approx(1 / 9)
    assert agg["x"]["5"]["rounds"] == 2 and agg["x"]["10"]["attempts"] == 0
    assert np.isnan(agg["x"]["10"]["GSR"]) and agg["x"]["10"]["GCR"] == 0.0


def test_cpn_without_checkpoint_falls_back_with_a_note(tmp_path, monkeypatch):
    from datagen.stages import eval as stage
    import training.detector as det

    monkeypatch.setattr(det, "DEFAULT_CHECKPOINT", tmp_path / "none.pt")
    cfg = small_cfg(tmp_path, methods=["cpn", "normal"])
    methods, ckpt, notes = stage.resolve_methods(cfg)
    assert methods == ["antipodal", "normal"] and ckpt is None and "falls back" in notes[0]
    # A checkpoint trained into the same output root is found.
    best = tiny_checkpoint(tmp_path / "train" / "cpn" / "checkpoints" / "best.pt")
    methods, ckpt, notes = stage.resolve_methods(cfg)
    assert methods == ["cpn", "normal"] and ckpt == str(best) and notes == []
    cfg.eval.checkpoint = str(tmp_path / "missing.pt")
    with pytest.raises(FileNotFoundError, match="eval.checkpoint"):
        stage.resolve_methods(cfg)


# ----------------------------------------------------------------------------- the world
def test_world_tracks_the_hand_hides_it_and_parks_objects(object_set):
    from meshes.catalog import load_catalog
    from training.evaluate import ClutterWorld

    cfg = small_cfg(object_set)
    recs = load_catalog(Path(object_set) / "meshes" / "demo")[:2]
    T = geo.make_transform(np.broadcast_to(np.eye(3), (2, 3, 3)),
                           np.array([[0.06, 0.0, 0.5 * recs[0].extents_m[2]], [-0.08, 0.05, 0.5 * recs[1].extents_m[2]]]))
    w = ClutterWorld(recs, T, np.array([True, True]), cfg)
    try:
        rng = np.random.default_rng(0)
        cfg.camera.noise = False
        empty_view, _ = w.render_depth(rng)
        # The hand follows a commanded pose (weld + feed-forward) to well under a millimetre.
        goal = geo.make_transform(geo.axis_angle_to_mat(np.array([1.0, 0, 0]), np.pi), [0.0, 0.1, 0.35])
        w.move(goal, 0.5)
        assert np.abs(w.hand_pose()[:3, 3] - goal[:3, 3]).max() < 1e-3
        w.step(250)
        assert not any(wn.number for wn in w.data.warning)
        # The eye-in-hand camera does not see its own fingers: the view straight down only has
        # the objects and the tray, which are far beyond the fingertips.
        depth, T_wc = w.render_depth(rng)
        assert np.all((depth == 0) | (depth > 0.2))
        w.set_hand(w.start_pose(), 0.08)
        view, _ = w.render_depth(rng)
        np.testing.assert_allclose(view, empty_view, atol=1e-3)     # objects settle by microns
        w.remove(np.array([True, False]))
        assert w.in_tray().tolist() == [False, True]
        parked, _ = w.render_depth(rng)
        assert (parked != view).any()                    # the removed object left the view
        w.step(250)
        assert not any(wn.number for wn in w.data.warning)
        w.reset()
        assert w.in_tray().tolist() == [True, True]
        # CFR against the true scene: straddling the box across x from above, open 1.5 cm wider
        # than the box, is free; closed 1.5 cm narrower the fingers cut it; lowered until the
        # fingertips are 1 cm under the floor, they collide.
        from datagen.collision import HandCollisionChecker

        checker = HandCollisionChecker(w.gripper)
        ex, ez = recs[0].extents_m[0], recs[0].extents_m[2]
        assert ex + 0.015 <= w.gripper.max_opening_m, "the demo box must be graspable across x"
        c = w.object_poses()[0, :3, 3].copy()
        c[2] += ez / 2 - 0.02                      # 2 cm below the top face: the palm stays above it
        T = geo.grasp_frames(c[None] - [ex / 2, 0, 0], c[None] + [ex / 2, 0, 0], np.zeros(1))[0, 0]
        assert T[2, 2] < -0.99 and not w.pose_collides(checker, T, ex + 0.015)
        assert w.pose_collides(checker, T, ex - 0.015)
        low = T.copy()
        low[2, 3] -= ez - 0.02 + 0.01               # fingertip centre 1 cm under the floor
        assert w.pose_collides(checker, low, ex + 0.015)
    finally:
        w.close()


# ----------------------------------------------------------------------------- end to end
def tiny_checkpoint(path: Path) -> Path:
    """A randomly initialised small CPN (exercises the network path; its scores mean nothing)."""
    import torch

    from training.checkpoint import save_checkpoint
    from training.model import CPNParams, build_model

    torch.manual_seed(0)
    params = CPNParams(channels=[4, 8, 16], feature_scales=2, head_hidden=[16], voxel_size_m=0.006)
    return save_checkpoint(path, {"epoch": 0, "model_params": params.to_dict(),
                                  "model_state": build_model(params).state_dict(),
                                  "volume": {"shape": [64, 64, 48], "voxel_size_m": 0.006, "truncation_m": 0.018}})


def test_one_eval_round_end_to_end(object_set):
    out = Path(object_set)
    ckpt = tiny_checkpoint(out / "tiny.pt")
    args = ["stage=eval", "objects=demo", f"out={out}", "executor=serial", "progress=false", *SMALL_CAMERA,
            "eval.frames=4", "eval.rounds=1", "eval.object_counts=[2]", "eval.methods=[cpn,antipodal,normal]",
            f"eval.checkpoint={ckpt}", "eval.cpn_min_score=0", "eval.name=e2e"]
    assert main(args) == 0
    d = out / "eval" / "e2e"
    res = json.loads((d / "results.json").read_text())
    assert res["checkpoint"] == str(ckpt.resolve()) and res["notes"] == []
    assert res["variants"] == ["cpn", "antipodal", "normal", "cpn-single", "antipodal-single", "normal-single"]
    rnd = res["rounds"][0]
    assert rnd["objects_dropped"] == 2 and len(rnd["objects"]) == 2
    for name in res["variants"]:
        v = rnd["variants"][name]
        assert v["end"] in ("cleared", "no_grasp", "max_attempts")
        assert len(v["attempts"]) >= 1
        for a in v["attempts"]:
            assert 0.0 <= a["AS"] <= 1.0 and isinstance(a["collision_free"], bool)
            assert np.asarray(a["T_world_grasp"]).shape == (4, 4)
            assert a["views"] == 4 and "sim_warnings" not in a
        agg = res["aggregates"][name]["2"]
        assert agg["attempts"] == len(v["attempts"]) and 0.0 <= agg["GSR"] <= 1.0
        assert agg["cleared"] == v["cleared"] <= v["objects"]
    # The analytic detector clears at least one of two well-separated primitives.
    assert res["aggregates"]["antipodal"]["2"]["cleared"] >= 1
    report = (d / "report.md").read_text()
    assert "| antipodal | " in report and "2 obj: GSR" in report
    for f in ("strip.png", "success_vs_clutter.png", "rounds/n02-r000.json", "rounds/n02-r000.timings.json"):
        assert (d / f).is_file(), f
    before = (d / "rounds" / "n02-r000.json").read_bytes()
    assert main(args) == 0                              # resumes: the finished round is kept
    assert (d / "rounds" / "n02-r000.json").read_bytes() == before


def test_same_seed_same_round_bytes(object_set, tmp_path):
    from datagen.stages import eval as stage
    from datagen.units import Unit, unit_rng, unit_seed

    cfg = small_cfg(object_set, methods=["antipodal"], single_shot=False, max_attempts=2, strip=False)
    outs = []
    for i in range(2):
        path = tmp_path / f"run{i}" / "n02-r000.json"
        unit = Unit("n02-r000", str(path), {"objects": 2, "round": 0, "methods": ["antipodal"], "checkpoint": None,
                                            "seed": unit_seed(cfg.seed, "eval", "n02-r000"), "strip": False})
        stage.process(unit, cfg, unit_rng(cfg.seed, "eval", "n02-r000"))
        outs.append(path.read_bytes())
    assert outs[0] == outs[1]


def test_eval_without_an_object_set_says_what_to_run(tmp_path, capsys):
    # A folder set must be imported first; generated sets (primitive, procedural) are built.
    assert main(["stage=eval", f"out={tmp_path}", "objects=folder", f"objects.path={tmp_path}",
                 "progress=false"]) == 1
    err = capsys.readouterr().err
    assert "stage=meshes" in err and len(err.strip().splitlines()) == 1
