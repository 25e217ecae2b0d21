"""Throughput of stage=label's physical trials against the raw mj_step limit, and label agreement
with a fine reference setting.

Objects: the first primitives of the project's primitive set (box, cylinder, sphere; built by
stage=meshes in a temporary folder) with their analysis (labeling.antipodal, ``--contacts``
contacts, 64 approach angles), the default trial budget of ``label.*``, one thread.

* ``trials_per_s_per_core``: trials / CPU seconds of ``GraspSim.run`` (planning of the controls,
  per-trial models, rollout, evaluation), ``trials_per_s_wall`` the same per wall second.
* ``raw_mj_step_per_s``: the limit measured in the same run on the same models and trials:
  ``mj_step`` alone (each call timed, controls written between calls) over a subset of the
  trials; ``limit_trials_per_s`` = raw rate / ``steps_per_trial``; ``ratio_to_limit`` = wall
  trial rate / limit (target >= 0.6; trial rate target >= 40 per core).
* ``sim_seconds_per_trial``: simulated time one trial covers (approach, close, lift, shake).
* ``label_agreement``: fraction of test grasps whose binary label (quality >= threshold) is the
  same under the fast setting and the reference (1 ms step, converged solver), with K trials
  each; the grasps: known-answer box grasps (centre, offset, corner, 2 kg, too wide, a long bar
  off-centre) and candidates drawn from the primitives' analysis. ``quality_mae`` the mean
  absolute difference of the success fractions.

    .venv/bin/python benchmarks/label.py [--contacts 400] [--objects 3] [--raw-trials 16] [--ref-candidates 8]

Prints one JSON line.
"""
from __future__ import annotations

import _common  # noqa: F401  (first: one-thread pools, repo on the path)
from _common import build_objects

import argparse
import os
import json
import platform
import tempfile
import time
from pathlib import Path

import numpy as np


def known_grasps(tmp: str):
    """(record, p1, p2) of the known-answer box grasps (see tests/test_label.py)."""
    from tests.label_fixtures import box_record

    a = 0.025
    box5 = box_record(Path(tmp) / "box5", [0.05] * 3, 0.06, "box5")
    heavy = box_record(Path(tmp) / "heavy", [0.05] * 3, 2.0, "heavy")
    box9 = box_record(Path(tmp) / "box9", [0.09] * 3, 0.3, "box9")
    bar = box_record(Path(tmp) / "bar", [0.15, 0.03, 0.03], 0.3, "bar")
    return [(box5, [0, -a, 0], [0, a, 0]), (box5, [0.015, -a, 0.015], [0.015, a, 0.015]),
            (box5, [a, a - 0.01, 0], [a - 0.01, a, 0]), (heavy, [0, -a, 0], [0, a, 0]),
            (box9, [0, -0.045, 0], [0, 0.045, 0]), (bar, [0, -0.015, 0], [0, 0.015, 0]),
            (bar, [0.05, -0.015, 0], [0.05, 0.015, 0])]


def qualities(rec, T_obj_grasp, opening, lab, settings, trials, rng_seed=0):
    """Success fraction per candidate (C,) with ``trials`` perturbed trials each."""
    from labeling import physics as ph

    C = len(T_obj_grasp)
    Tj, fr, ms = ph.perturbations(np.random.default_rng(rng_seed), C, trials, lab.jitter_m, lab.jitter_deg,
                                  lab.friction_range, lab.mass_scale_range)
    tr = ph.Trials(np.repeat(T_obj_grasp, trials, 0), np.repeat(opening, trials), Tj, fr, ms)
    with ph.GraspSim(rec, settings=settings) as sim:
        r = sim.run(tr, ph.Motion.from_config(lab), ph.Criterion(lab.min_finger_gap_m, lab.max_slip_m))
    return r.success.reshape(C, trials).mean(1), int((~r.valid).sum())


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--contacts", type=int, default=400)
    ap.add_argument("--objects", type=int, default=3, help="first primitives of the set (box, cylinder, sphere)")
    ap.add_argument("--raw-trials", type=int, default=16, help="trials per object in the raw mj_step loop")
    ap.add_argument("--ref-candidates", type=int, default=8, help="analysis candidates per object checked "
                                                                   "against the reference")
    ap.add_argument("--ref-trials", type=int, default=4)
    args = ap.parse_args()

    import mujoco

    from datagen import geometry as geo
    from datagen.collision import HandCollisionChecker
    from datagen.config import Config
    from datagen.units import unit_rng
    from labeling import physics as ph
    from labeling.antipodal import analyze_mesh

    cfg = Config()
    lab, gcfg = cfg.label, cfg.gripper
    gripper = gcfg.model()
    fast = ph.Settings.from_config(lab)
    ref = fast.reference()
    motion = ph.Motion.from_config(lab)
    steps = motion.steps(fast.timestep_s)
    per_object = {}
    n_trials = cpu_s = wall_s = raw_steps = raw_s = 0.0
    invalid = 0
    agree_fast, agree_ref = [], []
    with tempfile.TemporaryDirectory() as tmp:
        recs = build_objects(tmp, args.objects)
        checker = HandCollisionChecker(gripper)
        for rec in recs:
            res = analyze_mesh(rec.load_mesh(), gripper, unit_rng(0, "analyze", rec.id), contacts=args.contacts,
                               approach_angles=cfg.analyze.approach_angles, clearance_m=gcfg.clearance_m,
                               checker=checker)
            plan = ph.plan_trials(res, lab, gripper, gcfg.clearance_m, unit_rng(0, "label", rec.id))
            sim = ph.GraspSim(rec, gripper, gcfg.grip_force_n, fast)
            c0, t0 = time.process_time(), time.perf_counter()
            r = sim.run(plan.trials, motion, ph.Criterion(lab.min_finger_gap_m, lab.max_slip_m))
            c1, t1 = time.process_time() - c0, time.perf_counter() - t0
            sub = plan.trials.take(np.linspace(0, len(plan.trials) - 1, args.raw_trials).astype(int))
            rate, nsteps = sim.raw_step_rate(sub, motion)
            sim.close()
            n_trials += len(plan.trials)
            cpu_s += c1
            wall_s += t1
            raw_steps += nsteps
            raw_s += nsteps / rate
            invalid += int((~r.valid).sum())
            per_object[rec.id] = {"hulls": rec.num_hulls, "trials": len(plan.trials),
                                  "trials_per_s_per_core": round(len(plan.trials) / c1, 1),
                                  "raw_mj_step_per_s": round(rate), "success_rate": round(float(r.success.mean()), 3)}
            # reference check on a spread subset of this object's candidates
            pick = np.linspace(0, len(plan.pair) - 1, min(args.ref_candidates, len(plan.pair))).astype(int)
            T = plan.trials.T_obj_grasp[::plan.per_candidate][pick]
            opening = plan.trials.opening_m[::plan.per_candidate][pick]
            agree_fast.append(qualities(rec, T, opening, lab, fast, args.ref_trials)[0])
            agree_ref.append(qualities(rec, T, opening, lab, ref, args.ref_trials)[0])
        for rec, p1, p2 in known_grasps(tmp):
            T = geo.grasp_frames(np.array([p1], float), np.array([p2], float), np.array([0.0, np.pi / 2]))[0]
            opening = np.full(2, min(np.linalg.norm(np.subtract(p2, p1)) + 2 * gcfg.clearance_m, 0.08))
            agree_fast.append(qualities(rec, T, opening, lab, fast, args.ref_trials)[0])
            agree_ref.append(qualities(rec, T, opening, lab, ref, args.ref_trials)[0])

    qf, qr = np.concatenate(agree_fast), np.concatenate(agree_ref)
    raw = raw_steps / raw_s
    limit = raw / steps
    wall_rate = n_trials / wall_s
    out = {
        "benchmark": "label",
        "trials_per_s_per_core": round(n_trials / cpu_s, 1),
        "trials_per_s_wall": round(wall_rate, 1),
        "raw_mj_step_per_s": round(raw),
        "steps_per_trial": steps,
        "limit_trials_per_s": round(limit, 1),
        "ratio_to_limit": round(wall_rate / limit, 3),
        "sim_seconds_per_trial": round(motion.seconds, 3),
        "timestep_s": fast.timestep_s,
        "label_agreement": round(float(np.mean((qf >= lab.quality_threshold) == (qr >= lab.quality_threshold))), 3),
        "quality_mae": round(float(np.mean(np.abs(qf - qr))), 3),
        "agreement_grasps": int(len(qf)),
        "reference": {"timestep_s": ref.timestep_s, "iterations": ref.iterations, "ls_iterations": ref.ls_iterations},
        "trials": int(n_trials), "invalid": invalid,
        "targets": {"trials_per_s_per_core": 40, "ratio_to_limit": 0.6},
        "per_object": per_object,
        "mujoco": mujoco.__version__, "machine": platform.machine(), "cpus": os.cpu_count(),
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
