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
from labeling import labels as llabels  # noqa: E402
from labeling import motion as lmotion  # noqa: E402
from labeling import physics as ph  # noqa: E402
from labeling import planning as lplanning  # noqa: E402
from labeling import trials as ltrials  # noqa: E402
from tests import label_fixtures as lf  # noqa: E402

A = 0.025  # half size of the 5 cm box


# --------------------------------------------------------------------------- helpers
def grasp_quality(
    rec, p1, p2, angles, trials=8, settings=None, motion=None, seed=0, variation=None, contact=ltrials.ContactModel()
):
    """Success fraction per approach angle of one contact pair, with perturbed trials (the
    default world variation, or ``variation``, at the record's own mass: the tests name it)."""
    settings = LabelConfig() if settings is None else settings
    motion = LabelConfig() if motion is None else motion
    T = geo.grasp_frames(np.atleast_2d(p1), np.atleast_2d(p2), np.asarray(angles, float)).reshape(-1, 4, 4)
    width = float(np.linalg.norm(np.subtract(p2, p1)))
    var = replace(variation or LabelConfig(), density_range=[rec.density_kg_m3, rec.density_kg_m3])
    C = len(T)
    tr = lplanning.variation_trials(
        var,
        np.random.default_rng(seed),
        T,
        np.full(C, min(width + 0.01, 0.08)),
        np.full(C, width),
        trials,
        rec.density_kg_m3,
        rec.extents_m,
    )
    with ph.GraspSim(rec, settings=settings, contact=contact) as sim:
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
        "light": lf.box_record(d / "light", [0.05, 0.05, 0.05], 0.3, "light"),
        "sphere": lf.sphere_record(d / "sphere", 0.03, 0.1, "sphere"),
    }


def fixed_world(friction: float) -> LabelConfig:
    """Pose jitter only: every trial at one friction, no COM offset (grasp_quality keeps the
    record's own mass)."""
    return replace(
        LabelConfig(),
        jitter_m=0.003,
        jitter_deg=3.0,
        friction_range=[friction, friction],
        density_range=[1.0, 1.0],
        com_offset_fraction=0.0,
    )


# --------------------------------------------------------------------------- pure functions
def test_farthest_points_spreads_and_is_seeded():
    rng = np.random.default_rng(0)
    pts = np.vstack([rng.normal(size=(50, 3)) * 0.001 + c for c in np.eye(3)])  # 3 tight clusters
    idx = lplanning.farthest_points(pts, 3, np.random.default_rng(1))
    assert sorted(set(idx // 50)) == [0, 1, 2]  # one per cluster
    np.testing.assert_array_equal(idx, lplanning.farthest_points(pts, 3, np.random.default_rng(1)))
    assert len(lplanning.farthest_points(pts, 1000, rng)) == len(pts)
    assert len(lplanning.farthest_points(pts[:0], 5, rng)) == 0


def test_spread_angles_takes_free_angles_evenly():
    free = np.zeros((3, 16), bool)
    free[0] = True
    free[1, 4:8] = True
    free[2, [3]] = True
    idx, mask = lplanning.spread_angles(free, 4, np.random.default_rng(0))
    assert mask[0].all() and mask[1].all() and mask.sum(axis=1)[2] == 1
    assert free[np.arange(3)[:, None], idx][mask].all()
    assert len(set(idx[0])) == 4 and np.all(np.diff(np.sort(idx[0])) == 4)  # every 4th of 16
    assert sorted(idx[1]) == [4, 5, 6, 7]
    assert idx[2, 0] == 3


def test_variation_first_trial_nominal_others_in_range():
    var = replace(
        LabelConfig(),
        jitter_m=0.003,
        jitter_deg=3.0,
        friction_range=[0.2, 1.0],
        density_range=[150.0, 1100.0],
        com_offset_fraction=0.2,
    )
    v = lplanning.sample_variation(var, np.random.default_rng(0), 10, 5, density0=400.0, extents_m=[0.1, 0.05, 0.02])
    T, fr, ms, com = v["T_jitter"], v["friction"], v["mass_scale"], v["com_offset"]
    assert T.shape == (50, 4, 4) and fr.shape == ms.shape == (50,) and com.shape == (50, 3)
    nominal = np.arange(50) % 5 == 0
    np.testing.assert_array_equal(T[nominal], np.broadcast_to(np.eye(4), (10, 4, 4)))
    assert np.all(fr[nominal] == 0.6) and np.allclose(ms[nominal] * 400.0, np.sqrt(150 * 1100))
    assert np.all(com[nominal] == 0)
    assert np.all(np.linalg.norm(T[:, :3, 3], axis=1) <= 0.003 + 1e-12)
    angle = np.degrees(np.arccos(np.clip((np.trace(T[:, :3, :3], axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert np.all(angle <= 3.0 + 1e-9) and angle[~nominal].max() > 1.0
    assert np.all((fr >= 0.2) & (fr <= 1.0)) and fr[~nominal].min() < 0.4
    assert np.all((ms * 400 >= 150 - 1e-9) & (ms * 400 <= 1100 + 1e-9))
    assert np.all(np.abs(com) <= 0.2 * np.array([0.05, 0.025, 0.01]) + 1e-12) and np.abs(com[:, 0]).max() > 0.005


def test_strata_and_allocation():
    s = np.array([0.97, 0.95, 0.8, 0.61, 0.3, 0.1, 0.99, 0.2, 0.7])
    source = np.array([0, 0, 0, 0, 0, 0, 1, 1, 1], np.uint8)
    st = lplanning.strata({"analytic_ok": s >= 0.93, "antipodal": s, "source": source}, 0.6)
    assert st.tolist() == [0, 0, 1, 1, 2, 2, 3, 2, 1]
    np.testing.assert_array_equal(lplanning.allocate(20, [0.3, 0.2, 0.15, 0.35], [100, 100, 100, 100]), [6, 4, 3, 7])
    # empty strata give their share to the others; the total is spent while pairs are left
    n = lplanning.allocate(48, [0.3, 0.2, 0.15, 0.35], [500, 0, 0, 300])
    assert n.sum() == 48 and n[1] == n[2] == 0 and n[3] > n[0] > 14
    assert lplanning.allocate(48, [0.3, 0.2, 0.15, 0.35], [3, 2, 1, 5]).tolist() == [3, 2, 1, 5]


def test_motion_profile_is_smooth_and_reaches_its_targets():
    m = LabelConfig()
    dt = 0.005
    p = lmotion.motion_profile(m, dt)
    na, nc, nl, ns = p["steps"]
    assert (na, nc, nl, ns) == (50, 100, 80, 100) and len(p["back"]) == na + nc + nl + ns + 1
    assert p["back"][0] == pytest.approx(m.approach_m) and p["back"][na] == pytest.approx(0.0)
    assert p["up"][na + nc] == 0.0 and p["up"][na + nc + nl] == pytest.approx(m.lift_m)
    w2 = (2 * np.pi * m.shake_hz) ** 2
    peaks = {
        "back": 5.78 * m.approach_m / m.approach_s**2,  # minimum jerk: 5.77 d / T^2
        "up": 5.78 * m.lift_m / m.lift_s**2 + m.shake_amplitude_m * w2,
        "side": m.shake_amplitude_m * w2,
        "tilt_x": np.deg2rad(m.shake_amplitude_deg) * w2,
        "tilt_y": np.deg2rad(m.shake_amplitude_deg) * w2,
    }
    for k, peak in peaks.items():
        acc = np.abs(np.diff(p[k], 2)) / dt**2
        assert acc.max() < 1.25 * peak, k  # no velocity jumps anywhere
    assert np.max(np.abs(np.diff(p["side"], 2))) / dt**2 == pytest.approx(peaks["side"], rel=0.1)
    assert np.degrees(np.abs(p["tilt_x"]).max()) == pytest.approx(m.shake_amplitude_deg, rel=0.01)
    assert p["closing"].sum() == nc + nl + ns and p["weightless"].sum() == na + nc
    # the "touch" protocol: the support goes once the pads have crossed the clearance
    tr = ltrials.Trials.nominal(np.broadcast_to(np.eye(4), (2, 4, 4)), [0.05, 0.05], width_m=[0.04, np.nan])
    n = lmotion.support_steps(m, tr, dt, 70.0)
    assert na < n[0] < na + 20 and n[1] == na + nc  # 5 + 3 mm at 0.1 m/s: 16 steps
    assert np.all(lmotion.support_steps(replace(m, support="lift"), tr, dt, 70.0) == na + nc)


def test_grasp_trajectory_backs_off_along_the_approach_and_ends_on_the_grasp():
    m = LabelConfig()
    p = lmotion.motion_profile(m, 0.005)
    T = geo.make_transform(geo.axis_angle_to_mat(np.array([1.0, 2.0, 3.0]), 0.7), np.array([0.1, 0.2, 0.3]))
    pos, quat = lmotion.grasp_trajectory(T[None], p)
    na = p["steps"][0]
    np.testing.assert_allclose(pos[0, 0], T[:3, 3] - m.approach_m * T[:3, 2], atol=1e-12)
    np.testing.assert_allclose(pos[0, na], T[:3, 3], atol=1e-12)
    np.testing.assert_allclose(geo.quat_to_mat(quat[0, na]), T[:3, :3], atol=1e-9)
    # with no lead the weld targets are the desired poses themselves
    tp, tq = lmotion.weld_targets(pos, quat, 0.005, (0.0, 0.0))
    np.testing.assert_allclose(tp, pos[:, :-1], atol=1e-12)
    np.testing.assert_allclose(np.abs(np.sum(tq * quat[:, :-1], -1)), 1.0, atol=1e-12)


def test_aggregate_counts_quality_and_labels():
    K = 4
    plan = lplanning.Plan(
        pair=np.array([0, 0, 2]),
        angle=np.array([1, 3, 0]),
        trials=ltrials.Trials.nominal(np.broadcast_to(np.eye(4), (12, 4, 4)), 0.05),
        per_candidate=K,
        eligible=2,
        candidates_all=5,
    )
    valid = np.array([1, 1, 1, 1, 1, 1, 0, 1, 0, 0, 0, 0], bool)
    success = np.array([1, 0, 0, 0, 1, 1, 0, 1, 0, 0, 0, 0], bool)
    r = ltrials.Results(valid, success, np.zeros(12), np.zeros(12))
    agg = llabels.aggregate(plan, r, (3, 4), threshold=0.5)
    assert agg["trials"][0, 1] == 4 and agg["trials"][0, 3] == 3 and agg["trials"][2, 0] == 0
    assert agg["success"][0, 3] == 3 and agg["invalid"][0, 3] == 1 and agg["invalid"][2, 0] == 4
    assert agg["quality"][0] == pytest.approx(4 / 7)  # all angles: 4 successes in 7 valid trials
    assert agg["quality_best"][0] == pytest.approx(1.0)  # the best angle: 3 of 3
    assert np.isnan(agg["angle_quality"][0, 0]) and agg["angle_quality"][0, 1] == 0.25
    assert np.isnan(agg["quality"][1]) and np.isnan(agg["quality"][2])  # untried / all invalid
    np.testing.assert_array_equal(agg["label"], [True, False, False])
    np.testing.assert_array_equal(agg["tried"], [True, False, False])  # pair 2: only invalid trials
    assert agg["trials"].dtype == np.uint8 and agg["quality"].dtype == np.float32


def test_wilson_interval():
    from labeling.report import rate, wilson

    lo, hi = wilson(8, 10)
    assert lo == pytest.approx(0.4902, abs=1e-3) and hi == pytest.approx(0.9433, abs=1e-3)  # textbook values
    assert wilson(0, 0) is None and wilson(0, 20)[0] == 0.0 and wilson(20, 20)[1] == 1.0
    assert rate(3, 4)["rate"] == 0.75 and rate(0, 0)["rate"] is None


def test_config_checks():
    cfg = Config()
    validate(cfg)
    for bad in (
        dict(trials=0),
        dict(trials=300),
        dict(timestep_s=0.02),
        dict(solver="Euler"),
        dict(friction_range=[1.0, 0.5]),
        dict(impratio=0.0),
    ):
        c = Config()
        c.label = replace(c.label, **bad)
        with pytest.raises(ValueError):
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
    calm = replace(LabelConfig(), shake_amplitude_m=0.0, shake_amplitude_deg=0.0)
    assert np.all(grasp_quality(boxes["heavy"], [0, -A, 0], [0, A, 0], [0.0], trials=4, motion=calm) >= 0.75)


def test_sphere_grasped_far_from_antipodal_fails(boxes):
    """A chord 50 deg off both normals: tan 50 deg = 1.19 is above every friction drawn (<= 1),
    so the pads squeeze the sphere out whatever the trial's friction, mass or COM."""
    R, th = 0.03, np.deg2rad(50.0)
    p1 = np.array([0.0, -R, 0.0])
    p2 = p1 + 2 * R * np.cos(th) * np.array([np.sin(th), np.cos(th), 0.0])
    s = geo.antipodal_score(p1[None], p2[None], (p1 / R)[None], (p2 / R)[None])[0]
    assert s == pytest.approx(np.cos(th) ** 2, abs=1e-6) and s < 0.5
    q = grasp_quality(boxes["sphere"], p1, p2, [0.0, np.pi / 2], trials=4)
    assert np.all(q == 0.0), q
    # the diametral pair of the same sphere holds
    assert np.all(grasp_quality(boxes["sphere"], [0, -R, 0], [0, R, 0], [0.0], trials=4) >= 0.75)


def test_box_across_two_faces_at_low_friction_and_heavy_slips_out(boxes):
    """Friction 0.2: the 70 N grip holds 14 N, less than the 2 kg box's weight (19.6 N), which
    acts from the moment the fingers touch; the same grasp of a 0.3 kg box (4 g at the shake:
    11.8 N) holds."""
    low = fixed_world(0.2)
    assert np.all(grasp_quality(boxes["heavy"], [0, -A, 0], [0, A, 0], [0.0, np.pi / 2], trials=4, variation=low) == 0.0)
    assert np.all(grasp_quality(boxes["light"], [0, -A, 0], [0, A, 0], [0.0, np.pi / 2], trials=4, variation=low) >= 0.75)


def test_high_friction_pair_below_the_analytic_threshold_holds_and_is_positive(boxes):
    """Contacts on opposite faces of the 5 cm box, the chord through the centre 20 deg off both
    normals: antipodal cos^2 20 deg = 0.883 < 0.93 (an analytic failure, a near miss), but
    tan 20 deg = 0.36 is inside the friction cone at friction 1, so physics keeps it."""
    d = A * np.tan(np.deg2rad(20.0))
    p1, p2 = np.array([[-d, -A, 0.0]]), np.array([[d, A, 0.0]])
    n1, n2 = np.array([[0, -1.0, 0]]), np.array([[0, 1.0, 0]])
    s = geo.antipodal_score(p1, p2, n1, n2)
    assert 0.85 < s[0] < 0.93
    A_ = 4
    analysis = {
        "p1": p1,
        "p2": p2,
        "n1": n1,
        "n2": n2,
        "width_m": np.linalg.norm(p2 - p1, axis=1),
        "antipodal": s,
        "analytic_ok": s >= 0.93,
        "approach_angles": geo.approach_angles(A_),
        "collision_free": np.array([[True, False, True, False]]),
        "source": np.zeros(1, np.uint8),
    }
    lab = replace(
        LabelConfig(), pairs_per_object=1, angles_per_pair=2, trials=4, friction_range=[1.0, 1.0], com_offset_fraction=0.0
    )
    plan = lplanning.plan_trials(analysis, lab, Gripper(), 0.005, np.random.default_rng(0), rec=boxes["light"])
    assert plan.stratum.tolist() == [1] and sorted(plan.angle.tolist()) == [0, 2]
    with ph.GraspSim(boxes["light"]) as sim:
        r = sim.run(plan.trials, lab)
    agg = llabels.aggregate(plan, r, (1, A_), lab.quality_threshold)
    assert agg["label"][0] and agg["quality"][0] >= 0.75 and not analysis["analytic_ok"][0]
    assert agg["trials"][0].tolist() == [4, 0, 4, 0]
    assert np.nanmax(r.turn_deg) < 5.0  # held where it was gripped
    # at friction 0.2 (tan 20 deg = 0.36 outside the cone) the box turns in the fingers until
    # its faces lie on the pads: held, but at another pair, so this one fails
    plan0 = lplanning.plan_trials(
        analysis, replace(lab, friction_range=[0.2, 0.2]), Gripper(), 0.005, np.random.default_rng(0), rec=boxes["light"]
    )
    with ph.GraspSim(boxes["light"]) as sim:
        r0 = sim.run(plan0.trials, lab)
    assert np.nanmin(r0.turn_deg) > 15.0 and not r0.success.any()
    assert not llabels.aggregate(plan0, r0, (1, A_), lab.quality_threshold)["label"][0]


def test_labels_match_the_fine_reference_setting(boxes):
    """The 5 ms / 20-iteration setting gives the labels of a 1 ms / converged reference."""
    cases = [
        ("box5", [0, -A, 0], [0, A, 0]),
        ("box5", [0.015, -A, 0.015], [0.015, A, 0.015]),
        ("box5", [A, A - 0.01, 0], [A - 0.01, A, 0]),
        ("heavy", [0, -A, 0], [0, A, 0]),
        ("bar", [0.0, -0.015, 0], [0.0, 0.015, 0]),
    ]
    angles = [0.0, np.pi / 2]
    fast, ref = [], []
    for name, p1, p2 in cases:
        fast.append(grasp_quality(boxes[name], p1, p2, angles, trials=4))
        ref.append(grasp_quality(boxes[name], p1, p2, angles, trials=4, settings=ltrials.reference_settings(LabelConfig())))
    fast, ref = np.concatenate(fast), np.concatenate(ref)
    np.testing.assert_array_equal(fast >= 0.5, ref >= 0.5)
    assert np.abs(fast - ref).max() <= 0.25


def test_a_trial_with_a_mujoco_warning_is_invalid(boxes):
    """A non-finite state makes MuJoCo warn; rollout stops that trial and it is marked invalid."""
    T = geo.grasp_frames(np.array([[0, -A, 0]]), np.array([[0, A, 0]]), np.array([0.0]))[0]
    tr = ltrials.Trials.nominal(np.repeat(T, 3, 0), 0.06)
    with ph.GraspSim(boxes["box5"]) as sim:
        x0, u, prof = sim.inputs(tr, LabelConfig())
        x0[1, 1 + sim.model.nq + sim.obj_dof] = np.nan  # trial 1: NaN object velocity
        state = sim.simulate(x0, u, sim._models_for(tr))
        r = sim.evaluate(state, prof, LabelConfig())
    np.testing.assert_array_equal(r.valid, [True, False, True])
    assert not r.success[1] and np.isnan(r.slip_m[1])
    assert r.success[0] and r.success[2]


def test_same_seed_same_labels(boxes):
    arrays = lf.box_candidates(boxes["bar"].extents_m, angles=8, grid=3)
    lab = replace(LabelConfig(), pairs_per_object=6, angles_per_pair=2, trials=3)
    out = []
    for seed in (5, 5, 6):
        plan = lplanning.plan_trials(arrays, lab, Gripper(), 0.005, np.random.default_rng(seed))
        with ph.GraspSim(boxes["bar"]) as sim:
            r = sim.run(plan.trials, lab)
        out.append((plan.pair, plan.angle, r.success, r.slip_m))
    for a, b in zip(out[0], out[1], strict=False):
        np.testing.assert_array_equal(a, b)
    assert not all(np.array_equal(a, b) for a, b in zip(out[0], out[2], strict=False))


def test_threaded_rollout_gives_the_same_results(boxes):
    arrays = lf.box_candidates(boxes["box5"].extents_m, angles=8, grid=2)
    lab = replace(LabelConfig(), pairs_per_object=4, angles_per_pair=2, trials=2)
    plan = lplanning.plan_trials(arrays, lab, Gripper(), 0.005, np.random.default_rng(0))
    out = []
    for threads in (1, 2):
        with ph.GraspSim(boxes["box5"], threads=threads) as sim:
            out.append(sim.run(plan.trials))
    np.testing.assert_array_equal(out[0].success, out[1].success)
    np.testing.assert_array_equal(out[0].slip_m, out[1].slip_m)


# --------------------------------------------------------------------------- the stage end to end
def _run_stage(out, *extra):
    from datagen.__main__ import main

    return main(
        [
            "stage=label",
            "objects.name=fx",
            f"out={out}",
            "executor=serial",
            "progress=false",
            "label.pairs_per_object=6",
            "label.angles_per_pair=2",
            "label.trials=2",
            *extra,
        ]
    )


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
    tot = summary["totals"]
    # both contact models (the audit of a 3-object set is every pair), the sequential rule
    # running at most the planned trials of each, the early stop at most the full trial's steps
    assert summary["projection"]["budget_trials_set"] == tot["trials_simulated"] <= 2 * tot["trials_planned"]
    assert 0 < tot["trials_run"] <= tot["trials_planned"] and tot["pairs_audited"] > 0
    assert 0 < tot["steps_simulated"] <= 825 * tot["trials_simulated"]
    assert summary["budget"]["sequential"] == "curtail" and summary["budget"]["early_stop"] is True
    lab = summary["labels"]
    assert lab["pairs_tried"] == lab["positives"] + lab["negatives"] == summary["totals"]["pairs_tried"]
    assert lab["positive_rate"]["n"] == lab["pairs_tried"] and len(lab["positive_rate"]["ci95"]) == 2
    assert sum(r["n"] for r in lab["by_stratum"].values()) == lab["pairs_tried"]
    assert sum(lab["quality_hist"]["counts"]) == lab["pairs_tried"]
    assert sum(sum(v.values()) for v in lab["confusion"].values()) == lab["pairs_tried"]
    card = (ldir / "labels.md").read_text()
    assert "positive rate" in card and "analytic pass" in card and "`box5`" in card
    for png in ("labels_rates.png", "labels_quality_confusion.png", "labels_objects.png"):
        assert (ldir / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and f"({png})" in card
    for oid in ("box5", "box9", "bar"):
        paths = [tmp_path / r / "labels" / "fx" / f"{oid}.h5" for r in ("a", "b")]
        with open_checked(paths[0], "labels") as f, h5py.File(paths[1], "r") as g:
            for name, (_shape, dtype, _) in DATASETS["labels"].items():
                assert f[name].dtype == np.dtype(dtype), name
                np.testing.assert_array_equal(f[name][()], g[name][()])  # same seed, same labels
            for name in DATASETS["analysis"]:
                assert name in f
            N, A = f["collision_free"].shape
            assert f["physics/trials"].shape == (N, A) and f["quality"].shape == (N,)
            trials, succ, inval = f["physics/trials"][()], f["physics/success"][()], f["physics/invalid"][()]
            assert np.all(succ <= trials) and np.all(trials + inval <= 2)
            tried = f["tried"][()]
            assert np.all(~tried | f["collision_free"][()].any(1))
            st = f["stratum"][()]
            assert np.all(st[tried] < 4) and np.all((st == 255) | f["collision_free"][()].any(1))
            at, asu = f["physics/alt_trials"][()], f["physics/alt_success"][()]
            audited = f["audited"][()]
            assert np.all(audited[tried]) and int(f.attrs["audit_pairs_per_object"]) == 6  # 18 pairs: all audited
            flip = tried & audited & (at.sum(axis=1) > 0) & (f["alt_label"][()] != f["label"][()])
            np.testing.assert_array_equal(f["model_flip"][()], flip)
            np.testing.assert_array_equal(
                f["physics/angle_flip"][()], (trials > 0) & (at > 0) & ((succ >= 0.5 * trials) != (asu >= 0.5 * at))
            )
            assert np.all(trials[tried].sum(axis=1) > 0) and not np.any(trials[~tried])
            np.testing.assert_array_equal(np.isfinite(f["quality"][()]), tried)
            assert np.all(f["collision_free"][()][trials + inval > 0])
            q = f["quality"][()]
            np.testing.assert_array_equal(f["label"][()], np.nan_to_num(q, nan=-1) >= 0.5)
            assert f.attrs["object_id"] == oid and f.attrs["kind"] == "labels"
            assert int(f.attrs["trials_run"]) == int((trials + inval).sum())
    with open_checked(ldir / "box5.h5", "labels") as f:
        assert f["label"][()].sum() >= 5  # the 5 cm box is graspable across its faces
    with open_checked(ldir / "box9.h5", "labels") as f:
        assert not f["tried"][()].any()  # nothing fits the hand: no trials at all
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
    assert _run_stage(tmp_path) == 1  # every unit skipped: the run made nothing
    out = capsys.readouterr().out
    assert "skipped bar" in out and "no analysis file" in out
    assert "skipped box5" in out and "collision_free" in out
    assert not (tmp_path / "labels" / "fx" / "bar.h5").exists()


def test_stage_skips_an_object_mujoco_cannot_build(tmp_path, capsys):
    lf.box_set(tmp_path, "fx", [("box5", [0.05] * 3, 0.06)])
    (tmp_path / "meshes" / "fx" / "box5" / "hulls" / "hull_000.obj").write_text("v 0 0 0\nv 1 0 0\nf 1 2 1\n")
    assert _run_stage(tmp_path) == 1  # its only unit skipped: the run made nothing
    out = capsys.readouterr().out
    assert "skipped box5" in out and "MuJoCo cannot build" in out


def test_plan_draws_every_stratum_with_free_approaches():
    """The budget is split over analytic passes, near misses, pairs far below the threshold and
    friction-cone pairs; every drawn pair has a collision-free angle and its stratum stored."""
    rng = np.random.default_rng(0)
    N, A = 300, 8
    p1 = rng.uniform(-0.02, 0.02, (N, 3))
    p2 = p1 + np.array([0.0, 0.04, 0.0])
    s = np.concatenate([np.full(100, 0.97), np.full(60, 0.75), np.full(40, 0.3), np.full(100, 0.95)])
    source = np.concatenate([np.zeros(200, np.uint8), np.ones(100, np.uint8)])
    free = np.ones((N, A), bool)
    free[::7] = False  # some pairs have no free approach at all
    analysis = {
        "p1": p1,
        "p2": p2,
        "width_m": np.full(N, 0.04),
        "antipodal": s,
        "analytic_ok": s >= 0.93,
        "approach_angles": geo.approach_angles(A),
        "collision_free": free,
        "source": source,
    }
    lab = LabelConfig(pairs_per_object=40, angles_per_pair=2, trials=1)
    plan = lplanning.plan_trials(analysis, lab, Gripper(), 0.005, rng)
    pairs = np.unique(plan.pair)
    assert len(pairs) == 40 and free[pairs].any(1).all()
    st = plan.stratum
    np.testing.assert_array_equal(np.flatnonzero(st != 255), pairs)
    assert np.bincount(st[pairs], minlength=4).tolist() == [10, 10, 8, 12]
    assert np.all(s[st == 0] >= 0.93) and np.all((s[st == 1] >= 0.6) & (s[st == 1] < 0.93))
    assert np.all(s[st == 2] < 0.6) and np.all((source[st == 3] == 1) & (s[st == 3] >= 0.93))
    only = replace(lab, stratum_fractions=[1.0, 0.0, 0.0, 0.0])
    assert np.all(s[np.unique(lplanning.plan_trials(analysis, only, Gripper(), 0.005, rng).pair)] >= 0.93)


def test_antipodal_cone_sampler_pairs_leave_the_solid_inside_the_cone():
    import trimesh

    from labeling.antipodal import SOURCE_CONE, analyze_mesh, cone_directions

    n = geo.normalize(np.random.default_rng(0).normal(size=(500, 3)))
    d = cone_directions(n, 30.0, np.random.default_rng(1))
    cosang = np.sum(d * -n, axis=1)
    assert np.allclose(np.linalg.norm(d, axis=1), 1) and cosang.min() >= np.cos(np.deg2rad(30)) - 1e-9
    assert cosang.min() < np.cos(np.deg2rad(25))  # the whole cone is used
    box = trimesh.creation.box(extents=[0.05, 0.04, 0.03])
    res = analyze_mesh(
        box, Gripper(), np.random.default_rng(0), contacts=200, approach_angles=8, cone_contacts=200, cone_half_angle_deg=40.0
    )
    src = res["source"]
    assert (src == SOURCE_CONE).sum() > 100 and res["collision_free"].shape == (len(src), 8)
    cone = src == SOURCE_CONE
    # a cone pair's p2 lies on the surface, and spans antipodal scores the normal rays miss
    _, dist, _ = box.nearest.on_surface(res["p2"][cone])
    assert dist.max() < 1e-6
    assert res["antipodal"][~cone].min() > 0.99 and res["antipodal"][cone].min() < 0.3
