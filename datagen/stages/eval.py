"""stage=eval: closed-loop clutter removal with the grasp detector, and the paper's metrics.

One work unit = one round: ``eval.object_counts`` x ``eval.rounds`` units. A round drops N
objects of the set (with replacement when N exceeds the set) into the tray, then every method
(``eval.methods``; with ``eval.single_shot`` also each method's single-shot variant) clears the
same settled scene with the same random streams (:mod:`training.evaluate`). The unit writes
``rounds/<id>.json`` (deterministic: same seed, same bytes), ``rounds/<id>.timings.json``
(wall-clock seconds) and, for the first round, ``rounds/<id>.strip.png``.

After the units: ``results.json`` (every attempt and the aggregates per method and clutter
level), ``report.md`` (the paper's table: methods x clutter levels with AS / CFR / GSR / GCR),
``success_vs_clutter.png`` and ``strip.png`` (one round, an overview image per grasp).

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

from datagen.paths import meshes_dir, stage_dir
from datagen.units import SkipUnit, Summary, Unit, atomic_output, run_stage, write_json_atomic

METRICS = ("AS", "CFR", "GSR", "GCR")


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
    from training.detector import default_checkpoint

    methods = list(dict.fromkeys(cfg.eval.methods))
    notes = []
    ckpt = None
    if "cpn" in methods:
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
            i = methods.index("cpn")
            methods = [m for m in methods if m != "cpn"]
            if "antipodal" not in methods:
                methods.insert(i, "antipodal")
    return methods, ckpt, notes


# --------------------------------------------------------------------------- one round
def _torch_threads(cfg) -> None:
    import torch

    workers = cfg.executor.workers or os.cpu_count() or 1
    if cfg.executor.name != "serial":
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // max(1, workers)))


def process(unit: Unit, cfg, rng: np.random.Generator) -> dict:
    """One round: drop the objects, run every method variant on the same scene."""
    from meshes.catalog import load_catalog
    from training.detector import make_detector
    from training.evaluate import ClutterWorld, Evaluator
    from datagen.scene import drop_objects

    _torch_threads(cfg)
    p = unit.payload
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
    detectors = {m: make_detector(m, cfg, p.get("checkpoint"), device) for m in p["methods"]}
    world = ClutterWorld(chosen, drop.T_world_object, drop.kept, cfg)
    max_attempts = cfg.eval.max_attempts or 2 * n + 2
    results, timings, strip = {}, {}, None
    try:
        for name, method, variant in variant_names(p["methods"], cfg.eval.single_shot):
            t0 = time.perf_counter()
            frames = [] if (p.get("strip") and strip is None) else None
            ev = Evaluator(world, detectors[method], variant, cfg)
            res = ev.run(np.random.default_rng(variant_seed), max_attempts, cfg.eval.max_failures, frames)
            timings[name] = {"seconds": round(time.perf_counter() - t0, 3),
                             "detect_s": [a.pop("detect_s") for a in res["attempts"]],
                             "attempt_s": [a.pop("seconds") for a in res["attempts"]]}
            results[name] = {"method": method, "variant": variant, **res}
            if frames:
                strip = (name, frames)
    finally:
        world.close()
    out = {"round": unit.id, "objects_dropped": n, "level_round": int(p["round"]),
           "seed": int(p["seed"]), "variant_seed": variant_seed,
           "objects": [r.id for r in chosen], "kept": drop.kept.tolist(),
           "T_world_object": np.round(drop.T_world_object, 6).tolist(), "variants": results}
    out_path = Path(unit.output)
    write_json_atomic(out_path.with_name(f"{unit.id}.timings.json"), timings)
    if strip is not None:
        _write_strip(out_path.with_name(f"{unit.id}.strip.png"), strip[1])
        out["strip_variant"] = strip[0]
    write_json_atomic(out_path, out)
    attempts = sum(len(r["attempts"]) for r in results.values())
    return {"rounds": 1, "attempts": attempts, "successes": sum(a["success"] for r in results.values()
                                                               for a in r["attempts"])}


def _write_strip(path: Path, frames: list) -> None:
    import imageio.v3 as iio

    with atomic_output(path) as tmp:
        iio.imwrite(tmp, np.concatenate(frames, axis=1), extension=".png")


# --------------------------------------------------------------------------- the stage
def run(cfg) -> Summary:
    from datagen.units import unit_seed
    from meshes.catalog import load_catalog

    mdir = meshes_dir(cfg)
    if not (mdir / "catalog.json").is_file():
        if cfg.objects.kind == "folder":
            raise FileNotFoundError(f"no object set at {mdir}: run stage=meshes objects={cfg.objects.name} first")
        # A generated set costs seconds: build it rather than send the user away.
        import copy

        from datagen.stages import meshes as meshes_stage

        print(f"[eval] building the object set {cfg.objects.name!r} first (stage=meshes)")
        mcfg = copy.deepcopy(cfg)
        mcfg.stage.name = "meshes"
        built = meshes_stage.run(mcfg)
        if not built.success:
            raise ValueError(f"could not build the object set {cfg.objects.name!r}: {built.failures[:3]}")
    records = load_catalog(mdir)
    if not records:
        raise ValueError(f"object set {mdir} is empty")
    # the object folders must be those stage=meshes wrote (checksums in its manifest)
    from datagen.units import check_against_manifest

    check_against_manifest([Path(r.dir) for r in records], mdir, cfg.data_mismatch)
    methods, ckpt, notes = resolve_methods(cfg)
    for n in notes:
        print(f"[eval] {n}")
    device = "cpu"
    if "cpn" in methods:
        from datagen.tsdf import resolve_device

        device = resolve_device(cfg.eval.device)
    out = eval_dir(cfg)
    units = []
    first = True
    for level in cfg.eval.object_counts:
        for r in range(cfg.eval.rounds):
            uid = f"n{int(level):02d}-r{r:03d}"
            units.append(Unit(uid, str(out / "rounds" / f"{uid}.json"),
                              {"objects": int(level), "round": r, "methods": methods, "checkpoint": ckpt,
                               "device": device, "seed": unit_seed(cfg.seed, "eval", uid),
                               "strip": bool(cfg.eval.strip and first)}))
            first = False
    summary = run_stage("eval", cfg, units, process, out, desc="eval rounds")
    rounds = [json.loads(Path(u.output).read_text()) for u in units if Path(u.output).is_file()]
    results = write_results(cfg, out, rounds, methods, ckpt, notes)
    summary.extra["results"] = str(out / "results.json")
    summary.extra["report"] = str(out / "report.md")
    for line in table_lines(results):
        print(line)
    return summary


def write_results(cfg, out: Path, rounds: list[dict], methods, ckpt, notes) -> dict:
    """results.json, report.md, the plot and the strip from the finished rounds."""
    from training.evaluate import aggregate

    names = [n for n, _, _ in variant_names(methods, cfg.eval.single_shot)]
    agg = aggregate(rounds)
    results = {"kind": "eval-results", "version": 1, "config_hash": cfg.hash(), "object_set": cfg.objects.name,
               "methods": methods, "variants": names, "checkpoint": ckpt, "notes": notes,
               "object_counts": list(cfg.eval.object_counts), "rounds_per_level": cfg.eval.rounds,
               "volume": {"shape": list(cfg.volume.shape), "voxel_size_m": cfg.volume.voxel_size_m},
               "camera": {"width": cfg.camera.width, "height": cfg.camera.height, "frames": cfg.eval.frames},
               "aggregates": agg, "rounds": rounds}
    write_json_atomic(out / "results.json", _finite(results))
    strip_src = next((out / "rounds" / f"{r['round']}.strip.png" for r in rounds
                      if (out / "rounds" / f"{r['round']}.strip.png").is_file()), None)
    if strip_src is not None:
        with atomic_output(out / "strip.png") as tmp:
            shutil.copyfile(strip_src, tmp)
    if agg:
        plot_success(out / "success_vs_clutter.png", agg, names)
    with atomic_output(out / "report.md") as tmp:
        Path(tmp).write_text(report_markdown(results, strip_src is not None, bool(agg), rounds))
    return results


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


def table_lines(results: dict) -> list[str]:
    """The paper's table: one row per method variant, AS / CFR / GSR / GCR per clutter level."""
    agg = results["aggregates"]
    levels = [str(c) for c in results["object_counts"]]
    head = "| method | " + " | ".join(f"{lvl} obj: {m}" for lvl in levels for m in METRICS) + " |"
    sep = "|" + "---|" * (1 + len(levels) * len(METRICS))
    rows = [head, sep]
    for name in results["variants"]:
        cells = []
        for lvl in levels:
            a = agg.get(name, {}).get(lvl)
            cells += [_fmt(a[m]) if a else "-" for m in METRICS]
        rows.append(f"| {name} | " + " | ".join(cells) + " |")
    return rows


def report_markdown(results: dict, strip: bool, plot: bool, rounds: list[dict]) -> str:
    agg = results["aggregates"]
    lines = ["# Clutter removal evaluation", "",
             f"Object set `{results['object_set']}`, clutter levels {results['object_counts']} objects, "
             f"{results['rounds_per_level']} round(s) per level, {results['camera']['frames']} depth views per "
             f"attempt ({results['camera']['width']}x{results['camera']['height']}), volume "
             f"{'x'.join(map(str, results['volume']['shape']))} at {results['volume']['voxel_size_m'] * 1000:g} mm, "
             f"config `{results['config_hash']}`.", "",
             f"CPN checkpoint: `{results['checkpoint']}`" if results["checkpoint"] else
             "CPN checkpoint: none (see notes).", ""]
    for n in results["notes"]:
        lines += [f"> **Note:** {n}", ""]
    lines += ["AS: antipodal score of the executed grasp on the true meshes (%); CFR: chosen pose "
              "collision-free against the true scene (%); GSR: grasp success rate (%); GCR: grasp "
              "completion rate, objects removed by grasps / objects (%). `-single`: all views first, "
              "then one detection; otherwise the closed loop (re-detection at every view).", ""]
    lines += table_lines(results) + [""]
    lines += ["| method | objects | attempts | successes | cleared | rounds |", "|---|---|---|---|---|---|"]
    for name in results["variants"]:
        for lvl, a in agg.get(name, {}).items():
            lines.append(f"| {name} | {lvl} | {a['attempts']} | {a['successes']} | {a['cleared']} / "
                         f"{a['objects']} | {a['rounds']} |")
    lines.append("")
    ends = {}
    for r in rounds:
        for name, v in r["variants"].items():
            ends.setdefault(name, {}).setdefault(v["end"], 0)
            ends[name][v["end"]] += 1
    if ends:
        lines += ["Round endings: " + "; ".join(f"{n}: " + ", ".join(f"{k} x{c}" for k, c in e.items())
                                              for n, e in ends.items()), ""]
    if plot:
        lines += ["![success against clutter level](success_vs_clutter.png)", ""]
    if strip:
        lines += ["One round (overview at the start, after each grasp closes and after each lift):", "", "![one round](strip.png)", ""]
    return "\n".join(lines)


def plot_success(path: Path, agg: dict, names: list[str]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(14, 3.4))
    for ax, m in zip(axes, METRICS):
        for name in names:
            if name not in agg:
                continue
            lv = sorted(agg[name], key=int)
            y = [agg[name][k][m] for k in lv]
            ax.plot([int(k) for k in lv], [100 * v if v is not None else np.nan for v in y], marker="o",
                    linestyle="--" if name.endswith("-single") else "-", label=name)
        ax.set_xticks(sorted({int(k) for v in agg.values() for k in v}))
        ax.set_title(m)
        ax.set_xlabel("objects in the tray")
        ax.set_ylim(-5, 105)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("%")
    axes[-1].legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    with atomic_output(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
