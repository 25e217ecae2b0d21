"""stage=label: trial planning, trajectories, physical known answers, determinism, end to end."""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mujoco")

from datagen import geometry as geo  # noqa: E402
from datagen.config import Config, LabelConfig, validate  # noqa: E402
from datagen.gripper import Gripper  # noqa: E402
from labeling import physics as ph  # noqa: E402
from tests import label_fixtures as lf  # noqa: E402

A = 0.025   # half size of the 5 cm box


# --------------------------------------------------------------------------- helpers
def grasp_quality(rec, p1, p2, angles, trials=8, settings=ph.Settings(), motion=ph.Motion(), seed=0):
    """Success fraction per approach angle of one contact pair, with perturbed trials."""
    T = geo.grasp_frames(np.atleast_2d(p1), np.atleast_2d(p2), np.asarray(angles, float)).reshape(-1, 4, 4)
    width = float(np.linalg.norm(np.subtract(p2, p1)))
    lab = LabelConfig()
    Tj, fr, ms = ph.perturbations(np.random.default_rng(seed), len(T), trials, lab.jitter_m, lab.jitter_deg,
                                  lab.friction_range, lab.mass_scale_range)
    tr = ph.Trials(np.repeat(T, trials, 0), np.full(len(T) * trials, min(width + 0.01, 0.08)), Tj, fr, ms)
    with ph.GraspSim(rec, settings=settings) as sim:
        r = sim.run(tr, motion)
    assert r.valid.all()
    return r.success.reshape(-1, trials).mean(axis=1)


@pytest.fixture(scope="module")
def boxes(tmp_path_factory):
    d = tmp_path_factory.mktemp("boxes")
    return {
        "box5": lf.box_record(d / "box5", [0.05, 0.05, 0.05], 0.06, "box5"),
        "box9": lf.box_record(d / "box9", [0.09, 0.09, 0.09], 0.3, "box9"),
        "heavy": lf.box_record(d / "heavy", [0.05, 0.05, 0.05], 2.0, "heavy"),
        "bar": lf.box_record(d / "bar", [0.15, 0.03, 0.03], 0.3, "bar"),
    }


# --------------------------------------------------------------------------- pure functions
def test_farthest_points_spreads_and_is_seeded():
    rng = np.random.default_rng(0)
    pts = np.vstack([rng.normal(size=(50, 3)) * 0.001 + c for c in np.eye(3)])   # 3 tight clusters
    idx = ph.farthest_points(pts, 3, np.random.default_rng(1))
    assert sorted(set(idx // 50)) == [0, 1, 2]                                      # one per cluster
    np.testing.assert_array_equal(idx, ph.farthest_points(pts, 3, np.random.default_rng(1)))
    assert len(ph.farthest_points(pts, 1000, rng)) == len(pts)
    assert len(ph.farthest_points(pts[:0], 5, rng)) == 0


def test_spread_angles_takes_free_angles_evenly():
    free = np.zeros((3, 16), bool)
    free[0] = True
    free[1, 4:8] = True
    free[2, [3]] = True
    idx, mask = ph.spread_angles(free, 4, np.random.default_rng(0))
    assert mask[0].all() and mask[1].all() and mask.sum(axis=1)[2] == 1
    assert free[np.arange(3)[:, None], idx][mask].all()
    assert len(set(idx[0])) == 4 and np.all(np.diff(np.sort(idx[0])) == 4)       # every 4th of 16
    assert sorted(idx[1]) == [4, 5, 6, 7]
    assert idx[2, 0] == 3


def test_perturbations_first_trial_nominal_others_in_range():
    T, fr, ms = ph.perturbations(np.random.default_rng(0), 10, 5, 0.003, 3.0, [0.6, 1.0], [0.8, 1.2])
    assert T.shape == (50, 4, 4) and fr.shape == ms.shape == (50,)
    nominal = np.arange(50) % 5 == 0
    np.testing.assert_array_equal(T[nominal], np.broadcast_to(np.eye(4), (10, 4, 4)))
    assert np.all(fr[nominal] == 0.8) and np.all(ms[nominal] == 1.0)
    assert np.all(np.linalg.norm(T[:, :3, 3], axis=1) <= 0.003 + 1e-12)
    angle = np.degrees(np.arccos(np.clip((np.trace(T[:, :3, :3], axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert np.all(angle <= 3.0 + 1e-9) and angle[~nominal].max() > 1.0
    assert np.all((fr >= 0.6) & (fr <= 1.0)) and np.all((ms >= 0.8) & (ms <= 1.2))


def test_motion_profile_is_smooth_and_reaches_its_targets():
    m = ph.Motion()
    dt = 0.005
    p = ph.motion_profile(m, dt)
    na, nc, nl, ns = p["steps"]
    assert (na, nc, nl, ns) == (50, 100, 80, 100) and len(p["back"]) == na + nc + nl + ns + 1
    assert p["back"][0] == pytest.approx(m.approach_m) and p["back"][na] == pytest.approx(0.0)
    assert p["up"][na + nc] == 0.0 and p["up"][na + nc + nl] == pytest.approx(m.lift_m)
    w2 = (2 * np.pi * m.shake_hz) ** 2
    peaks = {"back": 5.78 * m.approach_m / m.approach_s ** 2,           # minimum jerk: 5.77 d / T^2
             "up": 5.78 * m.lift_m / m.lift_s ** 2 + m.shake_amplitude_m * w2, "side": m.shake_amplitude_m * w2,
             "tilt_x": np.deg2rad(m.shake_amplitude_deg) * w2, "tilt_y": np.deg2rad(m.shake_amplitude_deg) * w2}
    for k, peak in peaks.items():
        acc = np.abs(np.diff(p[k], 2)) / dt ** 2
        assert acc.max() < 1.25 * peak, k                         # no velocity jumps anywhere
    assert np.max(np.abs(np.diff(p["side"], 2))) / dt ** 2 == pytest.approx(peaks["side"], rel=0.1)
    assert np.degrees(np.abs(p["tilt_x"]).max()) == pytest.approx(m.shake_amplitude_deg, rel=0.01)
    assert p["closing"].sum() == nc + nl + ns and p["weightless"].sum() == na + nc


def test_grasp_trajectory_backs_off_along_the_approach_and_ends_on_the_grasp():
    m = ph.Motion()
    p = ph.motion_profile(m, 0.005)
    T = geo.make_transform(geo.axis_angle_to_mat(np.array([1.0, 2.0, 3.0]), 0.7), np.array([0.1, 0.2, 0.3]))
    pos, quat = ph.grasp_trajectory(T[None], p)
    na = p["steps"][0]
    np.testing.assert_allclose(pos[0, 0], T[:3, 3] - m.approach_m * T[:3, 2], atol=1e-12)
    np.testing.assert_allclose(pos[0, na], T[:3, 3], atol=1e-12)
    np.testing.assert_allclose(geo.quat_to_mat(quat[0, na]), T[:3, :3], atol=1e-9)
    # with no lead the weld targets are the desired poses themselves
    tp, tq = ph.weld_targets(pos, quat, 0.005, (0.0, 0.0))
    np.testing.assert_allclose(tp, pos[:, :-1], atol=1e-12)
    np.testing.assert_allclose(np.abs(np.sum(tq * quat[:, :-1], -1)), 1.0, atol=1e-12)


def test_aggregate_counts_quality_and_labels():
    K = 4
    plan = ph.Plan(pair=np.array([0, 0, 2]), angle=np.array([1, 3, 0]),
                   trials=ph.Trials.nominal(np.broadcast_to(np.eye(4), (12, 4, 4)), 0.05), per_candidate=K,
                   eligible=2, candidates_all=5)
    valid = np.array([1, 1, 1, 1, 1, 1, 0, 1, 0, 0, 0, 0], bool)
    success = np.array([1, 0, 0, 0, 1, 1, 0, 1, 0, 0, 0, 0], bool)
    r = ph.Results(valid, success, np.zeros(12), np.zeros(12))
    agg = ph.aggregate(plan, r, (3, 4), threshold=0.5)
    assert agg["trials"][0, 1] == 4 and agg["trials"][0, 3] == 3 and agg["trials"][2, 0] == 0
    assert agg["success"][0, 3] == 3 and agg["invalid"][0, 3] == 1 and agg["invalid"][2, 0] == 4
    assert agg["quality"][0] == pytest.approx(1.0)            # best angle: 3 of 3 valid
    assert np.isnan(agg["quality"][1]) and np.isnan(agg["quality"][2])   # untried / all invalid
    np.testing.assert_array_equal(agg["label"], [True, False, False])
    np.testing.assert_array_equal(agg["tried"], [True, False, False])   # pair 2: only invalid trials
    assert agg["trials"].dtype == np.uint8 and agg["quality"].dtype == np.float32


def test_config_checks():
    cfg = Config()
    validate(cfg)
    for bad in (dict(trials=0), dict(trials=300), dict(timestep_s=0.02), dict(solver="Euler"),
                dict(friction_range=[1.0, 0.5]), dict(impratio=0.0)):
        c = Config()
        c.label = replace(c.label, **bad)
        with pytest.raises(Exception):
            validate(c)


# --------------------------------------------------------------------------- physics: known answers
def test_box_grasped_across_two_faces_at_its_centre_succeeds(boxes):
    q = grasp_quality(boxes["box5"], [0, -A, 0], [0, A, 0], [0.0, np.pi / 2])
    assert np.all(q >= 0.85), q


def test_box_grasped_across_a_corner_fails(boxes):
    """Contacts on two adjacent faces 1 cm from their shared edge: the grasp axis is 45 deg off
    both normals (outside the friction cone), and the fingers straddle the corner."""
    c = 0.01
    q = grasp_quality(boxes["box5"], [A, A - c, 0], [A - c, A, 0], [0.0, np.pi / 2])
    assert np.all(q <= 0.25), q


def test_box_too_wide_for_the_hand_fails(boxes):
    q = grasp_quality(boxes["box9"], [0, -0.045, 0], [0, 0.045, 0], [0.0], trials=4)
    assert np.all(q == 0.0), q


def test_heavy_box_slips_out_during_the_shake(boxes):
    q = grasp_quality(boxes["heavy"], [0, -A, 0], [0, A, 0], [0.0, np.pi / 2])
    assert np.all(q <= 0.25), q
    # the same 2 kg box without the shake is held: it is the shake that shakes it out
    calm = replace(ph.Motion(), shake_amplitude_m=0.0, shake_amplitude_deg=0.0)
    assert np.all(grasp_quality(boxes["heavy"], [0, -A, 0], [0, A, 0], [0.0], trials=4, motion=calm) >= 0.75)


def test_labels_match_the_fine_reference_setting(boxes):
    """The 5 ms / 20-iteration setting gives the labels of a 1 ms / converged reference."""
    cases = [("box5", [0, -A, 0], [0, A, 0]), ("box5", [0.015, -A, 0.015], [0.015, A, 0.015]),
             ("box5", [A, A - 0.01, 0], [A - 0.01, A, 0]), ("heavy", [0, -A, 0], [0, A, 0]),
             ("bar", [0.0, -0.015, 0], [0.0, 0.015, 0])]
    angles = [0.0, np.pi / 2]
    fast, ref = [], []
    for name, p1, p2 in cases:
        fast.append(grasp_quality(boxes[name], p1, p2, angles, trials=4))
        ref.append(grasp_quality(boxes[name], p1, p2, angles, trials=4, settings=ph.Settings().reference()))
    fast, ref = np.concatenate(fast), np.concatenate(ref)
    np.testing.assert_array_equal(fast >= 0.5, ref >= 0.5)
    assert np.abs(fast - ref).max() <= 0.25


def test_a_trial_with_a_mujoco_warning_is_invalid(boxes):
    """A non-finite state makes MuJoCo warn; rollout stops that trial and it is marked invalid."""
    T = geo.grasp_frames(np.array([[0, -A, 0]]), np.array([[0, A, 0]]), np.array([0.0]))[0]
    tr = ph.Trials.nominal(np.repeat(T, 3, 0), 0.06)
    with ph.GraspSim(boxes["box5"]) as sim:
        x0, u, prof = sim.inputs(tr, ph.Motion())
        x0[1, 1 + sim.model.nq + sim.obj_dof] = np.nan          # trial 1: NaN object velocity
        state = sim.simulate(x0, u, sim._models_for(tr))
        r = sim.evaluate(state, prof, ph.Criterion())
    np.testing.assert_array_equal(r.valid, [True, False, True])
    assert not r.success[1] and np.isnan(r.slip_m[1])
    assert r.success[0] and r.success[2]


def test_same_seed_same_labels(boxes):
    arrays = lf.box_candidates(boxes["bar"].extents_m, angles=8, grid=3)
    lab = replace(LabelConfig(), pairs_per_object=6, angles_per_pair=2, trials=3)
    out = []
    for seed in (5, 5, 6):
        plan = ph.plan_trials(arrays, lab, Gripper(), 0.005, np.random.default_rng(seed))
        with ph.GraspSim(boxes["bar"]) as sim:
            r = sim.run(plan.trials, ph.Motion.from_config(lab))
        out.append((plan.pair, plan.angle, r.success, r.slip_m))
    for a, b in zip(out[0], out[1]):
        np.testing.assert_array_equal(a, b)
    assert not all(np.array_equal(a, b) for a, b in zip(out[0], out[2]))


def test_threaded_rollout_gives_the_same_results(boxes):
    arrays = lf.box_candidates(boxes["box5"].extents_m, angles=8, grid=2)
    lab = replace(LabelConfig(), pairs_per_object=4, angles_per_pair=2, trials=2)
    plan = ph.plan_trials(arrays, lab, Gripper(), 0.005, np.random.default_rng(0))
    out = []
    for threads in (1, 2):
        with ph.GraspSim(boxes["box5"], threads=threads) as sim:
            out.append(sim.run(plan.trials))
    np.testing.assert_array_equal(out[0].success, out[1].success)
    np.testing.assert_array_equal(out[0].slip_m, out[1].slip_m)


# --------------------------------------------------------------------------- the stage end to end
def _run_stage(out, *extra):
    from datagen.__main__ import main

    return main(["stage=label", "objects.name=fx", f"out={out}", "executor=serial", "progress=false",
                 "label.pairs_per_object=6", "label.angles_per_pair=2", "label.trials=2", *extra])


def test_stage_end_to_end(tmp_path, capsys):
    import h5py

    from datagen.schema import DATASETS, open_checked

    boxes = [("box5", [0.05, 0.05, 0.05], 0.06), ("box9", [0.09, 0.09, 0.09], 0.3), ("bar", [0.12, 0.03, 0.04], 0.15)]
    for out in (tmp_path / "a", tmp_path / "b"):
        lf.box_set(out, "fx", boxes, angles=8, grid=3)
        assert _run_stage(out) == 0
    printed = capsys.readouterr().out
    assert "trials for the set" in printed and "core-hours" in printed
    ldir = tmp_path / "a" / "labels" / "fx"
    summary = json.loads((ldir / "summary.json").read_text())
    assert set(summary["objects"]) == {"box5", "box9", "bar"}
    assert summary["totals"]["trials_run"] == sum(o["trials"] for o in summary["objects"].values()) > 0
    assert summary["projection"]["budget_trials_set"] == summary["totals"]["trials_run"]
    for oid in ("box5", "box9", "bar"):
        paths = [tmp_path / r / "labels" / "fx" / f"{oid}.h5" for r in ("a", "b")]
        with open_checked(paths[0], "labels") as f, h5py.File(paths[1], "r") as g:
            for name, (shape, dtype, _) in DATASETS["labels"].items():
                assert f[name].dtype == np.dtype(dtype), name
                np.testing.assert_array_equal(f[name][()], g[name][()])   # same seed, same labels
            for name in DATASETS["analysis"]:
                assert name in f
            N, A = f["collision_free"].shape
            assert f["physics/trials"].shape == (N, A) and f["quality"].shape == (N,)
            trials, succ, inval = f["physics/trials"][()], f["physics/success"][()], f["physics/invalid"][()]
            assert np.all(succ <= trials) and np.all(trials + inval <= 2)
            tried = f["tried"][()]
            assert np.all(~tried | (f["analytic_ok"][()] & f["collision_free"][()].any(1)))
            assert np.all(trials[tried].sum(axis=1) > 0) and not np.any(trials[~tried])
            np.testing.assert_array_equal(np.isfinite(f["quality"][()]), tried)
            assert np.all(f["collision_free"][()][trials + inval > 0])
            q = f["quality"][()]
            np.testing.assert_array_equal(f["label"][()], np.nan_to_num(q, nan=-1) >= 0.5)
            assert f.attrs["object_id"] == oid and f.attrs["kind"] == "labels"
            assert int(f.attrs["trials_run"]) == int((trials + inval).sum())
    with open_checked(ldir / "box5.h5", "labels") as f:
        assert f["label"][()].sum() >= 5                 # the 5 cm box is graspable across its faces
    with open_checked(ldir / "box9.h5", "labels") as f:
        assert not f["tried"][()].any()                  # nothing fits the hand: no trials at all
    # every dataset is documented in the labels section of the dataset document
    doc = (Path(__file__).resolve().parents[1] / "docs" / "dataset-format.md").read_text()
    section = doc.split("<!-- section: labels -->")[1].split("<!-- end: labels -->")[0]
    for name in DATASETS["labels"]:
        assert f"`{name}`" in section, name
    # a re-run skips the finished units
    assert _run_stage(tmp_path / "a") == 0
    assert "3 already done" in capsys.readouterr().out


def test_stage_skips_a_missing_or_bad_analysis_file(tmp_path, capsys):
    lf.box_set(tmp_path, "fx", [("box5", [0.05] * 3, 0.06), ("bar", [0.12, 0.03, 0.04], 0.15)])
    (tmp_path / "analysis" / "fx" / "bar.h5").unlink()
    import h5py

    with h5py.File(tmp_path / "analysis" / "fx" / "box5.h5", "a") as f:
        del f["collision_free"]
    assert _run_stage(tmp_path) == 0                      # skipped units are not failures
    out = capsys.readouterr().out
    assert "skipped bar" in out and "no analysis file" in out
    assert "skipped box5" in out and "collision_free" in out
    assert not (tmp_path / "labels" / "fx" / "bar.h5").exists()


def test_stage_skips_an_object_mujoco_cannot_build(tmp_path, capsys):
    lf.box_set(tmp_path, "fx", [("box5", [0.05] * 3, 0.06)])
    (tmp_path / "meshes" / "fx" / "box5" / "hulls" / "hull_000.obj").write_text("v 0 0 0\nv 1 0 0\nf 1 2 1\n")
    assert _run_stage(tmp_path) == 0
    out = capsys.readouterr().out
    assert "skipped box5" in out and "MuJoCo cannot build" in out


def test_plan_spends_the_near_miss_share_below_the_threshold():
    """A quarter of the pairs budget goes to near misses (antipodal in [min, threshold)), the
    rest to analytic passes; all of them have a collision-free angle."""
    rng = np.random.default_rng(0)
    N, A = 200, 8
    p1 = rng.uniform(-0.02, 0.02, (N, 3))
    p2 = p1 + np.array([0.0, 0.04, 0.0])
    s = np.concatenate([np.full(100, 0.97), np.full(60, 0.75), np.full(40, 0.3)])
    analysis = {"p1": p1, "p2": p2, "width_m": np.full(N, 0.04), "antipodal": s, "analytic_ok": s >= 0.93,
                "approach_angles": geo.approach_angles(A), "collision_free": np.ones((N, A), bool)}
    lab = LabelConfig(pairs_per_object=40, angles_per_pair=2, trials=1)
    plan = ph.plan_trials(analysis, lab, Gripper(), 0.005, rng)
    pairs = np.unique(plan.pair)
    assert len(pairs) == 40
    assert np.sum(s[pairs] >= 0.93) == 30
    assert np.all((s[pairs] >= 0.93) | ((s[pairs] >= 0.6) & (s[pairs] < 0.93)))
    lab0 = LabelConfig(pairs_per_object=40, angles_per_pair=2, trials=1, near_miss_fraction=0.0)
    assert np.all(s[np.unique(ph.plan_trials(analysis, lab0, Gripper(), 0.005, rng).pair)] >= 0.93)
