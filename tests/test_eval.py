"""Closed-loop clutter removal: metrics on the true meshes, the MuJoCo world's contracts, the
report, and one small round of stage=eval end to end."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from datagen import geometry as geo
from datagen.__main__ import main
from datagen.config import Config
from datagen.geometry import interpolate_pose
from datagen.stats import wilson_interval
from training.evalmetrics import aggregate, diagnose_no_grasp, summarise, true_antipodal_score

SMALL_CAMERA = ["camera=small", "camera.width=160", "camera.height=120"]


@pytest.fixture(scope="module")
def object_set(tmp_path_factory):
    out = tmp_path_factory.mktemp("eval")
    assert main(["stage=meshes", "objects=demo", "objects.count=3", f"out={out}", "executor=serial", "progress=false"]) == 0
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
    rounds = [
        {"objects_dropped": 5, "variants": {"x": {"attempts": [a(True, True, 1.0)], "objects": 5, "cleared": 1}}},
        {"objects_dropped": 5, "variants": {"x": {"attempts": [a(False, True, 0.0)], "objects": 4, "cleared": 0}}},
        {"objects_dropped": 10, "variants": {"x": {"attempts": [], "objects": 10, "cleared": 0}}},
    ]
    agg = aggregate(rounds)
    assert agg["x"]["5"]["GSR"] == 0.5 and agg["x"]["5"]["GCR"] == pytest.approx(1 / 9)
    assert agg["x"]["5"]["rounds"] == 2 and agg["x"]["10"]["attempts"] == 0
    assert np.isnan(agg["x"]["10"]["GSR"]) and agg["x"]["10"]["GCR"] == 0.0


def test_cpn_without_checkpoint_falls_back_with_a_note(tmp_path, monkeypatch):
    import training.methods as det
    from datagen.stages import eval as stage

    monkeypatch.setattr(det, "DEFAULT_CHECKPOINT", tmp_path / "none.pt")
    cfg = small_cfg(tmp_path, methods=["cpn", "normal"])
    methods, ckpt, notes = stage.resolve_methods(cfg)
    assert methods == ["antipodal", "normal"] and ckpt is None and "falls back" in notes[0]
    # cpn_antipodal reads the same checkpoint and falls back the same way (antipodal only once)
    cfg.eval.methods = ["normal", "cpn_antipodal", "cpn"]
    methods, _, _ = stage.resolve_methods(cfg)
    assert methods == ["normal", "antipodal"]
    cfg.eval.methods = ["cpn", "normal"]
    # A checkpoint trained into the same output root is found.
    best = tiny_checkpoint(tmp_path / "train" / "cpn" / "checkpoints" / "best.pt")
    methods, ckpt, notes = stage.resolve_methods(cfg)
    assert methods == ["cpn", "normal"] and ckpt == str(best) and notes == []
    cfg.eval.methods = ["cpn_antipodal", "normal"]
    methods, ckpt, notes = stage.resolve_methods(cfg)
    assert methods == ["cpn_antipodal", "normal"] and ckpt == str(best) and notes == []
    cfg.eval.methods = ["cpn", "normal"]
    cfg.eval.checkpoint = str(tmp_path / "missing.pt")
    with pytest.raises(FileNotFoundError, match="eval.checkpoint"):
        stage.resolve_methods(cfg)


def test_eval_runs_at_the_checkpoint_volume_unless_told_otherwise(tmp_path):
    from datagen.stages import eval as stage
    from training.checkpoint import load_checkpoint, save_checkpoint

    cfg = small_cfg(tmp_path, methods=["cpn", "normal"])
    ckpt = load_checkpoint(tiny_checkpoint(tmp_path / "a.pt"))
    ckpt["volume"] = {"shape": [96, 96, 72], "voxel_size_m": 0.004, "truncation_m": 0.012}
    path = save_checkpoint(tmp_path / "fine.pt", {k: v for k, v in ckpt.items() if k != "created"})
    assert cfg.volume.voxel_size_m == 0.006
    notes = []
    got = stage.volume_of_checkpoint(cfg, str(path), notes)
    assert got.volume.voxel_size_m == 0.004 and got.volume.truncation_m == 0.012
    assert got.volume.shape == (96, 96, 72) and list(got.volume.size_m) == list(cfg.volume.size_m)
    assert cfg.volume.voxel_size_m == 0.006  # the caller's config is not changed
    assert len(notes) == 1 and "4 mm voxels" in notes[0] and "eval.volume=checkpoint" in notes[0]
    assert got.hash("eval") != cfg.hash("eval")  # recorded: another volume, other results
    # the checkpoint's volume already: nothing to say; eval.volume=config keeps the config's
    notes = []
    assert stage.volume_of_checkpoint(got, str(path), notes) is got and notes == []
    cfg.eval.volume = "config"
    assert stage.volume_of_checkpoint(cfg, str(path), notes).volume.voxel_size_m == 0.006 and notes == []
    assert stage.volume_of_checkpoint(cfg, None, notes) is cfg
    # without a CPN method the first learned baseline's checkpoint gives the volume, said so
    assert stage.volume_source(None, {"vgn": "v.pt", "vpn": "p.pt"}) == ("vgn", "v.pt")
    assert stage.volume_source("c.pt", {"vgn": "v.pt"}) == ("cpn", "c.pt")
    assert stage.volume_source(None, {}) == ("cpn", None)
    cfg.eval.volume = "checkpoint"
    notes = []
    assert stage.volume_of_checkpoint(cfg, str(path), notes, "vgn").volume.voxel_size_m == 0.004
    assert "the VGN checkpoint's training volume" in notes[0]


# ----------------------------------------------------------------------------- the world
def test_world_tracks_the_hand_hides_it_and_parks_objects(object_set):
    from datagen.catalog import load_catalog
    from datagen.world import ClutterWorld

    cfg = small_cfg(object_set)
    recs = load_catalog(Path(object_set) / "meshes" / "demo")[:2]
    T = geo.make_transform(
        np.broadcast_to(np.eye(3), (2, 3, 3)),
        np.array([[0.06, 0.0, 0.5 * recs[0].extents_m[2]], [-0.08, 0.05, 0.5 * recs[1].extents_m[2]]]),
    )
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
        np.testing.assert_allclose(view, empty_view, atol=1e-3)  # objects settle by microns
        w.remove(np.array([True, False]))
        assert w.in_tray().tolist() == [False, True]
        parked, _ = w.render_depth(rng)
        assert (parked != view).any()  # the removed object left the view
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
        c[2] += ez / 2 - 0.02  # 2 cm below the top face: the palm stays above it
        T = geo.grasp_frames(c[None] - [ex / 2, 0, 0], c[None] + [ex / 2, 0, 0], np.zeros(1))[0, 0]
        assert T[2, 2] < -0.99 and not w.pose_collides(checker, T, ex + 0.015)
        assert w.pose_collides(checker, T, ex - 0.015)
        low = T.copy()
        low[2, 3] -= ez - 0.02 + 0.01  # fingertip centre 1 cm under the floor
        assert w.pose_collides(checker, low, ex + 0.015)
        # the world's own checker rebuilds its environment only when the scene changed
        chk = w.hand_checker()
        assert w.hand_checker() is chk and w.pose_collides(chk, T, ex - 0.015)
        w.remove(np.array([True, False]))
        assert not w.pose_collides(chk, T, ex - 0.015)  # the box is gone from the scene
        w.reset()
        assert w.pose_collides(chk, T, ex - 0.015)
    finally:
        w.close()


# ----------------------------------------------------------------------------- end to end
def tiny_checkpoint(path: Path) -> Path:
    """A randomly initialised small CPN (exercises the network path; its scores mean nothing)."""
    import torch

    from training.checkpoint import save_checkpoint
    from training.cpn import CPNParams, build_cpn

    torch.manual_seed(0)
    params = CPNParams(channels=[4, 8, 16], feature_scales=2, head_hidden=[16], voxel_size_m=0.006)
    return save_checkpoint(
        path,
        {
            "epoch": 0,
            "model_params": params.to_dict(),
            "model_state": build_cpn(params).state_dict(),
            "volume": {"shape": [64, 64, 48], "voxel_size_m": 0.006, "truncation_m": 0.018},
        },
    )


def eval_args(out: Path, *extra: str) -> list[str]:
    """``stage=eval`` on the demo set at 2 objects, small frames, serial: one scene or round."""
    return [
        "stage=eval",
        "objects=demo",
        f"out={out}",
        "executor=serial",
        "progress=false",
        *SMALL_CAMERA,
        "eval.scenes=1",
        "eval.object_counts=[2]",
        *extra,
    ]


def test_one_eval_round_end_to_end(object_set):
    out = Path(object_set)
    ckpt = tiny_checkpoint(out / "tiny.pt")
    args = eval_args(
        out,
        "eval.frames=4",
        "eval.rounds=1",
        "eval.single_shot=true",
        "eval.methods=[cpn,antipodal,normal]",
        f"eval.checkpoint={ckpt}",
        "eval.cpn_min_score=0",
        "eval.name=e2e",
    )
    assert main(args) == 0
    d = out / "eval" / "e2e"
    res = json.loads((d / "results.json").read_text())
    assert res["checkpoint"] == str(ckpt.resolve()) and res["notes"] == []
    assert res["variants"] == ["cpn", "antipodal", "normal", "cpn-single", "antipodal-single", "normal-single"]
    # one unit per method, scene and protocol: a method's unit holds it and its single-shot variant
    removal = {m: r for r in res["rounds"] if r["protocols"] == ["clutter_removal"] for m in r["variants"]}
    single_of = {m: r for r in res["rounds"] if r["protocols"] == ["single_grasp"] for m in r["single_grasp"]}
    assert sorted(removal) == sorted(single_of) == sorted(res["variants"])
    for name in res["variants"]:
        rnd = removal[name]
        assert rnd["objects_dropped"] == 2 and len(rnd["objects"]) == 2
        assert rnd["methods"] == [name.removesuffix("-single")]
        assert bool(rnd["weights"]) == name.startswith("cpn")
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
    for f in ("strip.png", "success_vs_clutter.png", "rounds/n02-r000.cpn.json", "rounds/n02-r000.cpn.timings.json"):
        assert (d / f).is_file(), f
    before = (d / "rounds" / "n02-r000.cpn.json").read_bytes()
    assert main(args) == 0  # resumes: the finished round is kept
    assert (d / "rounds" / "n02-r000.cpn.json").read_bytes() == before
    # Both protocols on the same seeded scene: per method a clutter-removal round and a single
    # grasp per variant; every unit drops the same scene; the documented fields are there.
    assert [(r["round"], r["protocols"]) for r in res["rounds"]] == [
        (f"n02-{tag}000.{m}", [protocol])
        for tag, protocol in (("r", "clutter_removal"), ("s", "single_grasp"))
        for m in ("cpn", "antipodal", "normal")
    ]
    for r in res["rounds"][1:]:
        assert r["T_world_object"] == res["rounds"][0]["T_world_object"] and r["objects"] == res["rounds"][0]["objects"]
        assert r["variant_seed"] == res["rounds"][0]["variant_seed"]
    for name in res["variants"]:
        s1 = res["single_grasp"][name]["2"]
        assert s1["scenes"] == 1 and s1["attempts"] + s1["no_grasp"] == 1
        for m in ("AS", "CFR", "GSR"):
            iv = s1["intervals"][m]
            assert iv["n"] == s1["attempts"]
            if iv["n"]:
                lo, hi = iv["ci95"]
                value = iv["mean"] if m == "AS" else iv["rate"]
                assert (m == "AS" and iv["n"] == 1) or lo <= value <= hi
        for r in [single_of[name]]:
            a = r["single_grasp"][name]["attempt"]
            if a is not None:
                assert {
                    "target_object",
                    "target_id",
                    "success",
                    "other_lifted",
                    "wrong_object",
                    "AS",
                    "collision_free",
                    "detector",
                } <= set(a)
                assert not (a["success"] and a["target_object"] not in a["lifted"])
            else:
                assert r["single_grasp"][name]["no_grasp"]["contacts"] >= 0
        cr = res["aggregates"][name]["2"]["intervals"]
        assert cr["GCR"]["n"] == removal[name]["variants"][name]["objects"]
        assert cr["GSR"]["n"] == len(removal[name]["variants"][name]["attempts"])
    assert res["held_out"]["status"] == "unknown" and not res["seen_objects"]
    assert "## Single grasp (Table 1)" in report and "## Clutter removal (Table 2)" in report
    # scripts/collision_causes.py re-checks every colliding single grasp against the truth
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
    from collision_causes import causes

    got = causes(d, out / "meshes" / "demo")["methods"]
    for name in res["methods"]:
        a = single_of[name]["single_grasp"][name]["attempt"]
        row = got[name]
        assert row["attempts"] == (a is not None)
        assert row["colliding"] == (a is not None and not a["collision_free"])
        assert row["floor"] + row["target"] + row["other"] == row["colliding"]
    # forced causes: the hand closed on the target's centre hits the target; 5 cm below it, the floor
    single = next(r for r in res["rounds"] if r["protocols"] == ["single_grasp"])
    k = 0
    centre = np.asarray(single["T_world_object"][k])[:3, 3]
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # approach straight down
    T[:3, 3] = centre
    floor = T.copy()
    floor[2, 3] = -0.05
    forced = {
        m: {"attempt": {"collision_free": False, "T_world_grasp": t.tolist(), "width_m": 0.0, "target_object": k}}
        for m, t in (("a", T), ("b", floor))
    }
    fake = {"object_set": res["object_set"], "rounds": [{**single, "single_grasp": forced}]}
    d2 = out / "eval" / "forced"
    d2.mkdir()
    (d2 / "results.json").write_text(json.dumps(fake))
    got = causes(d2, out / "meshes" / "demo")["methods"]
    assert (got["a"]["target"], got["b"]["floor"]) == (1, 1) and got["a"]["colliding_share"] == 1.0
    assert "normal (heuristic)" in report and "not the paper's VPN" in report


def test_same_seed_same_round_bytes(object_set, tmp_path):
    from datagen.stages import eval as stage
    from datagen.units import Unit, unit_rng, unit_seed

    cfg = small_cfg(object_set, methods=["antipodal"], single_shot=False, max_attempts=2, strip=False)
    outs = []
    for i in range(2):
        path = tmp_path / f"run{i}" / "n02-r000.json"
        unit = Unit(
            "n02-r000",
            str(path),
            {
                "objects": 2,
                "round": 0,
                "methods": ["antipodal"],
                "checkpoint": None,
                "seed": unit_seed(cfg.seed, "eval", "n02-r000"),
                "strip": False,
            },
        )
        stage.process(unit, cfg, unit_rng(cfg.seed, "eval", "n02-r000"))
        outs.append(path.read_bytes())
    assert outs[0] == outs[1]


def test_an_eval_grows_a_method_at_a_time_and_never_mixes_two_checkpoints(object_set, tmp_path):
    from datagen.stages.eval import check_rounds_checkpoints

    out = Path(object_set)
    base = eval_args(out, "eval.frames=2", "eval.protocols=[single_grasp]", "eval.strip=false", "eval.name=grow")
    assert main([*base, "eval.methods=[antipodal]"]) == 0
    d = out / "eval" / "grow" / "rounds"
    first = (d / "n02-s000.antipodal.json").read_bytes()
    # more methods only add units: the finished one is kept, byte for byte
    assert main([*base, "eval.methods=[antipodal,normal]"]) == 0
    assert (d / "n02-s000.antipodal.json").read_bytes() == first
    res = json.loads((d.parent / "results.json").read_text())
    assert res["methods"] == ["antipodal", "normal"] and set(res["single_grasp"]) == {"antipodal", "normal"}
    a, b = (json.loads((d / f"n02-s000.{m}.json").read_text()) for m in ("antipodal", "normal"))
    assert a["T_world_object"] == b["T_world_object"] and a["variant_seed"] == b["variant_seed"]
    # so does the other protocol: its units are added, the single-grasp ones kept
    assert main([*base, "eval.methods=[antipodal,normal]", "eval.protocols=[single_grasp,clutter_removal]"]) == 0
    assert (d / "n02-s000.antipodal.json").read_bytes() == first and (d / "n02-r000.normal.json").is_file()
    res = json.loads((d.parent / "results.json").read_text())
    assert set(res["aggregates"]) == {"antipodal", "normal"} and set(res["single_grasp"]) == {"antipodal", "normal"}
    # a method's units remember the weights they ran: other weights under its name are refused
    unit = json.loads((d / "n02-s000.normal.json").read_text())
    (d / "n02-s000.cpn.json").write_text(json.dumps({**unit, "weights": {"cpn": "a" * 64}}))
    check_rounds_checkpoints(d.parent, {"cpn": "a" * 64, "vgn": "b" * 64})
    with pytest.raises(
        ValueError, match=r"unit n02-s000.cpn ran cpn from weights aaaaaaaaaaaa, this run's cpn checkpoint is cccccccccccc"
    ):
        check_rounds_checkpoints(d.parent, {"cpn": "c" * 64})


def test_eval_without_an_object_set_says_what_to_run(tmp_path, capsys):
    # A folder set must be imported first; generated sets (primitive, procedural) are built.
    assert main(["stage=eval", f"out={tmp_path}", "objects=folder", f"objects.path={tmp_path}", "progress=false"]) == 1
    err = capsys.readouterr().err
    assert "stage=meshes" in err and len(err.strip().splitlines()) == 1


# ----------------------------------------------------------------------------- rates and intervals
def test_a_missing_generated_set_is_built_first_by_the_meshes_stage(tmp_path):
    """stage=eval imports no other stage: it names stage=meshes as its prerequisite for a missing
    generated set, and the registry runs that first."""
    from datagen.stages import eval as stage

    cfg = small_cfg(tmp_path)
    assert stage.prerequisites(cfg) == [("meshes", "the object set 'demo'")]
    with pytest.raises(FileNotFoundError, match="stage=meshes"):
        stage.run(cfg)  # alone it never builds one
    src = Path(stage.__file__).read_text()
    assert "datagen.stages import meshes" not in src and "get_stage" not in src


def test_wilson_interval_against_known_values():
    # Reference values of the 95 % Wilson score interval (z = 1.96).
    assert wilson_interval(0, 10) == pytest.approx((0.0, 0.27753), abs=5e-5)
    assert wilson_interval(5, 10) == pytest.approx((0.23659, 0.76341), abs=5e-5)
    assert wilson_interval(10, 10) == pytest.approx((0.72247, 1.0), abs=5e-5)
    assert wilson_interval(81, 263) == pytest.approx((0.25529, 0.36621), abs=5e-5)
    assert all(np.isnan(wilson_interval(0, 0)))
    m = summarise(
        [{"success": True, "collision_free": True, "AS": 1.0}] * 9
        + [{"success": False, "collision_free": True, "AS": 0.5, "wrong_object": True}],
        10,
        9,
    )
    assert m["intervals"]["GSR"] == {"rate": 0.9, "k": 9, "n": 10, "ci95": list(wilson_interval(9, 10))}
    assert m["wrong_object"] == 1 and m["intervals"]["GCR"]["k"] == 9


def test_no_grasp_diagnosis_names_the_stage_that_emptied():
    chain = {"contacts": 900, "paired_within_opening": 40, "wider_than_min": 40, "pairs": 38, "above_min_score": 0}
    assert diagnose_no_grasp(chain) == "above_min_score"
    chain.update(above_min_score=12, candidates=12, screened_pairs=3, feasible_pairs=0)
    assert diagnose_no_grasp(chain) == "feasible_pairs"
    assert diagnose_no_grasp({"contacts": 0}) == "contacts"
    assert diagnose_no_grasp({"contacts": 50, "candidates": 50, "feasible_points": 0}) == "feasible_points"


def test_blocked_approaches_are_told_apart():
    from datagen.gripper import Gripper
    from datagen.tsdf import volume_from_sdf
    from training.approach import GripperPoints, blocking_causes

    vs, origin, shape = 0.006, np.array([-0.192, -0.192, -0.018]), (64, 64, 48)

    def sdf(x):
        q = np.abs(x - [0.0, 0.0, 0.02]) - [0.025, 0.015, 0.02]
        box = np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0)
        return np.minimum(box, x[..., 2])

    vol = volume_from_sdf(sdf, origin, shape, vs, 0.018, floor_z=0.0, outside_free_above_z=0.065)
    gp = GripperPoints(Gripper(), 0.006)
    T = geo.grasp_frames(np.array([[0, -0.015, 0.02]]), np.array([[0, 0.015, 0.02]]), np.array([0.0]))[0, 0]

    def moved(dx=0.0, dz=0.0):
        out = T.copy()
        out[0, 3] += dx
        out[2, 3] += dz
        return out[None, None]

    def cause(frames, width):
        got = blocking_causes(vol, gp, frames, np.array([width]))
        return [k for k, v in got.items() if v]

    assert cause(moved(), 0.01) == ["object"]  # closed too far: the fingers cut the box
    assert cause(moved(dz=-0.027), 0.04) == ["floor"]  # fingertips through the floor
    assert cause(moved(dx=0.19, dz=0.01), 0.04) == ["wall"]  # beside the tray, below the wall top
    assert cause(moved(dx=0.5), 0.04) == ["centre_outside"]
    assert cause(moved(), 0.04) == ["dense_points"]  # free at the sparse points


# ----------------------------------------------------------------------------- held out by construction
def test_stage_eval_defaults_to_held_out_objects_and_paper_preset_composes():
    from datagen.__main__ import compose

    assert compose(["stage=eval"]).objects.name == "procedural"
    assert compose(["stage=eval", "objects=demo"]).objects.name == "demo"
    assert compose([]).objects.name == "demo"  # the data pipeline keeps its default
    paper = compose(["stage=eval", "eval=paper"]).eval
    assert paper.scenes == 1000 and list(paper.object_counts) == [5, 10, 15, 20]
    assert set(paper.protocols) == {"single_grasp", "clutter_removal"}
    default, light = compose(["stage=eval"]).eval, compose(["stage=eval", "eval=light"]).eval
    assert default.volume == light.volume == paper.volume == "checkpoint"
    assert light.name == "light" and light.scenes < default.scenes < paper.scenes
    assert max(light.object_counts) < max(default.object_counts) == 20


def test_shipped_manifest_names_the_demo_objects_as_training_objects(object_set, tmp_path):
    from datagen.catalog import load_catalog
    from training.heldout import check_held_out, object_entries
    from training.methods import DEFAULT_CHECKPOINT

    records = load_catalog(Path(object_set) / "meshes" / "demo")
    # The hash is of the file the meshes stage writes: rebuilding the set gives the same hashes.
    assert main(["stage=meshes", "objects=demo", "objects.count=1", f"out={tmp_path}", "executor=serial", "progress=false"]) == 0
    again = load_catalog(tmp_path / "meshes" / "demo")
    assert object_entries(again) == object_entries(records[:1])
    if not DEFAULT_CHECKPOINT.with_suffix(".json").is_file():
        pytest.skip("no shipped checkpoint manifest")
    with pytest.raises(ValueError, match="eval.allow_seen_objects=true"):
        check_held_out(records, DEFAULT_CHECKPOINT, False, "demo")
    held = check_held_out(records, DEFAULT_CHECKPOINT, True, "demo")
    assert held["status"] == "seen objects" and len(held["seen"]) == len(records)


def test_eval_refuses_seen_objects_and_marks_them_when_allowed(object_set, tmp_path, capsys):
    from datagen.catalog import load_catalog
    from datagen.stages import eval as stage
    from training.heldout import check_held_out, objects_block

    records = load_catalog(Path(object_set) / "meshes" / "demo")
    ckpt = tiny_checkpoint(tmp_path / "seen.pt")
    # The manifest beside the checkpoint lists one demo object (renamed: the hash decides).
    block = objects_block(records[1:2], "other")
    block["objects"][0]["id"] = "renamed-object"
    (tmp_path / "seen.json").write_text(json.dumps({"trained_on": {"objects": block}}))
    args = [
        "stage=eval",
        "objects=demo",
        f"out={object_set}",
        "executor=serial",
        "progress=false",
        f"eval.checkpoint={ckpt}",
        "eval.name=seen",
    ]
    assert main(args) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "renamed" not in err and records[1].id in err
    assert "eval.allow_seen_objects=true" in err
    assert not (Path(object_set) / "eval" / "seen" / "rounds").exists()
    # A checkpoint of stage=train (no manifest) is checked against the object set of its run.
    from training.checkpoint import load_checkpoint, save_checkpoint

    run_ckpt = load_checkpoint(ckpt)
    run_ckpt["config"] = {"out": str(object_set), "objects": {"name": "demo"}}
    save_checkpoint(tmp_path / "run" / "best.pt", {k: v for k, v in run_ckpt.items() if k != "created"})
    held_run = check_held_out(records, str(tmp_path / "run" / "best.pt"), True, "demo")
    assert held_run["status"] == "seen objects" and len(held_run["seen"]) == len(records)
    # The set its training data was made from counts, not the run's own objects.name (a train run
    # on another set's scenes keeps the default name): the data folder's config.json names it.
    data = tmp_path / "scenes-of-demo"
    data.mkdir()
    (data / "config.json").write_text(json.dumps({"config": {"out": str(object_set), "objects": {"name": "demo"}}}))
    run_ckpt["config"] = {"out": str(tmp_path / "elsewhere"), "objects": {"name": "other"}, "data": str(data)}
    save_checkpoint(tmp_path / "run2" / "best.pt", {k: v for k, v in run_ckpt.items() if k != "created"})
    held_data = check_held_out(records, str(tmp_path / "run2" / "best.pt"), True, "demo")
    assert held_data["status"] == "seen objects" and len(held_data["seen"]) == len(records)
    run_ckpt["config"]["data"] = str(tmp_path / "no-such-data")  # no config there: the run's own set, absent
    save_checkpoint(tmp_path / "run3" / "best.pt", {k: v for k, v in run_ckpt.items() if k != "created"})
    assert check_held_out(records, str(tmp_path / "run3" / "best.pt"), True, "demo")["status"] == "unknown"
    # Allowed: every table says so.
    held = check_held_out(records, str(ckpt), True, "demo")
    assert held["status"] == "seen objects" and held["seen"] == [{"id": records[1].id, "trained_as": "renamed-object"}]
    cfg = small_cfg(tmp_path, methods=["antipodal"], single_shot=False)
    a = {"success": True, "collision_free": True, "AS": 0.9, "wrong_object": False}
    rounds = [
        {
            "round": "n02-r000",
            "objects_dropped": 2,
            "variants": {
                "antipodal": {
                    "attempts": [a],
                    "objects": 2,
                    "cleared": 1,
                    "end": "no_grasp",
                    "left": 1,
                    "no_grasp": {"contacts": 10, "pairs": 4, "above_min_score": 0},
                }
            },
            "single_grasp": {"antipodal": {"attempt": a, "no_grasp": None}},
        }
    ]
    res = stage.write_results(cfg, tmp_path, rounds, ["antipodal"], str(ckpt), [], held)
    report = (tmp_path / "report.md").read_text()
    assert res["seen_objects"] and report.count("SEEN OBJECTS") >= 3
    assert res["no_grasp"]["antipodal"]["died_at"] == {"above_min_score": 1}
    assert res["no_grasp"]["antipodal"]["objects_left"] == 1
    assert res["single_grasp"]["antipodal"]["2"]["GSR"] == 1.0 and res["aggregates"]["antipodal"]["2"]["GCR"] == 0.5


def objects_on_the_floor(object_set, xy):
    """(cfg, records, world): the first ``len(xy)`` demo objects upright at ``xy`` on the tray floor."""
    from datagen.catalog import load_catalog
    from datagen.world import ClutterWorld

    cfg = small_cfg(object_set)
    recs = load_catalog(Path(object_set) / "meshes" / "demo")[: len(xy)]
    pos = np.array([[x, y, 0.5 * r.extents_m[2]] for (x, y), r in zip(xy, recs, strict=True)])
    T = geo.make_transform(np.broadcast_to(np.eye(3), (len(xy), 3, 3)), pos)
    return cfg, recs, ClutterWorld(recs, T, np.ones(len(xy), bool), cfg)


def across_the_top(world, rec, k: int = 0):
    """(grasp, opening) closing across object ``k`` 2 cm below its top, along x."""
    ex, ez = rec.extents_m[0], rec.extents_m[2]
    c = world.object_poses()[k, :3, 3].copy()
    c[2] += ez / 2 - 0.02
    return geo.grasp_frames(c[None] - [ex / 2, 0, 0], c[None] + [ex / 2, 0, 0], np.zeros(1))[0, 0], ex + 0.015


def test_success_is_the_targeted_object_lifted(object_set):
    cfg, recs, w = objects_on_the_floor(object_set, [(0.06, 0.0), (-0.1, 0.08)])
    try:
        G, width = across_the_top(w, recs[0])
        # Box 0 is grasped and lifted; called a success only when box 0 was the target.
        right = w.execute(G, width, target=0)
        assert right["success"] and right["lifted"] == [0] and right["other_lifted"] == []
        w.reset()
        wrong = w.execute(G, width, target=1)
        assert not wrong["success"] and wrong["lifted"] == [0] and wrong["other_lifted"] == [0]
    finally:
        w.close()


def test_a_trial_stopped_on_empty_fingers_fails_as_the_full_trial_does(object_set):
    # VGN's recipe ends a trial whose fingers closed on nothing (stop_if_empty): the full trial's
    # outcome is the same failure; a grasp that holds is never stopped
    cfg, recs, w = objects_on_the_floor(object_set, [(0.06, 0.0)])
    try:
        G, width = across_the_top(w, recs[0])
        empty = G.copy()
        empty[:2, 3] = [-0.1, 0.1]  # the same grasp over the empty floor of the tray
        full = w.execute(empty, width)
        w.reset()
        stopped = w.execute(empty, width, stop_if_empty=True)
        assert stopped["stopped"] and not full["stopped"]
        assert not stopped["success"] and not full["success"] and full["lifted"] == stopped["lifted"] == []
        assert full["finger_gap_m"] <= cfg.eval.min_finger_gap_m and stopped["finger_gap_m"] <= cfg.eval.min_finger_gap_m
        w.reset()
        held = w.execute(G, width, target=0, stop_if_empty=True)
        assert held["success"] and not held["stopped"] and held["lifted"] == [0]
    finally:
        w.close()


def test_the_ceiling_of_a_stop_finds_the_grasp_a_free_box_offers(object_set):
    # one box alone in the tray: graspable from some approach; no pair at all above a 0.5 m
    # minimum width: nothing is
    from training.ceiling import stop_ceiling

    cfg, recs, w = objects_on_the_floor(object_set, [(0.0, 0.0)])
    try:
        c = stop_ceiling(w, cfg.eval.width_margin_m, cfg.eval.min_width_m)
        assert c["objects_left"] == 1 and c["graspable"] == 1 and c["graspable_ids"] == [recs[0].id]
        assert c["clearable"] == 1 and c["clearable_ids"] == [recs[0].id] and c["clear_passes"] == 1
        assert 0 < c["feasible_poses"] < c["poses"] and c["pairs"] > 0
        none = stop_ceiling(w, cfg.eval.width_margin_m, 0.5)
        assert none["objects_left"] == 1 and none["graspable"] == 0 and none["pairs"] == 0
        w.remove(np.array([True]))
        assert stop_ceiling(w, cfg.eval.width_margin_m, cfg.eval.min_width_m)["objects_left"] == 0
    finally:
        w.close()


def test_a_no_grasp_stop_carries_its_ceiling_into_the_results(object_set):
    # a CPN that accepts no pair (threshold 1) stops at once: the stop is checked and reported
    out = Path(object_set)
    ckpt = tiny_checkpoint(out / "tiny-ceiling.pt")
    args = eval_args(
        out,
        "eval.frames=2",
        "eval.rounds=1",
        "eval.methods=[cpn]",
        f"eval.checkpoint={ckpt}",
        "eval.cpn_min_score=1.0",
        "eval.strip=false",
        "eval.name=ceiling",
    )
    assert main(args) == 0
    d = out / "eval" / "ceiling"
    res = json.loads((d / "results.json").read_text())
    round_ = next(r for r in res["rounds"] if r["protocols"] == ["clutter_removal"])
    removal = round_["variants"]["cpn"]
    assert removal["end"] == "no_grasp" and removal["ceiling"]["objects_left"] == removal["left"] > 0
    c = res["ceiling"]["cpn"]
    assert c["stops"] == 2 and c["objects_left"] == 2 * removal["left"]  # the round's stop and the single grasp's
    assert c["share_with_feasible_grasp"]["n"] == 2 and c["stops_with_feasible_grasp"] == c["share_with_feasible_grasp"]["k"]
    assert c["objects_graspable"] >= c["stops_with_feasible_grasp"]
    assert "Was a grasp there?" in (d / "report.md").read_text()
    # the round's ceiling: its cleared objects plus what could be cleared from its stop
    lvl = c["clutter_removal"][str(round_["objects_dropped"])]
    assert lvl["rounds"] == 1 and lvl["objects"] == removal["objects"] and lvl["cleared"] == removal["cleared"]
    assert lvl["clearable_at_stops"] == removal["ceiling"]["clearable"] >= removal["ceiling"]["graspable"]
    assert lvl["GCR_ceiling"]["k"] == removal["cleared"] + removal["ceiling"]["clearable"] >= lvl["GCR"]["k"]
    assert "GCR ceiling" in (d / "report.md").read_text()


def test_clearing_in_passes_reaches_the_objects_a_neighbour_blocked():
    # known answers on a blocking graph: 0 is free, 1 is blocked by 0, 2 by 1 and 3, 3 by
    # 4 which is never graspable; 5 is free. Passes: {0, 5}, then {1}; 2 stays (3 stays)
    from training.ceiling import clear_in_passes

    blocked_by = {0: [], 1: [0], 2: [1, 3], 3: [4], 4: None, 5: []}
    asked = []

    def graspable_among(present, ask):
        asked.append(list(ask))
        return [k for k in ask if blocked_by[k] is not None and not any(present[b] for b in blocked_by[k])]

    order, passes = clear_in_passes(np.ones(6, bool), graspable_among)
    assert order == [[0, 5], [1]] and passes == 2
    assert asked == [[0, 1, 2, 3, 4, 5], [1, 2, 3, 4], [2, 3, 4]]  # each pass asks only what is left
    assert clear_in_passes(np.zeros(6, bool), graspable_among) == ([], 0)
    # the order a pass frees objects in does not change the fixed point
    order, _ = clear_in_passes(np.array([0, 1, 1, 1, 1, 0], bool), graspable_among)
    assert order == [[1]]


def test_natural_prevalence_figures(tiny_dataset, tmp_path):
    import h5py

    from training.checkpointreport import evaluate_pairs
    from training.classification import natural_metrics

    # Known answers on hand-made scores: 2 positives among 6 pairs.
    prob = np.array([0.9, 0.6, 0.7, 0.2, 0.1, 0.4])
    label = np.array([1, 1, 0, 0, 0, 0], bool)
    kind = np.array([0, 0, 2, 2, 3, 1])
    m = natural_metrics(prob, label, kind)
    assert m["prevalence"] == pytest.approx(1 / 3) and m["accuracy"]["k"] == 5
    assert m["ap"] == pytest.approx((1 + 2 / 3) / 2)  # ranks 1 and 3
    assert m["by_kind"]["scene-colliding"]["accuracy"]["k"] == 1
    assert m["by_kind"]["scene-colliding"]["ap_vs_positives"] == pytest.approx((1 + 2 / 3) / 2)
    assert m["by_kind"]["re-paired"]["ap_vs_positives"] == 1.0
    # On real shards: every observed pair once (natural), the trainer's balanced draw beside it.
    ckpt = tiny_checkpoint(tmp_path / "tiny.pt")
    data = Path(tiny_dataset) / "scenes" / "demo"
    res = evaluate_pairs(ckpt, data)
    observed = 0
    for p in sorted(data.glob("*.h5")):
        with h5py.File(p, "r") as f:
            for g in f.values():
                if isinstance(g, h5py.Group) and "pairs/observed" in g:
                    observed += int(g["pairs/observed"][()].sum())
    assert res["natural"]["pairs"] == observed > 0
    assert sum(k["pairs"] for k in res["natural"]["by_kind"].values()) == observed
    assert res["balanced"]["pairs"] == 512 * res["volumes"] and "balanced" in res["balanced"]["label"]


def test_cost_projection_from_a_measured_run(tiny_dataset):
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "project_cost", Path(__file__).resolve().parents[1] / "scripts" / "project_cost.py"
    )
    pc = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(pc)
    rates = pc.measure(Path(tiny_dataset), "demo")
    assert set(rates) == {"meshes", "analyze", "label", "scenes"}
    assert rates["label"]["measured"] == 2 and rates["scenes"]["measured"] == 2  # 2 objects, 2 scenes
    rows = [json.loads(line) for line in (Path(tiny_dataset) / "labels" / "demo" / "manifest.jsonl").read_text().splitlines()]
    rows = [r for r in rows if r["status"] == "ok"]
    # the units' CPU seconds (every thread of the worker) where each unit recorded them
    assert all(r["cpu_seconds"] > 0 for r in rows) and {v["clock"] for v in rates.values()} == {"cpu"}
    assert rates["label"]["seconds_per"] == pytest.approx(sum(r["cpu_seconds"] for r in rows) / 2)
    hours = pc.project(rates, objects=191, scenes=8000)
    assert hours["label"] == pytest.approx(round(rates["label"]["seconds_per"] * 191 / 3600, 2))
    assert hours["scenes"] == pytest.approx(round(rates["scenes"]["seconds_per"] * 8000 / 3600, 2))
    assert hours["total"] == pytest.approx(sum(v for k, v in hours.items() if k != "total"), abs=0.011)


def test_cost_projection_reads_wall_clocks_of_older_units_and_counts_from_a_time(tiny_dataset, tmp_path):
    """Units recorded before CPU seconds were (wall-clock seconds only) are projected from their
    seconds, said as ``clock: wall``; ``since`` counts only the units finished from that time."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "project_cost", Path(__file__).resolve().parents[1] / "scripts" / "project_cost.py"
    )
    pc = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(pc)
    for _, folder, _ in pc.STAGES:
        rows = [json.loads(line) for line in (Path(tiny_dataset) / folder / "demo" / "manifest.jsonl").read_text().splitlines()]
        (tmp_path / folder / "demo").mkdir(parents=True)
        with open(tmp_path / folder / "demo" / "manifest.jsonl", "w") as f:
            for i, r in enumerate(rows):
                r.pop("cpu_seconds", None)
                r["time"] = f"2026-01-0{1 + i % 2}T00:00:00"  # units alternately on two days
                f.write(json.dumps(r) + "\n")
    rates = pc.measure(tmp_path, "demo")
    assert {v["clock"] for v in rates.values()} == {"wall"}
    rows = [json.loads(line) for line in (tmp_path / "labels" / "demo" / "manifest.jsonl").read_text().splitlines()]
    ok = [r for r in rows if r["status"] == "ok"]
    assert rates["label"]["seconds_per"] == pytest.approx(sum(r["seconds"] for r in ok) / len(ok))
    later = [r for r in ok if r["time"] >= "2026-01-02"]
    assert 0 < len(later) < len(ok)
    assert pc.measure(tmp_path, "demo", since="2026-01-02")["label"]["measured"] == len(later)
    with pytest.raises(ValueError, match="finished at or after 2027"):
        pc.measure(tmp_path, "demo", since="2027-01-01")
    # one stage's units from a time, the others all
    one = pc.measure(tmp_path, "demo", since={"label": "2026-01-02"})
    assert one["label"]["measured"] == len(later) and one["scenes"]["measured"] == rates["scenes"]["measured"]


def test_held_out_check_covers_every_checkpoint_the_eval_uses(object_set, tmp_path):
    """Learned methods trained on different objects: one seen object in any of their manifests
    marks (or refuses) the whole eval, naming that method."""
    from datagen.catalog import load_catalog
    from training.heldout import check_held_out_all, objects_block

    records = load_catalog(Path(object_set) / "meshes" / "demo")
    clean, dirty = tiny_checkpoint(tmp_path / "clean.pt"), tiny_checkpoint(tmp_path / "dirty.pt")
    (tmp_path / "clean.json").write_text(json.dumps({"trained_on": {"objects": objects_block([], "none")}}))
    (tmp_path / "dirty.json").write_text(json.dumps({"trained_on": {"objects": objects_block(records[:1], "demo")}}))
    assert check_held_out_all(records, {"cpn": str(clean)}, False, "demo")["status"] == "held-out"
    with pytest.raises(ValueError, match=r"^vgn: .*eval.allow_seen_objects=true"):
        check_held_out_all(records, {"cpn": str(clean), "vgn": str(dirty)}, False, "demo")
    held = check_held_out_all(records, {"cpn": str(clean), "vgn": str(dirty)}, True, "demo")
    assert held["status"] == "seen objects" and [s["id"] for s in held["seen"]] == [records[0].id]
    assert held["by_method"]["cpn"]["status"] == "held-out" and held["by_method"]["vgn"]["seen"] == 1
    nomanifest = tiny_checkpoint(tmp_path / "bare.pt")
    assert check_held_out_all(records, {"cpn": str(clean), "vpn": str(nomanifest)}, False, "demo")["status"] == "unknown"
    assert check_held_out_all(records, {}, False, "demo")["status"] == "no checkpoint"


def test_true_contact_pairs_on_a_box():
    import trimesh

    from training.detector import true_contact_pairs

    box = trimesh.creation.box(extents=(0.04, 0.06, 0.05))
    p1, p2, n1, n2 = true_contact_pairs([box], 2000, 0.08, seed=3)
    assert len(p1) > 1900  # every surface point pairs with its opposite face
    w = np.linalg.norm(p2 - p1, axis=1)
    assert np.all(np.isclose(w[:, None], [0.04, 0.05, 0.06], atol=1e-6).any(axis=1))
    np.testing.assert_allclose(p2, p1 - w[:, None] * n1, atol=1e-6)  # across the solid along -n1
    np.testing.assert_allclose(n2, -n1, atol=1e-9)
    assert geo.antipodal_score(p1, p2, n1, n2) == pytest.approx(np.ones(len(p1)))
    # Pairs wider than the opening are dropped: only the 4 cm and 5 cm sides remain under 5.5 cm.
    q1, q2, _, _ = true_contact_pairs([box], 2000, 0.055, seed=3)
    assert np.linalg.norm(q2 - q1, axis=1).max() <= 0.05 + 1e-6 and len(q1) < len(p1)


def test_truth_upper_bound_grasps_on_the_true_contacts(object_set):
    from datagen.catalog import load_catalog
    from datagen.tsdf import TSDFVolume
    from datagen.world import ClutterWorld
    from training.detector import TruthPairDetector
    from training.evaluate import Evaluator
    from training.methods import make_detector

    cfg = small_cfg(object_set, frames=3)
    det = make_detector("truth_antipodal", cfg)
    assert isinstance(det, TruthPairDetector)
    assert det.params.max_candidates == TruthPairDetector.CANDIDATE_FACTOR * cfg.eval.max_candidates
    with pytest.raises(RuntimeError, match="bind_world"):
        det.detect(TSDFVolume.from_config(cfg.volume, device="cpu"))
    recs = load_catalog(Path(object_set) / "meshes" / "demo")[:2]
    T = geo.make_transform(
        np.broadcast_to(np.eye(3), (2, 3, 3)),
        np.array([[0.06, 0.0, 0.5 * recs[0].extents_m[2]], [-0.08, 0.05, 0.5 * recs[1].extents_m[2]]]),
    )
    w = ClutterWorld(recs, T, np.array([True, True]), cfg)
    try:
        det.bind_world(w)
        acq = Evaluator(w, det, "single", cfg).acquire(np.random.default_rng(0))
        assert acq.grasp_found and acq.stats["pairs"] > 0 and acq.stats["feasible_pairs"] > 0
        meshes, _ = w.true_meshes()
        score, obj = true_antipodal_score(meshes, acq.T_world_grasp, acq.width_m)
        assert obj >= 0 and score >= cfg.analyze.antipodal_threshold  # closes on true antipodal contacts
        assert not w.pose_collides(w.hand_checker(), acq.T_world_grasp, acq.width_m)
    finally:
        w.close()


def test_report_says_which_targets_are_missed_and_by_how_much():
    from training.config import EvalTargets
    from training.report import check_targets, target_lines

    def single(as_, cfr_k, gsr_k, n=40):
        return {"20": {"AS": as_, "CFR": cfr_k / n, "GSR": gsr_k / n}}

    results = {
        "variants": ["cpn", "antipodal", "cpn-single", "antipodal-single"],
        "single_grasp": {
            "cpn": single(0.929, 33, 40),
            "antipodal": single(0.940, 34, 39),
            "cpn-single": single(0.95, 38, 39),
            "antipodal-single": single(0.96, 37, 39),
        },
        "aggregates": {"cpn": {"20": {"GCR": 1.0}}, "antipodal": {"20": {"GCR": 0.9}}},
    }
    c = check_targets(results, EvalTargets())
    cpn = c["variants"]["cpn"]
    assert cpn["AS"]["met"] is False and cpn["AS"]["gap"] == pytest.approx(-0.011)
    assert cpn["CFR"]["gap"] == pytest.approx(33 / 40 - 0.90) and cpn["GSR"]["met"] and cpn["GCR"]["met"]
    assert cpn["ahead_of_reference"] == {"AS": False, "CFR": False}
    assert c["variants"]["cpn-single"]["ahead_of_reference"] == {"AS": False, "CFR": True}  # against antipodal-single
    assert "ahead_of_reference" not in c["variants"]["antipodal"]
    assert c["variants"]["antipodal"]["GCR"]["met"] is False
    text = "\n".join(target_lines(c))
    assert (
        "| cpn | 0.929: **missed by 0.011** | 82.5 %: **missed by 7.5 points** | 100.0 %: met | 100.0 %: met | AS no, CFR no |"
        in text
    )
    # A level that was not run gives no section.
    assert check_targets(results, EvalTargets(level=5)) == {} and target_lines({}) == []


def test_stage_eval_runs_the_upper_bound_and_checks_the_targets(object_set):
    out = Path(object_set)
    args = [
        "stage=eval",
        "objects=demo",
        f"out={out}",
        "executor=serial",
        "progress=false",
        *SMALL_CAMERA,
        "eval.frames=4",
        "eval.scenes=1",
        "eval.object_counts=[2]",
        "eval.protocols=[single_grasp]",
        "eval.methods=[truth_antipodal,antipodal]",
        "eval.name=bound",
        "eval.targets.level=2",
    ]
    assert main(args) == 0
    d = out / "eval" / "bound"
    res = json.loads((d / "results.json").read_text())
    assert res["methods"] == ["truth_antipodal", "antipodal"] and "UPPER BOUND" in res["method_labels"]["truth_antipodal"]
    a = res["rounds"][0]["single_grasp"]["truth_antipodal"]["attempt"]
    assert a is not None and a["detector"]["pairs"] > 0  # it read the true meshes of this scene
    assert a["AS"] >= 0.93  # and closed on true antipodal contacts
    t = res["targets"]
    assert t["level"] == 2 and set(t["variants"]) == {"truth_antipodal", "antipodal"}
    assert t["variants"]["truth_antipodal"]["AS"]["value"] == pytest.approx(a["AS"], abs=1e-9)
    assert "ahead_of_reference" in t["variants"]["truth_antipodal"]
    report = (d / "report.md").read_text()
    assert "## Against the targets at 2 objects" in report and "truth_antipodal (UPPER BOUND)" in report
