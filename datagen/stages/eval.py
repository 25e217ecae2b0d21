"""stage=eval: the paper's two evaluation protocols with the grasp detector, on held-out objects.

A seeded scene ``n<objects>-r<index>``: N objects of the set (with replacement when N exceeds
the set) dropped into the tray and settled, from a generator derived from (seed, eval, scene
key). One work unit = one scene under one protocol, on which every method (``eval.methods``;
with ``eval.single_shot`` also each method's single-shot perception variant) runs with the same
random streams (:mod:`training.evaluate`):

* ``single_grasp`` (the paper's Table 1), units ``n<objects>-s<index>`` on the first
  ``eval.scenes`` scenes of each level: one grasp per scene; AS, CFR, GSR;
* ``clutter_removal`` (Table 2), units ``n<objects>-r<index>`` on the first ``eval.rounds``
  scenes: clear the tray, an object removed after ``eval.max_failures`` successive failures;
  GSR, GCR.

Scene k's two units drop the same scene, so the protocols are compared on the same scenes too;
adding scenes or rounds only adds units.

Success is the targeted object lifted and held; another object coming up is counted apart
(``wrong_object``). Every rate is reported with its count and a 95 % Wilson interval. A detection
that finds no grasp while objects are left is diagnosed (where the candidates died, what blocked
the approaches) and the report totals it.

Held out by construction: the CPN checkpoint's data manifest lists its training objects by
content hash (:mod:`training.heldout`); the stage refuses an object set containing any of them
unless ``eval.allow_seen_objects=true``, and then marks every table "seen objects". Without an
``objects=`` choice, ``stage=eval`` uses the held-out procedural set.

The unit writes ``rounds/<id>.json`` (deterministic: same seed, same bytes),
``rounds/<id>.timings.json`` (wall-clock seconds), for the first scene ``rounds/<id>.strip.png``
and, when an attempt failed, ``rounds/<id>.failures.png`` (after closing | after lifting, one row
per failed attempt, captions in the JSON). After the units (a re-run merges whatever units have
finished, so a cluster run can be summarised while it goes on): ``results.json`` (every attempt,
the aggregates per protocol, method and clutter level with intervals, the no-grasp diagnosis),
``report.md``, ``success_vs_clutter.png``, ``strip.png``.

The CPN runs from ``eval.checkpoint``, else the repository's shipped checkpoint
(``checkpoints/cpn-default.pt``), else the best checkpoint of ``stage=train`` in the same output
root (``<out>/train/<train.name>/checkpoints/best.pt``); without any, the ``cpn`` method falls
back to the antipodal scorer (said on the console and in the report).
"""
from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

import numpy as np

from datagen import logs
from datagen.fileio import save_figure
from datagen.paths import meshes_dir, stage_dir
from datagen.units import OutputLock, SkipUnit, Summary, Unit, atomic_output, run_stage, write_json_atomic

log = logs.get(__name__)

METRICS = ("AS", "CFR", "GSR", "GCR")
SINGLE_METRICS = ("AS", "CFR", "GSR")
REMOVAL_METRICS = ("GSR", "GCR")
# What each method is, said wherever results are shown: the normal baseline is a heuristic
# (approach along the inverse normal at a fixed width), not the paper's learned VPN.
METHOD_LABELS = {"cpn": "CPN (learned contact-pair scores)",
                 "cpn_antipodal": "CPN x TSDF antipodal score (the CPN ranked with the analytic prior)",
                 "antipodal": "TSDF antipodal score (analytic)",
                 "normal": "normal-based heuristic (not the paper's VPN)",
                 "vgn": "VGN (learned volumetric grasp quality, orientation, width)",
                 "vpn": "VPN (learned per-point approach and rotation scores)",
                 "truth_antipodal": "UPPER BOUND, reads the true meshes: antipodal pairs of the true surfaces and "
                                    "normals, approach checked in the observed TSDF (not a method a robot can run)"}


def eval_dir(cfg) -> Path:
    return stage_dir(cfg, "eval", cfg.eval.name)


def variant_names(methods, single_shot: bool) -> list[tuple[str, str, str]]:
    """[(name, method, variant)]: the closed loop of every method, then the single shots."""
    out = [(m, m, "loop") for m in methods]
    if single_shot:
        out += [(f"{m}-single", m, "single") for m in methods]
    return out


def resolve_methods(cfg) -> tuple[list[str], str | None, list[str]]:
    """(methods, checkpoint path or None, notes) after the checkpoint fallback."""
    from training.detector import CPN_METHODS, default_checkpoint

    methods = list(dict.fromkeys(cfg.eval.methods))
    notes = []
    ckpt = None
    if any(m in CPN_METHODS for m in methods):
        if cfg.eval.checkpoint:
            if not Path(cfg.eval.checkpoint).is_file():
                raise FileNotFoundError(f"eval.checkpoint: {cfg.eval.checkpoint} does not exist")
            ckpt = str(Path(cfg.eval.checkpoint).resolve())
        else:
            trained = stage_dir(cfg, "train", cfg.train.name) / "checkpoints" / "best.pt"
            found = default_checkpoint() or (trained if trained.is_file() else None)
            ckpt = str(found) if found is not None else None
        if ckpt is None:
            msg = ("no CPN checkpoint: eval.checkpoint is unset, the repository ships no "
                   f"checkpoints/cpn-default.pt and there is no {trained}, so the cpn method falls back "
                   "to the antipodal scorer (train one with stage=train, or pass eval.checkpoint=PATH)")
            notes.append(msg)
            i = min(methods.index(m) for m in methods if m in CPN_METHODS)
            methods = [m for m in methods if m not in CPN_METHODS]
            if "antipodal" not in methods:
                methods.insert(i, "antipodal")
    return methods, ckpt, notes


def volume_source(cpn_checkpoint: str | None, learned: dict) -> tuple[str, str | None]:
    """(method, checkpoint) whose training volume the eval uses (``eval.volume=checkpoint``): the
    CPN's when a CPN method runs, else the first learned baseline's (every checkpoint records its
    volume), else none (``volume.*`` as configured)."""
    if cpn_checkpoint is not None:
        return "cpn", cpn_checkpoint
    return next(iter(learned.items()), ("cpn", None))


def volume_of_checkpoint(cfg, ckpt: str | None, notes: list, method: str = "cpn"):
    """``cfg`` with the training volume (voxel size, truncation) of ``method``'s checkpoint (the
    CPN's; without a CPN method, the first learned baseline's) when ``eval.volume=checkpoint``
    and it differs from ``volume.*``, said in ``notes``; the workspace (``volume.size_m``) stays
    the config's. Every method then sees the same volume."""
    import dataclasses

    if ckpt is None or cfg.eval.volume != "checkpoint":
        return cfg
    from training.checkpoint import load_checkpoint

    vol = load_checkpoint(ckpt).get("volume") or {}
    vs, tr = vol.get("voxel_size_m"), vol.get("truncation_m")
    if not vs or not tr:
        return cfg
    v = cfg.volume
    if abs(vs - v.voxel_size_m) <= 1e-9 and abs(tr - v.truncation_m) <= 1e-9:
        return cfg
    notes.append(f"volume: {vs * 1000:g} mm voxels, {tr * 1000:g} mm truncation, the {method.upper()} checkpoint's training "
                 f"volume (eval.volume=checkpoint; volume.* asked for {v.voxel_size_m * 1000:g} mm)")
    name = v.name if abs(vs - v.voxel_size_m) <= 1e-9 else f"checkpoint-{vs * 1000:g}mm"
    return dataclasses.replace(cfg, volume=dataclasses.replace(v, name=name, voxel_size_m=float(vs),
                                                               truncation_m=float(tr)))


def resolve_learned(cfg, methods: list, notes: list) -> tuple[list[str], dict]:
    """(methods, {method: checkpoint}) for the learned baselines other than the CPN: each from
    ``eval.checkpoints.<method>``, else the shipped ``checkpoints/<method>-default.pt``, else
    ``<out>/train/<method>/checkpoints/best.pt``; a method without any is left out, with a note."""
    from training.detector import LEARNED, default_checkpoint

    found = {}
    for m in [m for m in methods if m in LEARNED and m != "cpn"]:
        given = getattr(cfg.eval.checkpoints, m, None)
        if given:
            if not Path(given).is_file():
                raise FileNotFoundError(f"eval.checkpoints.{m}: {given} does not exist")
            found[m] = str(Path(given).resolve())
            notes.append(f"{m.upper()} checkpoint: {found[m]}")
            continue
        trained = stage_dir(cfg, "train", m) / "checkpoints" / "best.pt"
        path = default_checkpoint(m) or (trained if trained.is_file() else None)
        if path is None:
            notes.append(f"no {m.upper()} checkpoint: eval.checkpoints.{m} is unset, the repository ships no "
                         f"checkpoints/{m}-default.pt and there is no {trained}, so the {m} method is skipped "
                         f"(train one with stage=train train.model={m} train.name={m})")
            continue
        found[m] = str(path)
        notes.append(f"{m.upper()} checkpoint: {path}")
    return [m for m in methods if m not in LEARNED or m == "cpn" or m in found], found


# --------------------------------------------------------------------------- one round
def _torch_threads(cfg) -> None:
    import torch

    from datagen.runtime import share_threads

    workers = cfg.executor.workers or os.cpu_count() or 1
    if cfg.executor.name != "serial":
        torch.set_num_threads(share_threads(workers))


def process(unit: Unit, cfg, rng: np.random.Generator) -> dict:
    """One scene: drop the objects, run every method variant on it under the unit's protocols
    (payload ``single_grasp`` / ``clutter_removal``; without them, clutter removal only)."""
    from datagen.scene import drop_objects
    from datagen.units import unit_rng
    from meshes.catalog import load_catalog
    from training.detector import make_detector
    from training.evaluate import ClutterWorld, Evaluator

    _torch_threads(cfg)
    p = unit.payload
    protocol = p.get("protocol", "clutter_removal")
    do_single, do_removal = protocol == "single_grasp", protocol == "clutter_removal"
    if p.get("scene", unit.id) != unit.id:
        # The scene's generator (the drop and every method's streams) comes from the scene key,
        # shared by the single-grasp and clutter-removal units of that scene: both see the same scene.
        rng = unit_rng(cfg.seed, "eval", p["scene"])
    records = load_catalog(meshes_dir(cfg))
    n = int(p["objects"])
    idx = rng.choice(len(records), size=n, replace=n > len(records))
    chosen = [records[i] for i in idx]
    drop = drop_objects(chosen, rng, cfg.scenes, cfg.camera)
    if drop.warnings:
        raise SkipUnit(f"drop raised MuJoCo warnings: {drop.warnings}")
    if not drop.kept.any():
        raise SkipUnit("every dropped object left the tray")
    variant_seed = int(rng.integers(2**63 - 1))
    device = p.get("device", "cpu")
    learned = p.get("checkpoints") or {}
    detectors = {m: make_detector(m, cfg, learned.get(m, p.get("checkpoint")), device) for m in p["methods"]}
    world = ClutterWorld(chosen, drop.T_world_object, drop.kept, cfg)
    for d in detectors.values():
        if hasattr(d, "bind_world"):            # the upper bound reads the true meshes
            d.bind_world(world)
    max_attempts = cfg.eval.max_attempts or 2 * n + 2
    keep_failures = int(getattr(cfg.eval, "failure_strips", 0))
    results, single, timings, strip, failures = {}, {}, {}, None, []
    try:
        for name, method, variant in variant_names(p["methods"], cfg.eval.single_shot):
            ev = Evaluator(world, detectors[method], variant, cfg)
            tm = timings.setdefault(name, {})
            if do_single:
                t0 = time.perf_counter()
                frames = [] if keep_failures else None
                res = ev.single(np.random.default_rng(variant_seed), frames)
                a = res["attempt"]
                if a is not None:
                    tm["single_grasp"] = {"seconds": round(time.perf_counter() - t0, 3),
                                          "detect_s": a.pop("detect_s"), "attempt_s": a.pop("seconds")}
                    if frames and not a["success"]:
                        failures.append(({"variant": name, "protocol": "single_grasp", "attempt": 0,
                                          "target_id": a["target_id"], "wrong_object": a["wrong_object"]}, frames))
                single[name] = {"method": method, "variant": variant, **res}
            if do_removal:
                t0 = time.perf_counter()
                frames = [] if (p.get("strip") and strip is None) else None
                fails = [] if keep_failures else None
                res = ev.run(np.random.default_rng(variant_seed), max_attempts, cfg.eval.max_failures, frames, fails)
                tm["clutter_removal"] = {"seconds": round(time.perf_counter() - t0, 3),
                                         "detect_s": [a.pop("detect_s") for a in res["attempts"]],
                                         "attempt_s": [a.pop("seconds") for a in res["attempts"]]}
                results[name] = {"method": method, "variant": variant, **res}
                if frames:
                    strip = (name, frames)
                for i, fr in fails or []:
                    a = res["attempts"][i]
                    failures.append(({"variant": name, "protocol": "clutter_removal", "attempt": i,
                                      "target_id": a["target_id"], "wrong_object": a["wrong_object"]}, fr))
    finally:
        world.close()
    out = {"round": unit.id, "scene": p.get("scene", unit.id), "objects_dropped": n, "level_round": int(p["round"]),
           "seed": int(p["seed"]), "variant_seed": variant_seed,
           "objects": [r.id for r in chosen], "kept": drop.kept.tolist(),
           "T_world_object": np.round(drop.T_world_object, 6).tolist(),
           "protocols": [protocol],
           "variants": results, "single_grasp": single}
    out_path = Path(unit.output)
    write_json_atomic(out_path.with_name(f"{unit.id}.timings.json"), timings)
    if strip is not None:
        _write_strip(out_path.with_name(f"{unit.id}.strip.png"), strip[1])
        out["strip_variant"] = strip[0]
    failures = [(c, f) for c, f in failures if len(f) >= 2][:keep_failures]
    if failures:
        _write_rows(out_path.with_name(f"{unit.id}.failures.png"), [f[:2] for _, f in failures])
        out["failure_strip"] = [c for c, _ in failures]
    write_json_atomic(out_path, out)
    attempts = sum(len(r["attempts"]) for r in results.values()) + sum(r["attempt"] is not None
                                                                      for r in single.values())
    successes = (sum(a["success"] for r in results.values() for a in r["attempts"])
                 + sum(bool(r["attempt"] and r["attempt"]["success"]) for r in single.values()))
    return {"rounds": int(do_removal), "single_grasp_scenes": int(do_single), "attempts": attempts,
            "successes": successes}


def _write_rows(path: Path, rows: list) -> None:
    """One PNG: each row the frames of one attempt side by side."""
    import imageio.v3 as iio

    with atomic_output(path) as tmp:
        iio.imwrite(tmp, np.concatenate([np.concatenate(r, axis=1) for r in rows], axis=0), extension=".png")


def _write_strip(path: Path, frames: list) -> None:
    import imageio.v3 as iio

    with atomic_output(path) as tmp:
        iio.imwrite(tmp, np.concatenate(frames, axis=1), extension=".png")


# --------------------------------------------------------------------------- the stage
def prerequisites(cfg) -> list[tuple[str, str]]:
    """The stages to run before this one (:func:`datagen.stages.run_stage_module`): a missing
    generated object set costs seconds, so stage=meshes builds it rather than the user being sent
    away; a folder set must be imported by the user."""
    mdir = meshes_dir(cfg)
    if (mdir / "catalog.json").is_file():
        return []
    if cfg.objects.kind == "folder":
        raise FileNotFoundError(f"no object set at {mdir}: run stage=meshes objects={cfg.objects.name} first")
    return [("meshes", f"the object set {cfg.objects.name!r}")]


def run(cfg) -> Summary:
    """The stage under its output folder's lock, held until its last summary file is written
    (the lock is re-entrant: the runner's own acquire nests inside)."""
    with OutputLock(eval_dir(cfg), "eval", cfg.executor.lock_wait_s):
        return _run(cfg)


def _run(cfg) -> Summary:
    from datagen.units import unit_seed
    from meshes.catalog import load_catalog

    mdir = meshes_dir(cfg)
    if not (mdir / "catalog.json").is_file():
        raise FileNotFoundError(f"no object set at {mdir}: run stage=meshes objects={cfg.objects.name} first")
    records = load_catalog(mdir)
    if not records:
        raise ValueError(f"object set {mdir} is empty")
    # the object folders must be those stage=meshes wrote (checksums in its manifest)
    from datagen.units import check_against_manifest

    check_against_manifest([Path(r.dir) for r in records], mdir, cfg.data_mismatch)

    from training.detector import CPN_METHODS
    from training.heldout import check_held_out_all

    methods, ckpt, notes = resolve_methods(cfg)
    methods, learned = resolve_learned(cfg, methods, notes)
    if not methods:
        raise ValueError("eval.methods: no method left to run: " + "; ".join(notes))
    # the training objects of every checkpoint the eval uses (the CPN's and each learned baseline's)
    uses_cpn = ckpt is not None and any(m in CPN_METHODS for m in methods)
    held = check_held_out_all(load_catalog(mdir), ({"cpn": ckpt} if uses_cpn else {}) | dict(learned),
                              cfg.eval.allow_seen_objects, cfg.objects.name)
    if held["status"] == "seen objects":
        notes.append(f"SEEN OBJECTS: {len(held['seen'])} object(s) of this set are training objects of the "
                     f"checkpoint (eval.allow_seen_objects=true); these figures do not measure generalisation")
    elif held["status"] == "unknown":
        log.info("[eval] held-out status unknown: the checkpoint has no data manifest listing its training objects")
    src, path = volume_source(ckpt if uses_cpn else None, learned)
    cfg = volume_of_checkpoint(cfg, path, notes, src)
    for n in notes:
        log.info(f"[eval] {n}")
    device = "cpu"
    if uses_cpn or learned:
        from datagen.runtime import resolve_device

        device = resolve_device(cfg.eval.device, "eval.device")
    out = eval_dir(cfg)
    units = []
    first = True
    protocols = set(cfg.eval.protocols)
    n_single = cfg.eval.scenes if "single_grasp" in protocols else 0
    n_removal = cfg.eval.rounds if "clutter_removal" in protocols else 0
    for level in cfg.eval.object_counts:
        # Scene k of a level is n<level>-r<k>: its clutter-removal unit has that id, its
        # single-grasp unit n<level>-s<k> drops the same scene (same seed).
        for protocol, count, tag in (("clutter_removal", n_removal, "r"), ("single_grasp", n_single, "s")):
            for r in range(count):
                scene = f"n{int(level):02d}-r{r:03d}"
                uid = f"n{int(level):02d}-{tag}{r:03d}"
                units.append(Unit(uid, str(out / "rounds" / f"{uid}.json"),
                                  {"objects": int(level), "round": r, "scene": scene, "protocol": protocol,
                                   "methods": methods, "checkpoint": ckpt, "checkpoints": learned,
                                   "device": device,
                                   "seed": unit_seed(cfg.seed, "eval", scene),
                                   "strip": bool(cfg.eval.strip and first and protocol == "clutter_removal")}))
                first = first and protocol != "clutter_removal"
    summary = run_stage("eval", cfg, units, process, out, desc="eval rounds")
    rounds = [json.loads(Path(u.output).read_text()) for u in units if Path(u.output).is_file()]
    results = write_results(cfg, out, rounds, methods, ckpt, notes, held)
    summary.extra["results"] = str(out / "results.json")
    summary.extra["report"] = str(out / "report.md")
    for line in table_lines(results):
        log.info(line)
    return summary


def write_results(cfg, out: Path, rounds: list[dict], methods, ckpt, notes, held: dict | None = None) -> dict:
    """results.json, report.md, the plot and the strips from the finished rounds."""
    from training.evaluate import aggregate, aggregate_single, no_grasp_totals

    names = [n for n, _, _ in variant_names(methods, cfg.eval.single_shot)]
    agg = aggregate(rounds)
    single = aggregate_single(rounds)
    held = held or {"status": "unknown", "seen": [], "manifest": None, "training_objects": 0}
    results = {"kind": "eval-results", "version": 2, "config_hash": cfg.hash("eval"), "object_set": cfg.objects.name,
               "preset": cfg.eval.name,
               "methods": methods, "method_labels": {m: METHOD_LABELS[m] for m in methods},
               "variants": names, "checkpoint": ckpt, "notes": notes,
               "held_out": held, "seen_objects": held["status"] == "seen objects",
               "protocols": list(cfg.eval.protocols),
               "object_counts": list(cfg.eval.object_counts), "rounds_per_level": cfg.eval.rounds,
               "scenes_per_level": cfg.eval.scenes,
               "volume": {"shape": list(cfg.volume.shape), "voxel_size_m": cfg.volume.voxel_size_m},
               "camera": {"width": cfg.camera.width, "height": cfg.camera.height, "frames": cfg.eval.frames},
               "aggregates": agg, "single_grasp": single, "no_grasp": no_grasp_totals(rounds), "rounds": rounds}
    results["targets"] = check_targets(results, cfg.eval.targets)
    write_json_atomic(out / "results.json", _finite(results))
    strip_src = next((out / "rounds" / f"{r['round']}.strip.png" for r in rounds
                      if (out / "rounds" / f"{r['round']}.strip.png").is_file()), None)
    if strip_src is not None:
        with atomic_output(out / "strip.png") as tmp:
            shutil.copyfile(strip_src, tmp)
    fails = _failure_strips(out, rounds, cfg.eval.failure_strips)
    if agg or single:
        plot_success(out / "success_vs_clutter.png", agg, single, names, results["seen_objects"])
    with atomic_output(out / "report.md") as tmp:
        Path(tmp).write_text(report_markdown(results, strip_src is not None, bool(agg or single), rounds, fails))
    return results


def _failure_strips(out: Path, rounds: list[dict], limit: int) -> list[dict]:
    """The first ``limit`` failed attempts over the rounds that have a failure strip, copied to
    ``failures.png`` (one row per attempt) with their captions."""
    import imageio.v3 as iio

    rows, caps = [], []
    for r in rounds:
        src = out / "rounds" / f"{r['round']}.failures.png"
        if not src.is_file() or len(caps) >= limit:
            continue
        img = iio.imread(src)
        per = img.shape[0] // max(1, len(r.get("failure_strip", [])))
        for i, c in enumerate(r.get("failure_strip", [])):
            if len(caps) >= limit:
                break
            rows.append(img[i * per:(i + 1) * per])
            caps.append({"round": r["round"], **c})
    if rows and len({x.shape for x in rows}) == 1:
        with atomic_output(out / "failures.png") as tmp:
            iio.imwrite(tmp, np.concatenate(rows, axis=0), extension=".png")
        return caps
    return []


def _finite(o):
    """NaN -> None so results.json is strict JSON."""
    if isinstance(o, float):
        return o if np.isfinite(o) else None
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, list):
        return [_finite(v) for v in o]
    return o


def _fmt(v, pct=True) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "-"
    return f"{100 * v:.1f}" if pct else f"{v:.3f}"


def _cell(iv: dict | None, pct: bool = True) -> str:
    """A rate as "value (k/n, lo-hi)" in %, or a mean as "value (n, lo-hi)"."""
    if not iv or not iv.get("n"):
        return "-"
    if "rate" in iv:
        lo, hi = iv["ci95"]
        return f"{_fmt(iv['rate'])} ({iv['k']}/{iv['n']}, {_fmt(lo)}-{_fmt(hi)})"
    lo, hi = iv["ci95"]
    ci = f", {_fmt(lo)}-{_fmt(hi)}" if lo is not None and np.isfinite(lo) else ""
    return f"{_fmt(iv['mean'])} (n={iv['n']}{ci})"


def _name(variant: str) -> str:
    """Table name of a variant: the normal baseline is labelled a heuristic everywhere."""
    base, _, single = variant.partition("-single")
    label = {"normal": "normal (heuristic)", "truth_antipodal": "truth_antipodal (UPPER BOUND)"}.get(base, base)
    return label + ("-single" if variant.endswith("-single") else "")


def check_targets(results: dict, targets) -> dict:
    """Every variant against ``eval.targets`` at its level: per metric the value, the target,
    met or not and the gap (value - target, negative when missed); AS and CFR of the single-grasp
    protocol, GSR of it too, GCR of clutter removal; and whether the variant is ahead of the
    reference method's same variant (AS and CFR) in the same run. {} when the level was not run."""
    lvl = str(int(targets.level))
    single, removal = results.get("single_grasp") or {}, results.get("aggregates") or {}
    ref_name = str(targets.reference)
    out = {}
    for name in results.get("variants", []):
        s = (single.get(name) or {}).get(lvl)
        r = (removal.get(name) or {}).get(lvl)
        if s is None and r is None:
            continue
        row = {}
        for metric, src in (("AS", s), ("CFR", s), ("GSR", s), ("GCR", r)):
            v = src.get(metric) if src else None
            if v is None or not np.isfinite(v):
                continue
            t = float(getattr(targets, metric))
            row[metric] = {"value": float(v), "target": t, "met": bool(v >= t - 1e-12), "gap": float(v - t)}
        base, _, _ = name.partition("-single")
        ref = ref_name + name[len(base):]
        rs = (single.get(ref) or {}).get(lvl)
        if base != ref_name and s is not None and rs is not None:
            row["ahead_of_reference"] = {m: bool(s[m] > rs[m]) for m in ("AS", "CFR")
                                         if np.isfinite(s[m]) and np.isfinite(rs[m])}
        out[name] = row
    if not out:
        return {}
    return {"level": int(targets.level), "reference": ref_name,
            "targets": {m: float(getattr(targets, m)) for m in ("AS", "CFR", "GSR", "GCR")}, "variants": out}


def target_lines(check: dict) -> list[str]:
    """The report's section on the targets: met, or missed by how much, per method."""
    if not check:
        return []
    t = check["targets"]
    ref = check["reference"]
    lines = [f"## Against the targets at {check['level']} objects", "",
             f"Targets: AS >= {t['AS']:.3f}, CFR >= {100 * t['CFR']:.1f} %, GSR >= {100 * t['GSR']:.1f} % "
             f"(single grasp), GCR >= {100 * t['GCR']:.1f} % (clutter removal), ahead of `{ref}` on the same "
             "scenes (`eval.targets`). Point estimates against the targets; the intervals are in the tables "
             "above.", "",
             f"| method | AS | CFR | GSR | GCR | ahead of {ref} (AS, CFR) |", "|---|---|---|---|---|---|"]
    for name, row in check["variants"].items():
        cells = []
        for m in ("AS", "CFR", "GSR", "GCR"):
            c = row.get(m)
            if c is None:
                cells.append("-")
                continue
            v = f"{c['value']:.3f}" if m == "AS" else f"{100 * c['value']:.1f} %"
            gap = f"{-c['gap']:.3f}" if m == "AS" else f"{-100 * c['gap']:.1f} points"
            cells.append(f"{v}: met" if c["met"] else f"{v}: **missed by {gap}**")
        a = row.get("ahead_of_reference")
        cells.append("-" if not a else ", ".join(f"{m} {'yes' if v else 'no'}" for m, v in a.items()))
        lines.append(f"| {_name(name)} | " + " | ".join(cells) + " |")
    return lines + [""]


def table_lines(results: dict) -> list[str]:
    """The paper's compact tables (rates in %): Table 1 AS / CFR / GSR and Table 2 GSR / GCR per
    clutter level, one row per method variant."""
    levels = [str(c) for c in results["object_counts"]]
    seen = " (SEEN OBJECTS)" if results.get("seen_objects") else ""
    rows = []
    for title, agg, metrics in (("single grasp (Table 1)", results.get("single_grasp") or {}, SINGLE_METRICS),
                                ("clutter removal (Table 2)", results.get("aggregates") or {}, REMOVAL_METRICS)):
        if not agg:
            continue
        rows += [f"{title}{seen}:",
                 "| method | " + " | ".join(f"{lvl} obj: {m}" for lvl in levels for m in metrics) + " |",
                 "|" + "---|" * (1 + len(levels) * len(metrics))]
        for name in results["variants"]:
            cells = []
            for lvl in levels:
                a = agg.get(name, {}).get(lvl)
                cells += [_fmt(a[m]) if a else "-" for m in metrics]
            rows.append(f"| {_name(name)} | " + " | ".join(cells) + " |")
        rows.append("")
    return rows


def report_markdown(results: dict, strip: bool, plot: bool, rounds: list[dict], failures: list | None = None) -> str:
    seen = results.get("seen_objects")
    mark = " — SEEN OBJECTS" if seen else ""
    held = results.get("held_out") or {}
    lines = [f"# Grasp evaluation{mark}", "",
             f"Object set `{results['object_set']}`, clutter levels {results['object_counts']} objects; "
             f"single grasp: {results['scenes_per_level']} scene(s) per level, clutter removal: "
             f"{results['rounds_per_level']} round(s) per level (protocols: {', '.join(results['protocols'])}); "
             f"{results['camera']['frames']} depth views per attempt "
             f"({results['camera']['width']}x{results['camera']['height']}), volume "
             f"{'x'.join(map(str, results['volume']['shape']))} at {results['volume']['voxel_size_m'] * 1000:g} mm, "
             f"config `{results['config_hash']}`.", "",
             f"CPN checkpoint: `{results['checkpoint']}`" if results["checkpoint"] else
             "CPN checkpoint: none (see notes).", "",
             f"Objects against the training objects of every checkpoint used (content hash): "
             f"**{held.get('status', 'unknown')}**"
             + (f" ({len(held.get('seen', []))} seen: " + ", ".join(s["id"] for s in held.get("seen", [])[:8]) + ")"
                if seen else "")
             + (" (" + "; ".join(f"{m}: {b['status']}, {b['training_objects']} training objects"
                                 for m, b in held["by_method"].items()) + ")" if held.get("by_method") else "")
             + ".", ""]
    if results.get("preset") == "light":
        lines += ["> **Smoke test (eval=light):** a few scenes per level; the intervals are too wide to rank "
                  "methods. Use the default eval or eval=paper for figures.", ""]
    for n in results["notes"]:
        lines += [f"> **Note:** {n}", ""]
    lines += ["Methods: " + "; ".join(f"`{m}`: {lab}" for m, lab in results.get("method_labels", {}).items())
              + ". `-single`: all views first, then one detection; otherwise the closed loop (re-detection "
              "at every view).", "",
              "AS: antipodal score of the executed grasp on the true meshes (mean, %, with a normal-approximation "
              "95 % interval); CFR: chosen pose collision-free against the true scene; GSR: the targeted object "
              "lifted and held / grasps executed; GCR: targeted objects removed by grasps / objects. Rates in % "
              "as value (count, 95 % Wilson interval). 'wrong object': grasps that lifted another object "
              "but not the target (not successes).", ""]
    lines += table_lines(results)
    lines += target_lines(results.get("targets") or {})
    single = results.get("single_grasp") or {}
    if single:
        lines += [f"## Single grasp (Table 1){mark}", "",
                  "| method | objects | scenes | no grasp | AS | CFR | GSR | GSR over scenes | wrong object |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for name in results["variants"]:
            for lvl, a in single.get(name, {}).items():
                iv = a["intervals"]
                lines.append(f"| {_name(name)} | {lvl} | {a['scenes']} | {a['no_grasp']} | {_cell(iv['AS'])} | "
                             f"{_cell(iv['CFR'])} | {_cell(iv['GSR'])} | {_cell(iv['GSR_scenes'])} | "
                             f"{_cell(iv['wrong_object'])} |")
        lines.append("")
    agg = results.get("aggregates") or {}
    if agg:
        lines += [f"## Clutter removal (Table 2){mark}", "",
                  "| method | objects | rounds | GSR | GCR | wrong object | round endings |", "|---|---|---|---|---|---|---|"]
        for name in results["variants"]:
            for lvl, a in agg.get(name, {}).items():
                iv = a["intervals"]
                ends = ", ".join(f"{k} x{c}" for k, c in sorted(a.get("ends", {}).items()))
                lines.append(f"| {_name(name)} | {lvl} | {a['rounds']} | {_cell(iv['GSR'])} | {_cell(iv['GCR'])} | "
                             f"{_cell(iv['wrong_object'])} | {ends} |")
        lines += ["", "GCR pools the objects of a level's rounds; its interval treats them as independent."
                  " Attempts are pooled the same way for GSR.", ""]
    ng = results.get("no_grasp") or {}
    if ng:
        lines += ["## No grasp with objects left", "",
                  "Detections that returned no grasp while objects were in the tray, by the first detector "
                  "stage that kept no candidate (`above_min_score`: every pair scored below the method's "
                  "threshold; `feasible_pairs`/`feasible_points`: every approach blocked), and what blocked the "
                  "rejected candidates' approaches (summed over those detections).", "",
                  "| method | detections | died at | blocked approaches | clutter removal: objects left (wider than "
                  "the opening) |", "|---|---|---|---|---|"]
        for name in [v for v in results["variants"] if v in ng] + [v for v in ng if v not in results["variants"]]:
            d = ng[name]
            died = ", ".join(f"{k} x{c}" for k, c in sorted(d["died_at"].items(), key=lambda kv: -kv[1]))
            blocked = ", ".join(f"{k} {c}" for k, c in sorted(d["blocked"].items(), key=lambda kv: -kv[1]) if c)
            left = (f"{d['objects_left']} ({d.get('left_wider_than_opening', 0)})" if "objects_left" in d else "-")
            lines.append(f"| {_name(name)} | {d['detections']} | {died} | {blocked or '-'} | {left} |")
        lines.append("")
    if plot:
        lines += ["![success against clutter level](success_vs_clutter.png)", ""]
    if strip:
        lines += ["One clutter-removal round (overview at the start, after each grasp closes and after each lift):",
                  "", "![one round](strip.png)", ""]
    if failures:
        lines += ["Failed attempts (after closing | after lifting), top to bottom:", ""]
        lines += [f"{i + 1}. `{c['round']}` {_name(c['variant'])}, {c['protocol']} attempt {c['attempt']}, target "
                  f"`{c['target_id']}`" + (" (another object came up)" if c.get("wrong_object") else "")
                  for i, c in enumerate(failures)]
        lines += ["", "![failed attempts](failures.png)", ""]
    return "\n".join(lines)


def plot_success(path: Path, agg: dict, single: dict, names: list[str], seen: bool = False) -> None:
    """Success against clutter with 95 % Wilson interval bars: single-grasp CFR and GSR,
    clutter-removal GSR and GCR."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [("single grasp: CFR", single, "CFR"), ("single grasp: GSR", single, "GSR"),
              ("clutter removal: GSR", agg, "GSR"), ("clutter removal: GCR", agg, "GCR")]
    panels = [p for p in panels if p[1]]
    fig, axes = plt.subplots(1, len(panels), figsize=(3.6 * len(panels), 3.4), squeeze=False)
    levels = sorted({int(k) for src in (agg, single) for v in src.values() for k in v})
    for ax, (title, src, m) in zip(axes[0], panels):
        for j, name in enumerate(names):
            if name not in src:
                continue
            lv = sorted(src[name], key=int)
            iv = [src[name][k]["intervals"][m] for k in lv]
            y = np.array([100 * v["rate"] if v["n"] else np.nan for v in iv])
            lo = np.array([100 * v["ci95"][0] if v["n"] else np.nan for v in iv])
            hi = np.array([100 * v["ci95"][1] if v["n"] else np.nan for v in iv])
            x = np.array([int(k) for k in lv]) + 0.25 * (j - len(names) / 2)       # dodge the bars
            ax.errorbar(x, y, yerr=[np.clip(y - lo, 0, None), np.clip(hi - y, 0, None)], marker="o", capsize=3,
                        linestyle="--" if name.endswith("-single") else "-", label=_name(name))
        ax.set_xticks(levels)
        ax.set_title(title + (" (seen objects)" if seen else ""), fontsize=9)
        ax.set_xlabel("objects in the tray")
        ax.set_ylim(-5, 105)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("% (95 % Wilson interval)")
    axes[0][-1].legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
