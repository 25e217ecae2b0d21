"""stage=pipeline: the data stages end to end on one object set, then one summary."""
from __future__ import annotations

import copy
import time

from datagen.stages import StageUnavailable, get_stage
from datagen.units import Summary


def run(cfg) -> Summary:
    t0 = time.perf_counter()
    summaries = []
    for step in cfg.stage.steps:
        try:
            module = get_stage(step)
        except StageUnavailable as e:
            print(f"[pipeline] skipping {step}: {e}")
            continue
        step_cfg = copy.deepcopy(cfg)
        step_cfg.stage.name = step
        s = module.run(step_cfg)
        summaries.append(s)
        for line in s.lines():
            print(line)
        if not s.success:
            print(f"[pipeline] {step} had failures; later steps run on what succeeded")
    total = Summary(stage="pipeline", out_dir=cfg.out)
    for s in summaries:
        total.total += s.total
        total.ok += s.ok
        total.failed += s.failed
        total.skipped += s.skipped
        total.done_before += s.done_before
        total.failures += [(f"{s.stage}/{u}", e) for u, e in s.failures]
        total.extra.setdefault("stages", {})[s.stage] = s.to_dict()
    total.seconds = time.perf_counter() - t0
    return total
