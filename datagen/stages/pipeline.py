"""stage=pipeline: the data stages end to end on one object set, then one summary."""

from __future__ import annotations

import copy
import time

from datagen import logs
from datagen.runner import Summary
from datagen.stages import StageUnavailable, get_stage, run_stage_module

log = logs.get(__name__)


def run(cfg) -> Summary:
    t0 = time.perf_counter()
    summaries = {}
    for step in cfg.stage.steps:
        try:
            module = get_stage(step)
        except StageUnavailable as e:
            log.info(f"[pipeline] skipping {step}: {e}")
            continue
        step_cfg = copy.deepcopy(cfg)
        step_cfg.stage.name = step
        s = run_stage_module(module, step_cfg)
        summaries[step] = s
        for line in s.lines():
            log.info(line)
        if not s.success:
            log.info(f"[pipeline] {step} had failures; later steps run on what succeeded")
    total = Summary(stage="pipeline", out_dir=cfg.out)
    for s in summaries.values():
        total.total += s.total
        total.ok += s.ok
        total.failed += s.failed
        total.skipped += s.skipped
        total.done_before += s.done_before
        total.failures += [(f"{s.stage}/{u}", e) for u, e in s.failures]
        total.extra.setdefault("stages", {})[s.stage] = s.to_dict()
    total.seconds = time.perf_counter() - t0
    for line in report(cfg, summaries, total.seconds):
        log.info(line)
    return total


def report(cfg, summaries: dict, seconds: float) -> list[str]:
    """The closing summary a person reads: what the dataset holds, where, and how fast."""

    def c(stage, key, default=0):
        s = summaries.get(stage)
        return s.counts.get(key, default) if s else default

    def rate(stage, n, what=""):
        # Per core: completed units' own time, so a resumed run reports the real throughput.
        s = summaries.get(stage)
        return f"{n / s.unit_seconds:.1f}{what}/s per core" if s and s.unit_seconds > 0 and n else "-"

    rows = []
    if "meshes" in summaries:
        n = c("meshes", "objects")
        rows.append(
            ("objects", f"{n} ({c('meshes', 'hulls')} convex hulls)", rate("meshes", n, " objects"), summaries["meshes"].out_dir)
        )
    if "analyze" in summaries:
        n = c("analyze", "pairs")
        rows.append(
            (
                "candidate pairs",
                f"{n} ({c('analyze', 'analytic_ok')} antipodal, {c('analyze', 'analytic_ok_free')} with a free approach)",
                rate("analyze", c("analyze", "poses"), " poses"),
                summaries["analyze"].out_dir,
            )
        )
    if "label" in summaries:
        n = c("label", "trials_run")
        ok = c("label", "trials_success")
        rows.append(
            (
                "physical trials",
                f"{n} ({100.0 * ok / max(n, 1):.1f}% held), {c('label', 'pairs_tried')} pairs "
                f"labelled, {c('label', 'positives')} positive",
                rate("label", n, " trials"),
                summaries["label"].out_dir,
            )
        )
    if "scenes" in summaries:
        n = c("scenes", "scenes")
        shards = summaries["scenes"].ok + summaries["scenes"].done_before
        rows.append(
            (
                "scenes",
                f"{n} in {shards} shard(s), {c('scenes', 'volumes')} volumes, {c('scenes', 'pairs')} pairs "
                f"({c('scenes', 'pairs_positive')} positive)",
                rate("scenes", n, " scenes"),
                summaries["scenes"].out_dir,
            )
        )
    width = max((len(r[0]) for r in rows), default=10)
    lines = ["", f"== dataset {cfg.objects.name!r}: {len(summaries)} stage(s) in {seconds:.1f} s =="]
    for name, what, speed, where in rows:
        lines.append(f"  {name:<{width}}  {what}   [{speed}]")
        lines.append(f"  {'':<{width}}  -> {where}")
    if "scenes" in summaries:
        scenes = summaries["scenes"].out_dir
        lines.append(
            f"  next: python -m datagen stage=preview objects={cfg.objects.name} out={cfg.out}   |   "
            f"python -m datagen stage=train data={scenes} out={cfg.out}"
        )
    return lines
