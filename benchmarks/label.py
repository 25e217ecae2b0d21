"""stage=label on the primitive set: what physics decides, how fast against MuJoCo's own stepping
rate, and how well the labels agree with a fine reference setting.

Objects: the first ``--objects`` primitives of ``objects=primitive`` (generated from the default
seed 0, so the subset is the same on every run; ``--full`` takes all 200), built by
stage=meshes and analysed with the default ``analyze.*`` (or read from ``--analysis DIR``, an
``out/analysis/<set>`` folder made with the default config); the default ``label.*`` budget,
one thread, the unit seeds of the stage.

* ``trials_per_core_s``: trials / CPU seconds of ``GraspSim.run`` (controls, per-trial models,
  rollout, evaluation) over every trial of both contact models.
* ``limit_trials_per_core_s``: the physical limit measured in the same run, on the same models
  and controls: ``mujoco.rollout`` alone (inputs prepared outside the timed region, only the
  C loop timed), on up to ``--limit-trials`` trials of each object and contact model, each
  object's and model's rate weighted by its trial count; ``ratio_to_limit`` = the first / the
  second (target >= 0.8).
* ``labels_per_core_s``: labelled pairs / CPU seconds of planning and simulating.
* ``candidate_fail_share``: (pair, angle) candidates with a success fraction below the
  threshold among the tried ones (target >= 0.25); ``objects_below_min_class_share``: objects
  with >= 20 candidates and < 10 % of either class.
* ``reference``: up to ``--ref-per-class`` candidates of each fast label, spread over the
  objects, re-run with the same trials at the fine setting (1 ms step, 100 Newton iterations);
  ``agreement_by_class`` the share of the reference's positives (negatives) the fast setting
  labels the same (target >= 0.95 each, with >= 100 candidates per class).
* ``protocols``: the same reference candidates with the weight acting from the touch (the
  stage's protocol) and from the lift: how many candidate labels differ.
* ``contact_models``: pairs whose label flips between the patch and the point contact model.

    .venv/bin/python benchmarks/label.py [--objects 24] [--full] [--analysis DIR] [--ref-per-class 200]
    .venv/bin/python benchmarks/label.py --smoke     # every code path at a tiny size (seconds): not a measurement

``--smoke``: the first 2 primitives analysed with 500 contacts (and 250 from the cone sampler),
4 pairs per object, 8 trials timed by rollout alone, 3 reference candidates per fast label. Prints one JSON line (and one progress line per object on
stderr).
"""

from __future__ import annotations

import _common  # noqa: F401  (first: one-thread pools, repo on the path)
from _common import build_objects

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np


def analysis_arrays(rec, cfg, checker, folder):
    """The analysis arrays of one object: read from ``folder`` or computed (default config)."""
    from datagen.stages.label import read_analysis
    from datagen.units import unit_rng
    from datagen.stages.analyze import analyze_object

    if folder is not None:
        arrays, _ = read_analysis(Path(folder) / f"{rec.id}.h5")
        return arrays
    return analyze_object(rec, cfg, unit_rng(cfg.seed, "analyze", rec.id), checker)  # as stage=analyze makes it


def candidate_labels(results, K, threshold):
    """Per candidate (C,): success fraction over its valid trials and its label."""
    v = results.valid.reshape(-1, K).sum(1)
    s = results.success.reshape(-1, K).sum(1)
    q = np.where(v > 0, s / np.maximum(v, 1), np.nan)
    return q, np.nan_to_num(q, nan=-1) >= threshold, v > 0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--objects", type=int, default=24, help="first primitives of objects=primitive")
    ap.add_argument("--full", action="store_true", help="the whole primitive set (200 objects)")
    ap.add_argument("--analysis", default=None, help="read the analysis files from this folder")
    ap.add_argument("--limit-trials", type=int, default=145, help="trials per object timed by rollout alone")
    ap.add_argument("--ref-per-class", type=int, default=200, help="reference candidates per fast label")
    ap.add_argument("--smoke", action="store_true", help="a tiny run through every code path (not a measurement)")
    args = ap.parse_args()
    if args.smoke:
        args.objects, args.full, args.limit_trials, args.ref_per_class = 2, False, 8, 3

    import mujoco

    from datagen.collision import HandCollisionChecker
    from datagen.config import Config
    from datagen.units import unit_rng
    from labeling import physics as ph
    from labeling import labels as llabels
    from labeling import planning as lplanning
    from labeling import trials as ltrials
    from labeling.report import rate

    cfg = Config()
    if args.smoke:
        cfg.label = replace(cfg.label, pairs_per_object=4)
        cfg.analyze = replace(cfg.analyze, contacts=500, cone_contacts=250)
    lab, gcfg = cfg.label, cfg.gripper
    gripper = gcfg.model()
    fast = lab
    ref = ltrials.reference_settings(lab)
    motion = lab
    crit = lab  # the success criterion: the label section itself
    K, thr = int(lab.trials), lab.quality_threshold
    count = 200 if args.full else args.objects
    per_object, cands = {}, []
    cpu_sim = cpu_plan = 0.0
    n_sim = n_limit = 0
    limit_s = 0.0  # rollout-only CPU seconds the simulated trials would take
    pairs_labelled = flips = flips_n = 0
    cand_fail = cand_n = 0
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        recs = build_objects(tmp, count)
        checker = HandCollisionChecker(gripper, cover_spacing_m=cfg.analyze.cover_spacing_m, batch_poses=cfg.analyze.batch_poses)
        for rec in recs:
            arrays = analysis_arrays(rec, cfg, checker, args.analysis)
            N, A = np.asarray(arrays["collision_free"]).shape
            c0 = time.process_time()
            plan = lplanning.plan_trials(arrays, lab, gripper, gcfg.clearance_m, unit_rng(cfg.seed, "label", rec.id), rec=rec)
            cpu_plan += time.process_time() - c0
            res = {}
            for name in (lab.contact_model, lab.compare_contact_model):
                with ph.GraspSim(rec, gripper, gcfg.grip_force_n, fast, contact=ltrials.ContactModel(name)) as sim:
                    c0 = time.process_time()
                    res[name] = sim.run(plan.trials, motion, crit)
                    cpu_sim += time.process_time() - c0
                    n_sim += len(plan.trials)
                    if len(plan.trials):
                        # the limit on this model: rollout alone over a spread subset of its trials
                        m = min(args.limit_trials, len(plan.trials))
                        sub = plan.trials.take(np.linspace(0, len(plan.trials) - 1, m).astype(int))
                        lim, _ = sim.rollout_limit(sub, motion)
                        limit_s += len(plan.trials) / lim
                        n_limit += m
            main, alt = res[lab.contact_model], res[lab.compare_contact_model]
            agg = llabels.aggregate(plan, main, (N, A), thr, alt=alt)
            _, lbl, valid = candidate_labels(main, K, thr)
            pairs_labelled += int(agg["tried"].sum())
            flips += int(agg["model_flip"].sum())
            flips_n += int(agg["tried"].sum())
            cand_n += int(valid.sum())
            cand_fail += int((valid & ~lbl).sum())
            per_object[rec.id] = {
                "candidates": int(valid.sum()),
                "failed": int((valid & ~lbl).sum()),
                "pairs": int(agg["tried"].sum()),
                "positives": int(agg["label"].sum()),
                "model_flips": int(agg["model_flip"].sum()),
            }
            for c in np.flatnonzero(valid):
                cands.append((rec, plan, c, bool(lbl[c])))
            print(
                f"label benchmark: object {len(per_object)}/{len(recs)} {rec.id}, {time.perf_counter() - t_start:.0f} s",
                file=sys.stderr,
                flush=True,
            )
        # reference: the same trials of a spread subset of candidates, per fast label
        rng = np.random.default_rng(0)
        chosen = []
        for cls in (True, False):
            idx = [i for i, x in enumerate(cands) if x[3] == cls]
            chosen += list(rng.choice(idx, size=min(args.ref_per_class, len(idx)), replace=False)) if idx else []
        by_obj: dict = {}
        for i in chosen:
            rec, plan, c, f = cands[i]
            by_obj.setdefault(rec.id, (rec, plan, []))[2].append((c, f))
        fast_lab, ref_lab, lift_lab, ref_valid = [], [], [], []
        c_ref = time.process_time()
        for rec, plan, items in by_obj.values():
            cs = np.array([c for c, _ in items])
            rows = (cs[:, None] * K + np.arange(K)[None, :]).ravel()
            tr = plan.trials.take(rows)
            with ph.GraspSim(rec, gripper, gcfg.grip_force_n, ref, contact=ltrials.ContactModel(lab.contact_model)) as sim:
                _, rl, rv = candidate_labels(sim.run(tr, motion, crit), K, thr)
            with ph.GraspSim(rec, gripper, gcfg.grip_force_n, fast, contact=ltrials.ContactModel(lab.contact_model)) as sim:
                _, ll, _ = candidate_labels(sim.run(tr, replace(motion, support="lift"), crit), K, thr)
            fast_lab += [f for _, f in items]
            ref_lab += list(rl)
            ref_valid += list(rv)
            lift_lab += list(ll)
        c_ref = time.process_time() - c_ref
    fl, rl, rv, ll = (np.array(x, bool) for x in (fast_lab, ref_lab, ref_valid, lift_lab))
    fl, rl, ll = fl[rv], rl[rv], ll[rv]
    limit = n_sim / limit_s if limit_s else None
    trial_rate = n_sim / cpu_sim if cpu_sim else None
    exceptions = [
        k
        for k, o in per_object.items()
        if o["candidates"] >= 20 and min(o["failed"], o["candidates"] - o["failed"]) < 0.1 * o["candidates"]
    ]
    out = {
        "benchmark": "label",
        "smoke": args.smoke,
        "pairs_per_object": lab.pairs_per_object,
        "objects": len(per_object),
        "object_set": f"primitive, first {count} (seed {cfg.seed})",
        "trials": n_sim,
        "trials_per_core_s": round(trial_rate, 1) if trial_rate else None,
        "limit_trials_per_core_s": round(limit, 1) if limit else None,
        "ratio_to_limit": round(trial_rate / limit, 3) if limit and trial_rate else None,
        "limit_trials_timed": n_limit,
        "steps_per_trial": ltrials.trial_steps(motion, fast.timestep_s),
        "labels_per_core_s": round(pairs_labelled / (cpu_sim + cpu_plan), 2) if cpu_sim else None,
        "pairs_labelled": pairs_labelled,
        "candidates": cand_n,
        "candidate_fail_share": rate(cand_fail, cand_n),
        "objects_below_min_class_share": exceptions,
        "reference": {
            "timestep_s": ref.timestep_s,
            "iterations": ref.solver_iterations,
            "ls_iterations": ref.ls_iterations,
            "candidates": int(len(rl)),
            "reference_positives": int(rl.sum()),
            "reference_negatives": int((~rl).sum()),
            "agreement_by_class": {
                "positive": rate(int((fl & rl).sum()), int(rl.sum())),
                "negative": rate(int((~fl & ~rl).sum()), int((~rl).sum())),
            },
            "agreement_by_fast_label": {
                "positive": rate(int((fl & rl).sum()), int(fl.sum())),
                "negative": rate(int((~fl & ~rl).sum()), int((~fl).sum())),
            },
            "cpu_seconds": round(c_ref, 1),
        },
        "protocols": {
            "compared": "weight from touch (stage) vs from lift, same candidates and trials",
            "labels_differ": rate(int((fl != ll).sum()), int(len(fl))),
            "positive_touch": int(fl.sum()),
            "positive_lift": int(ll.sum()),
        },
        "contact_models": {
            "compared": f"{lab.contact_model} vs {lab.compare_contact_model}",
            "pair_labels_flip": rate(flips, flips_n),
        },
        "targets": {
            "candidate_fail_share": 0.25,
            "agreement_per_class": 0.95,
            "candidates_per_class": 100,
            "ratio_to_limit": 0.8,
        },
        "per_object": per_object,
        "wall_s": round(time.perf_counter() - t_start, 1),
        "mujoco": mujoco.__version__,
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
