"""stage=label: physical validation of the analytic grasp candidates in MuJoCo (Franka hand).

One unit per object: read ``<out>/analysis/<set>/<id>.h5``, choose the trial budget
(:func:`labeling.physics.plan_trials`), run every trial of the object in one model through
``mujoco.rollout`` (:class:`labeling.physics.GraspSim`), and write
``<out>/labels/<set>/<id>.h5``: the analysis datasets copied, plus ``physics/trials``,
``physics/success``, ``physics/invalid`` (N,A) uint8, ``quality`` (N,) float32, ``label`` and
``tried`` (N,) bool (see docs/dataset-format.md, section labels). After the units,
``summary.json`` in the same folder lists per-object trials, success rates and times, and the
budget: how many trials the chosen budget means for the whole set and how long it takes at the
measured rate, against the exhaustive budget (every collision-free candidate).
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from datagen.paths import analysis_dir, labels_dir, meshes_dir
from datagen.units import SkipUnit, Summary, Unit, atomic_output, run_stage, unit_seed, write_json_atomic

STAGE = "label"
ANALYSIS_REQUIRED = ("p1", "p2", "width_m", "analytic_ok", "approach_angles", "collision_free")
OWN = ("physics", "quality", "label", "tried")    # datasets this stage writes (never copied)


def list_units(cfg) -> list[Unit]:
    """One unit per object of the set's catalog, in catalog order."""
    from meshes.catalog import load_catalog

    records = load_catalog(meshes_dir(cfg))
    adir, ldir = analysis_dir(cfg), labels_dir(cfg)
    return [Unit(id=r.id, output=str(ldir / f"{r.id}.h5"),
                 payload={"object_dir": str(r.dir), "analysis": str(adir / f"{r.id}.h5")})
            for r in records]


def read_analysis(path: Path) -> tuple[dict, dict]:
    """The arrays a label run needs, checked, and the file's root attributes.

    Raises :class:`SkipUnit` naming the file and the problem for a missing file, an unknown
    schema, a missing dataset or inconsistent shapes."""
    from datagen.schema import SchemaError, open_checked

    if not path.is_file():
        raise SkipUnit(f"{path}: no analysis file (run stage=analyze first)")
    try:
        f = open_checked(path, "analysis")
    except (SchemaError, OSError) as e:
        raise SkipUnit(f"{path}: {e}") from None
    with f:
        missing = [k for k in ANALYSIS_REQUIRED if k not in f]
        if missing:
            raise SkipUnit(f"{path}: missing dataset(s) {missing}")
        arrays = {k: f[k][()] for k in ANALYSIS_REQUIRED}
        if "antipodal" in f:
            arrays["antipodal"] = f["antipodal"][()]
        attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
    N, A = len(arrays["p1"]), len(arrays["approach_angles"])
    expect = {"p1": (N, 3), "p2": (N, 3), "width_m": (N,), "analytic_ok": (N,), "approach_angles": (A,),
              "collision_free": (N, A)}
    for k, shape in expect.items():
        if arrays[k].shape != shape:
            raise SkipUnit(f"{path}: dataset {k} has shape {arrays[k].shape}, expected {shape}")
    for k in ("p1", "p2", "width_m", "approach_angles"):
        if not np.isfinite(arrays[k]).all():
            raise SkipUnit(f"{path}: dataset {k} has non-finite values")
    return arrays, attrs


def process(unit: Unit, cfg, rng) -> dict:
    """Label one object: plan, simulate, aggregate, write the labels file atomically."""
    import h5py

    from datagen.schema import write_array, write_root_attrs
    from labeling import physics
    from meshes.catalog import load_object

    t0 = time.perf_counter()
    apath = Path(unit.payload["analysis"])
    arrays, attrs = read_analysis(apath)
    try:
        rec = load_object(unit.payload["object_dir"])
    except (FileNotFoundError, ValueError, KeyError) as e:
        raise SkipUnit(f"{unit.payload['object_dir']}: {e}") from None
    lab, gripper = cfg.label, cfg.gripper.model()
    N, A = arrays["collision_free"].shape
    plan = physics.plan_trials(arrays, lab, gripper, cfg.gripper.clearance_m, rng)
    t_sim, c_sim = time.perf_counter(), time.process_time()
    try:
        sim = physics.GraspSim(rec, gripper, cfg.gripper.grip_force_n, physics.Settings.from_config(lab),
                               threads=lab.threads)
    except ValueError as e:       # MuJoCo's compile error: a hull it cannot use
        raise SkipUnit(f"{rec.id}: MuJoCo cannot build the object's model from {rec.dir}: {e}") from None
    with sim:
        results = sim.run(plan.trials, physics.Motion.from_config(lab),
                          physics.Criterion(lab.min_finger_gap_m, lab.max_slip_m))
    sim_s, cpu_s = time.perf_counter() - t_sim, time.process_time() - c_sim
    agg = physics.aggregate(plan, results, (N, A), lab.quality_threshold)

    n_trials = len(plan.trials)
    n_valid = int(results.valid.sum())
    n_succ = int(results.success.sum())
    stats = {
        "pairs": int(N), "pairs_eligible": plan.eligible, "pairs_tried": int(agg["tried"].sum()),
        "candidates_tried": int(len(plan.pair)), "candidates_all": plan.candidates_all,
        "trials_per_candidate": int(plan.per_candidate), "trials_run": n_trials, "trials_valid": n_valid,
        "trials_invalid": n_trials - n_valid, "trials_success": n_succ,
        "success_rate": float(n_succ / n_valid) if n_valid else None,
        "positives": int(agg["label"].sum()),
        # CPU seconds of the simulation (the per-core rate; wall time grows with contention)
        "sim_seconds": round(sim_s, 4), "sim_cpu_seconds": round(cpu_s, 4),
        "trials_per_cpu_s": round(n_trials / cpu_s, 2) if cpu_s > 0 else 0.0,
        "steps_per_trial": physics.Motion.from_config(lab).steps(lab.timestep_s),
    }
    with atomic_output(unit.output) as tmp:
        with h5py.File(apath, "r") as src, h5py.File(tmp, "w") as dst:
            for name in src:
                if name not in OWN:
                    src.copy(src[name], dst, name=name)
            write_root_attrs(dst, "labels", cfg.hash(), object_id=rec.id, gripper=cfg.gripper.name,
                             seed=unit_seed(cfg.seed, STAGE, unit.id),
                             analysis_config_hash=str(attrs.get("config_hash", "")),
                             timestep_s=lab.timestep_s, quality_threshold=lab.quality_threshold,
                             stats=json.dumps(stats),
                             **{k: (np.nan if v is None else v) for k, v in stats.items()})
            g = dst.create_group("physics")
            for k in ("trials", "success", "invalid"):
                write_array(g, k, agg[k])
            for k in ("quality", "label", "tried"):
                write_array(dst, k, agg[k])
    stats["unit_seconds"] = round(time.perf_counter() - t0, 4)
    # manifest counts are summed over units: only additive quantities
    return {k: v for k, v in stats.items()
            if k not in ("success_rate", "trials_per_cpu_s", "steps_per_trial", "trials_per_candidate")}


def _object_stats(path: Path) -> dict | None:
    import h5py

    try:
        with h5py.File(path, "r") as f:
            return json.loads(f.attrs["stats"])
    except (OSError, KeyError, ValueError):
        return None


def set_summary(cfg, units: list[Unit]) -> dict:
    """Per-object statistics of every labels file of the set, totals and the budget figures.

    The projection scales this run's mean trials per object to every object of the set, at the
    measured rate per CPU core; "exhaustive" is every collision-free candidate of every
    analytic pass with ``label.trials`` trials each."""
    objects = {}
    for u in units:
        st = _object_stats(Path(u.output)) if Path(u.output).exists() else None
        if st is not None:
            objects[u.id] = st
    tot = {k: int(sum(o[k] for o in objects.values())) for k in
           ("trials_run", "trials_valid", "trials_invalid", "trials_success", "positives", "pairs_tried",
            "candidates_tried", "candidates_all", "pairs_eligible")}
    sim_s = float(sum(o["sim_seconds"] for o in objects.values()))
    cpu_s = float(sum(o["sim_cpu_seconds"] for o in objects.values()))
    rate = tot["trials_run"] / cpu_s if cpu_s > 0 and tot["trials_run"] else None
    scale = len(units) / max(len(objects), 1)
    budget_trials = tot["trials_run"] * scale
    full_trials = tot["candidates_all"] * cfg.label.trials * scale

    def core_hours(n):
        return round(n / rate / 3600.0, 4) if rate else None

    return {
        "stage": STAGE, "set": cfg.objects.name, "config_hash": cfg.hash(),
        "budget": {"pairs_per_object": cfg.label.pairs_per_object, "angles_per_pair": cfg.label.angles_per_pair,
                   "trials": cfg.label.trials, "steps_per_trial": next(iter(objects.values()))["steps_per_trial"]
                   if objects else None, "timestep_s": cfg.label.timestep_s},
        "totals": {**tot, "sim_seconds": round(sim_s, 3), "sim_cpu_seconds": round(cpu_s, 3),
                   "success_rate": tot["trials_success"] / tot["trials_valid"] if tot["trials_valid"] else None},
        "projection": {
            "objects_labelled": len(objects), "objects_in_set": len(units),
            "trials_per_s_per_core": round(rate, 2) if rate else None,
            "budget_trials_set": int(round(budget_trials)), "budget_core_hours_set": core_hours(budget_trials),
            "exhaustive_trials_set": int(round(full_trials)), "exhaustive_core_hours_set": core_hours(full_trials),
        },
        "objects": {k: {"trials": o["trials_run"], "valid": o["trials_valid"], "invalid": o["trials_invalid"],
                        "success_rate": o["success_rate"], "positives": o["positives"],
                        "pairs_tried": o["pairs_tried"], "seconds": o["sim_seconds"],
                        "cpu_seconds": o["sim_cpu_seconds"]}
                    for k, o in objects.items()},
    }


def run(cfg) -> Summary:
    units = list_units(cfg)
    out = labels_dir(cfg)
    summary = run_stage(STAGE, cfg, units, process, out, desc="label")
    report = set_summary(cfg, units)
    write_json_atomic(out / "summary.json", report)
    p = report["projection"]
    summary.extra["label"] = report["projection"] | {"summary_json": str(out / "summary.json")}
    print(f"[label] {report['totals']['trials_run']} trials ({report['totals']['trials_invalid']} invalid) on "
          f"{p['objects_labelled']} objects at {p['trials_per_s_per_core']} trials/s per core; "
          f"success rate {report['totals']['success_rate']}")
    print(f"[label] budget {cfg.label.pairs_per_object} pairs x {cfg.label.angles_per_pair} angles x "
          f"{cfg.label.trials} trials: {p['budget_trials_set']} trials for the set = "
          f"{p['budget_core_hours_set']} core-hours; exhaustive (every collision-free candidate): "
          f"{p['exhaustive_trials_set']} trials = {p['exhaustive_core_hours_set']} core-hours")
    return summary
