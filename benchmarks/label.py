"""stage=label on the primitive set: what physics decides, how fast against MuJoCo's own stepping
rate, and how well the labels agree with a fine reference setting.

Objects: the first ``--objects`` primitives of ``objects=primitive`` (generated from the default
seed 0, so the subset is the same on every run; ``--full`` takes all 200), built by
stage=meshes and analysed with the default ``analyze.*`` (or read from ``--analysis DIR``, an
``out/analysis/<set>`` folder made with the default config); the default ``label.*`` budget,
one thread, the unit seeds of the stage.

* ``trials_per_core_s``: trials / CPU seconds of ``labeling.schedule.run_plan`` (controls,
  per-trial models, rollout, evaluation) over every trial simulated under both contact models.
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

* the run follows the ``label.*`` defaults: the sequential rule (``label.sequential``), the
  early stop (``label.early_stop``), the comparison model on an audit sample
  (``label.compare_sample``: sized here for ``--audit-set-objects`` objects, 191 by default, the
  paper's set, since that is the set whose flip rate the audit measures; ``steps_per_trial`` is
  the mean over the simulated trials).

``--compare``: one JSON line with the rule before (every trial to its end, every candidate
under both contact models: ``label.early_stop=false label.sequential=off
label.compare_sample=all``) and the defaults side by side on the same candidates and world
draws: labels/core-s, trials/core-s, steps/trial, the pairs' agreement by class with the fine
reference (up to ``--ref-per-class`` pairs of each label of the rule before, every trial of
every candidate of the pair re-run at the fine setting), the labels' reproducibility under
independent world draws (the same candidates labelled with a second seed: the share of each
class labelled the same), the flip rate between the contact models with its interval, and the
new rule against the full budget (pair labels, candidate labels and trial outcomes that differ
on the same draws: the sequential rule's and the early stop's error rates).

    .venv/bin/python benchmarks/label.py [--objects 24] [--full] [--analysis DIR] [--ref-per-class 200]
    .venv/bin/python benchmarks/label.py --compare [--objects 8] [--ref-per-class 100]
    .venv/bin/python benchmarks/label.py --smoke [--compare]   # every code path at a tiny size (seconds): not a measurement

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


def label_objects(objs, lab, cfg, gripper, audit_objects, limit_trials=0, second_seed=False):
    """Label every object under ``lab`` (the stage's procedure: plan, the main model, the
    comparison model on the audit sample), timed; with ``second_seed`` the same candidates also
    under a second world draw (main model, untimed). Returns the per-object records and totals."""
    from datagen.units import unit_rng
    from labeling import labels as llabels
    from labeling import physics as ph
    from labeling import planning as lplanning
    from labeling import schedule
    from labeling import trials as ltrials

    out, tot = [], dict(cpu=0.0, trials=0, steps=0, limit_s=0.0, limit_n=0)
    audit_n = schedule.audit_pairs(lab, audit_objects)
    for rec, arrays in objs:
        N, A = np.asarray(arrays["collision_free"]).shape
        rng = unit_rng(cfg.seed, "label", rec.id)
        c0 = time.process_time()
        plan = lplanning.plan_trials(arrays, lab, gripper, cfg.gripper.clearance_m, rng, rec=rec)
        audit = schedule.audit_candidates(plan, audit_n, rng)
        tot["cpu"] += time.process_time() - c0
        res = {}
        for name, cand in ((lab.contact_model, None), (lab.compare_contact_model, audit)):
            with ph.GraspSim(rec, gripper, cfg.gripper.grip_force_n, lab, contact=ltrials.ContactModel(name)) as sim:
                c0 = time.process_time()
                res[name] = schedule.run_plan(sim, plan, lab, candidates=cand)
                tot["cpu"] += time.process_time() - c0
                if limit_trials and len(plan.trials) and cand is None:
                    # the limit on this model: rollout alone over a spread subset of its trials
                    m = min(limit_trials, len(plan.trials))
                    sub = plan.trials.take(np.linspace(0, len(plan.trials) - 1, m).astype(int))
                    lim, _ = sim.rollout_limit(sub, lab)
                    tot["limit_s"] += (
                        int(res[name].ran.sum())
                        * (res[name].steps[res[name].ran].mean() / ltrials.trial_steps(lab, lab.timestep_s))
                        / lim
                    )
                    tot["limit_n"] += m
        main, alt = res[lab.contact_model], res[lab.compare_contact_model]
        tot["trials"] += int(main.ran.sum() + alt.ran.sum())
        tot["steps"] += int(main.steps.sum() + alt.steps.sum())
        agg = llabels.aggregate(plan, main, (N, A), lab.quality_threshold, alt=alt)
        o = {"rec": rec, "plan": plan, "main": main, "agg": agg, "N": N, "A": A}
        if second_seed:
            plan_b = lplanning.redraw_world(plan, lab, unit_rng(cfg.seed + 1, "label", rec.id), rec=rec)
            with ph.GraspSim(rec, gripper, cfg.gripper.grip_force_n, lab, contact=ltrials.ContactModel(lab.contact_model)) as sim:
                o["agg_b"] = llabels.aggregate(plan_b, schedule.run_plan(sim, plan_b, lab), (N, A), lab.quality_threshold)
        out.append(o)
        print(
            f"label benchmark: {rec.id} labelled ({lab.sequential}, early stop {lab.early_stop}, compare {lab.compare_sample})",
            file=sys.stderr,
            flush=True,
        )
    return out, tot


def cost_figures(recs, tot, lab):
    from labeling.report import rate

    pairs = int(sum(int(o["agg"]["tried"].sum()) for o in recs))
    flips = int(sum(int(o["agg"]["model_flip"].sum()) for o in recs))
    audited = int(sum(int((o["agg"]["audited"] & o["agg"]["tried"]).sum()) for o in recs))
    fr = rate(flips, audited)
    return {
        "labels_per_core_s": round(pairs / tot["cpu"], 2) if tot["cpu"] else None,
        "trials_per_core_s": round(tot["trials"] / tot["cpu"], 1) if tot["cpu"] else None,
        "steps_per_trial": round(tot["steps"] / tot["trials"], 1) if tot["trials"] else None,
        "trials": tot["trials"],
        "pairs_labelled": pairs,
        "cpu_s": round(tot["cpu"], 1),
        "flip_rate": fr,
        "flip_rate_half_width": round(0.5 * (fr["ci95"][1] - fr["ci95"][0]), 4) if fr["n"] else None,
        "pairs_audited": audited,
    }


def reproducibility(recs):
    """Per class of the first seed's label: pairs tried under both seeds labelled the same."""
    from labeling.report import rate

    a = np.concatenate([o["agg"]["label"][o["agg"]["tried"] & o["agg_b"]["tried"]] for o in recs])
    b = np.concatenate([o["agg_b"]["label"][o["agg"]["tried"] & o["agg_b"]["tried"]] for o in recs])
    return {"positive": rate(int((a & b).sum()), int(a.sum())), "negative": rate(int((~a & ~b).sum()), int((~a).sum()))}


def new_rule(lab, overrides):
    """``lab`` with the ``--new KEY=VALUE`` values (parsed as the field's type), checked."""
    from dataclasses import fields

    types = {f.name: type(getattr(lab, f.name)) for f in fields(lab)}
    values = {}
    for item in overrides:
        key, _, text = item.partition("=")
        key = key.removeprefix("label.")
        if key not in types:
            raise SystemExit(f"--new {item}: label has no key {key!r}")
        t = types[key]
        values[key] = (text.lower() in ("1", "true", "yes")) if t is bool else t(text)
    new = replace(lab, **values)
    problems = new.check()
    if problems:
        raise SystemExit(f"--new: {problems[0][0]} {problems[0][1]}")
    return new


def compare(args, objs, cfg, gripper):
    """The rule before and the defaults side by side (see the module docstring)."""
    from labeling import physics as ph
    from labeling import schedule
    from labeling import trials as ltrials
    from labeling.labels import label_of
    from labeling.report import rate

    lab = cfg.label
    old_lab = replace(lab, early_stop=False, sequential="off", compare_sample="all")
    lab = new_rule(lab, args.new)
    ref = replace(ltrials.reference_settings(lab), early_stop=False, sequential="off")
    K, Kn, thr = int(old_lab.trials), int(lab.trials), lab.quality_threshold
    runs = {}
    for key, L in (("before", old_lab), ("new", lab)):
        recs, tot = label_objects(objs, L, cfg, gripper, args.audit_set_objects, second_seed=True)
        runs[key] = (recs, cost_figures(recs, tot, L), reproducibility(recs))
    old_recs, new_recs = runs["before"][0], runs["new"][0]
    # the fine reference: every trial of up to --ref-per-class pairs of each label of the rule before
    rng = np.random.default_rng(0)
    items = [(i, p, bool(o["agg"]["label"][p])) for i, o in enumerate(old_recs) for p in np.flatnonzero(o["agg"]["tried"])]
    chosen = []
    for cls in (True, False):
        idx = [j for j, x in enumerate(items) if x[2] == cls]
        chosen += [items[j] for j in (rng.choice(idx, size=min(args.ref_per_class, len(idx)), replace=False) if idx else [])]
    ref_lab, old_lab_v, new_lab_v = [], [], []
    c_ref = time.process_time()
    for i in sorted({c[0] for c in chosen}):
        o, n = old_recs[i], new_recs[i]
        pairs = np.array([p for j, p, _ in chosen if j == i])
        cand = np.isin(o["plan"].pair, pairs)
        with ph.GraspSim(
            o["rec"], gripper, cfg.gripper.grip_force_n, ref, contact=ltrials.ContactModel(lab.contact_model)
        ) as sim:
            r = schedule.run_plan(sim, o["plan"], ref, candidates=cand)
        v = np.bincount(o["plan"].pair[cand].repeat(K), weights=r.valid.reshape(-1, K)[cand].ravel(), minlength=o["N"])
        s = np.bincount(o["plan"].pair[cand].repeat(K), weights=r.success.reshape(-1, K)[cand].ravel(), minlength=o["N"])
        ok = v[pairs] > 0
        ref_lab += list(label_of(s[pairs], v[pairs], thr)[ok])
        old_lab_v += list(o["agg"]["label"][pairs][ok])
        new_lab_v += list(n["agg"]["label"][pairs][ok])
    c_ref = time.process_time() - c_ref
    rl, ol, nl = (np.array(x, bool) for x in (ref_lab, old_lab_v, new_lab_v))

    def agreement(fl):
        return {"positive": rate(int((fl & rl).sum()), int(rl.sum())), "negative": rate(int((~fl & ~rl).sum()), int((~rl).sum()))}

    # the new rule against the full budget on the same draws (plan and world of the first seed)
    same_cand = n_cand = same_trial = n_trial = 0
    pos_old = pos_same = neg_old = neg_same = 0
    for o, n in zip(old_recs, new_recs, strict=True):
        t = o["agg"]["tried"] & n["agg"]["tried"]
        a, b = o["agg"]["label"][t], n["agg"]["label"][t]
        pos_old, pos_same = pos_old + int(a.sum()), pos_same + int((a & b).sum())
        neg_old, neg_same = neg_old + int((~a).sum()), neg_same + int((~a & ~b).sum())
        if Kn != K:  # other world draws: only the pair labels compare
            continue
        _, ca, va = candidate_labels(o["main"], K, thr)
        _, cb, vb = candidate_labels(n["main"], K, thr)
        both = va & vb
        same_cand, n_cand = same_cand + int((ca == cb)[both].sum()), n_cand + int(both.sum())
        ran = n["main"].ran & o["main"].valid & n["main"].valid
        same_trial += int((n["main"].success == o["main"].success)[ran].sum())
        n_trial += int(ran.sum())
    b, nw = runs["before"][1], runs["new"][1]
    return {
        "benchmark": "label",
        "mode": "compare",
        "smoke": args.smoke,
        "objects": len(objs),
        "object_set": f"primitive, first {len(objs)} (seed {cfg.seed})",
        "pairs_per_object": lab.pairs_per_object,
        "rules": {
            "before": f"label.trials={old_lab.trials}, every trial to its end, every candidate under both contact models",
            "new": f"label.trials={lab.trials}, label.sequential={lab.sequential}, label.early_stop={lab.early_stop}, "
            f"label.compare_sample={lab.compare_sample} "
            f"(sized for {args.audit_set_objects} objects: {schedule.audit_pairs(lab, args.audit_set_objects)} pairs per object)",
        },
        "before": {**b, "reproducibility_by_class": runs["before"][2], "agreement_by_class": agreement(ol)},
        "new": {**nw, "reproducibility_by_class": runs["new"][2], "agreement_by_class": agreement(nl)},
        "ratio_new_to_before": {
            k: round(nw[k] / b[k], 3) if b[k] and nw[k] else None
            for k in ("labels_per_core_s", "trials_per_core_s", "steps_per_trial")
        },
        "new_vs_full_budget": {
            "pair_label_same_positive": rate(pos_same, pos_old),
            "pair_label_same_negative": rate(neg_same, neg_old),
            "candidate_label_same": rate(same_cand, n_cand),
            "trial_outcome_same": rate(same_trial, n_trial),
        },
        "reference": {
            "timestep_s": ref.timestep_s,
            "iterations": ref.solver_iterations,
            "pairs": int(len(rl)),
            "reference_positives": int(rl.sum()),
            "reference_negatives": int((~rl).sum()),
            "cpu_seconds": round(c_ref, 1),
        },
        "targets": {"agreement_per_class": 0.95, "labels_per_core_s_ratio": 2.0, "flip_rate_half_width": lab.audit_margin},
        "mujoco": __import__("mujoco").__version__,
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "load_average": [round(x, 2) for x in os.getloadavg()],
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--objects", type=int, default=24, help="first primitives of objects=primitive")
    ap.add_argument("--full", action="store_true", help="the whole primitive set (200 objects)")
    ap.add_argument("--analysis", default=None, help="read the analysis files from this folder")
    ap.add_argument("--limit-trials", type=int, default=145, help="trials per object timed by rollout alone")
    ap.add_argument("--ref-per-class", type=int, default=200, help="reference candidates (pairs with --compare) per fast label")
    ap.add_argument("--audit-set-objects", type=int, default=191, help="objects of the set the audit sample is sized for")
    ap.add_argument("--compare", action="store_true", help="the rule before and the defaults side by side")
    ap.add_argument("--protocols", action="store_true", help="also the reference candidates with the weight from the lift")
    ap.add_argument(
        "--new",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="with --compare: a label.* value of the new rule (repeatable)",
    )
    ap.add_argument("--smoke", action="store_true", help="a tiny run through every code path (not a measurement)")
    args = ap.parse_args()
    if args.smoke:
        args.objects, args.full, args.limit_trials, args.ref_per_class, args.protocols = 2, False, 8, 3, True

    import mujoco

    from datagen.collision import HandCollisionChecker
    from datagen.config import Config
    from labeling import physics as ph
    from labeling import trials as ltrials
    from labeling.report import rate

    cfg = Config()
    if args.smoke:
        cfg.label = replace(cfg.label, pairs_per_object=4)
        cfg.analyze = replace(cfg.analyze, contacts=500, cone_contacts=250)
    lab, gcfg = cfg.label, cfg.gripper
    gripper = gcfg.model()
    ref = replace(ltrials.reference_settings(lab), early_stop=False, sequential="off")
    K, thr = int(lab.trials), lab.quality_threshold
    count = 200 if args.full else args.objects
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        recs = build_objects(tmp, count)
        checker = HandCollisionChecker(gripper, cover_spacing_m=cfg.analyze.cover_spacing_m, batch_poses=cfg.analyze.batch_poses)
        objs = [(rec, analysis_arrays(rec, cfg, checker, args.analysis)) for rec in recs]
        if args.compare:
            out = compare(args, objs, cfg, gripper)
            out["wall_s"] = round(time.perf_counter() - t_start, 1)
            print(json.dumps(out))
            return
        labelled, tot = label_objects(objs, lab, cfg, gripper, args.audit_set_objects, limit_trials=args.limit_trials)
        per_object, cands = {}, []
        cand_fail = cand_n = 0
        for o in labelled:
            rec, plan, agg = o["rec"], o["plan"], o["agg"]
            _, lbl, valid = candidate_labels(o["main"], K, thr)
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
        # reference: the full trials of a spread subset of candidates, per fast label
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
                _, rl, rv = candidate_labels(sim.run(tr, ref), K, thr)
            if args.protocols:
                with ph.GraspSim(rec, gripper, gcfg.grip_force_n, lab, contact=ltrials.ContactModel(lab.contact_model)) as sim:
                    _, ll, _ = candidate_labels(sim.run(tr, replace(lab, support="lift")), K, thr)
                lift_lab += list(ll)
            fast_lab += [f for _, f in items]
            ref_lab += list(rl)
            ref_valid += list(rv)
        c_ref = time.process_time() - c_ref
    fl, rl, rv = (np.array(x, bool) for x in (fast_lab, ref_lab, ref_valid))
    fl, rl = fl[rv], rl[rv]
    ll = np.array(lift_lab, bool)[rv] if args.protocols else None
    cost = cost_figures(labelled, tot, lab)
    limit = cost["trials"] / tot["limit_s"] if tot["limit_s"] else None
    trial_rate = cost["trials_per_core_s"]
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
        "trials": cost["trials"],
        "trials_per_core_s": trial_rate,
        "limit_trials_per_core_s": round(limit, 1) if limit else None,
        "ratio_to_limit": round(trial_rate / limit, 3) if limit and trial_rate else None,
        "limit_trials_timed": tot["limit_n"],
        "steps_per_trial": cost["steps_per_trial"],
        "labels_per_core_s": cost["labels_per_core_s"],
        "pairs_labelled": cost["pairs_labelled"],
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
            "compared": "weight from touch (stage) vs from lift, same candidates and trials"
            if args.protocols
            else "not run (--protocols)",
            "labels_differ": rate(int((fl != ll).sum()), int(len(fl))) if ll is not None else rate(0, 0),
            "positive_touch": int(fl.sum()),
            "positive_lift": int(ll.sum()) if ll is not None else 0,
        },
        "contact_models": {
            "compared": f"{lab.contact_model} vs {lab.compare_contact_model}",
            "pair_labels_flip": cost["flip_rate"],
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
