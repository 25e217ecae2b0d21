"""stage=scenes: clutter scenes, multi-view TSDF volumes and labelled contact pairs in shards.

One work unit = one shard of ``scenes.scenes_per_shard`` scenes (the last may hold fewer).
Per scene, from a seed drawn from the unit's rng (stored in the scene's attrs):

1. draw the object count from ``scenes.object_counts`` and the objects (with replacement)
   from the labelled objects of the set; drop and settle them in the tray (MuJoCo); objects
   that left the tray are removed (:mod:`datagen.scene`);
2. render ``camera.frames`` depth images (first straight down, the rest on a sphere shell around
   the tray centre) with the sensor noise model (:mod:`datagen.render`);
3. fuse them into the workspace volume, keeping it after each count in ``volume.keep_after``
   (:mod:`datagen.tsdf`);
4. carry every object's tried pairs into the world by its pose, add re-paired negatives,
   check every pair's approach angles for hand collisions with the whole scene (tray and all
   objects, :class:`datagen.collision.HandCollisionChecker`), assign kinds (:mod:`datagen.pairs`),
   and mark per volume which pairs are observed (:meth:`datagen.tsdf.TSDFVolume.pairs_observed`).

One scene is :func:`datagen.scene.build_scene`; this module lists the shards, runs their scenes
and writes them.

A scene whose objects all left the tray (or whose simulation raised MuJoCo warnings) is not
written: it is counted in the shard's ``skipped_scenes`` attribute and the manifest counts. A
shard without any scene raises :class:`SkipUnit`. After the units, ``index.json`` lists the
shards with their checksums.
"""

from __future__ import annotations

import json
import math
import time
from collections import OrderedDict
from pathlib import Path

import numpy as np

from datagen import cards
from datagen.catalog import load_catalog
from datagen.formats import DatasetError, labels
from datagen.gripper import refuse_other_gripper, shard_attrs
from datagen.pairs import KIND_NAMES
from datagen.paths import labels_dir, meshes_dir, scenes_dir
from datagen.runtime import resolve_device
from datagen.scene import build_scene
from datagen.shards import INDEX_NAME, count_disagreements, scene_counts, shard_name, write_index, write_shard
from datagen.tsdf import TSDFVolume
from datagen.units import OutputLock, SkipUnit, Summary, Unit, run_stage

PRODUCER_STAGE = "scenes"
TIMERS = ("drop_s", "render_s", "fuse_s", "pairs_s", "write_s")


# --------------------------------------------------------------------------- inputs
def labelled_objects(cfg) -> tuple[list, list]:
    """(records with a label file, ids of records without one), in catalog order."""

    records = load_catalog(meshes_dir(cfg))
    ldir = labels_dir(cfg)
    have = [r for r in records if (ldir / f"{r.id}.h5").is_file()]
    missing = [r.id for r in records if not (ldir / f"{r.id}.h5").is_file()]
    return have, missing


def load_labels(path: Path, gripper=None, label_hash: str | None = None) -> dict:
    """The datasets of a label file this stage uses, checked against the schema
    (:mod:`datagen.formats.labels`); with ``gripper``, a file made with another gripper is
    refused. With ``label_hash`` (this run's label stage hash) and a file made under it, also
    its analysis' ``collision_free``: the hand against the object itself at every approach of
    every pair, the answer the scene's own-object check would give, so that check is skipped
    (:func:`datagen.pairs.scene_pairs`); a file made under other settings carries none."""

    keys = (
        "p1",
        "p2",
        "n1",
        "n2",
        "width_m",
        "approach_angles",
        "quality",
        "label",
        "tried",
        "physics/trials",
        "physics/success",
    )
    try:
        rec = labels.read(path, keys + ("collision_free",), required=keys)
        out = dict(rec.arrays)
    except DatasetError as e:  # shapes, dtypes, a dataset missing: this object is skipped
        raise SkipUnit(str(e)) from None
    except OSError as e:
        raise OSError(f"{e}; re-run stage=label for it") from None
    if gripper is not None:
        refuse_other_gripper(path, rec.attrs, gripper)
    own = out.pop("collision_free", None)
    if label_hash is not None and own is not None and str(rec.attrs.get("config_hash", "")) == label_hash:
        out["collision_free"] = np.asarray(own, dtype=bool)
    out["label"] = out["label"].astype(bool) & out["tried"].astype(bool)
    out["tried"] = out["tried"].astype(bool)
    return out


_LABELS: OrderedDict = OrderedDict()  # (file, its size and mtime, gripper, label hash) -> load_labels' dict
LABELS_MAX = 512  # label files kept per process (one per object: a set's every object)


def cached_labels(path: Path, gripper=None, label_hash: str | None = None) -> dict:
    """:func:`load_labels`, kept per process: every shard of a run reads the label files of the
    whole object set (about 9 ms each), which do not change while it runs. A file rewritten
    (another size or modification time) is read again. The arrays are read-only."""
    st = Path(path).stat()
    key = (str(Path(path).resolve()), st.st_size, st.st_mtime_ns, gripper, label_hash)
    out = _LABELS.get(key)
    if out is None:
        out = load_labels(path, gripper, label_hash)
        for v in out.values():
            v.flags.writeable = False
        if len(_LABELS) >= LABELS_MAX:
            _LABELS.popitem(last=False)
        _LABELS[key] = out
    else:
        _LABELS.move_to_end(key)
    return out


# --------------------------------------------------------------------------- the unit
def process(unit: Unit, cfg, rng: np.random.Generator) -> dict:
    """One shard: ``payload`` has first_scene, count, objects (ids with label files)."""
    import torch

    threads_before = torch.get_num_threads()
    torch.set_num_threads(max(1, int(cfg.executor.num_cpus_per_unit)))
    try:
        by_id = {r.id: r for r in load_catalog(meshes_dir(cfg))}
        ids = unit.payload["objects"]
        missing = [i for i in ids if i not in by_id]
        if missing:
            raise SkipUnit(f"objects {missing} are not in the catalog of {meshes_dir(cfg)}")
        pool = [by_id[i] for i in ids]
        gripper = cfg.gripper.model()
        label_hash = cfg.hash("label")
        labels = {i: cached_labels(labels_dir(cfg) / f"{i}.h5", gripper, label_hash) for i in ids}
        volume = TSDFVolume.from_config(cfg.volume, resolve_device(cfg.volume.device, "volume.device"))
        timers = {k: 0.0 for k in TIMERS}
        scenes, skipped = [], []
        for s in range(int(unit.payload["count"])):
            scene_id = f"scene-{int(unit.payload['first_scene']) + s:06d}"
            seed = int(rng.integers(0, 2**63 - 1))
            scene, why = build_scene(scene_id, seed, pool, labels, cfg, volume, gripper, timers)
            if scene is None:
                skipped.append({"scene": scene_id, "seed": seed, "reason": why})
            else:
                scenes.append(scene)
        if not scenes:
            raise SkipUnit(f"no scene kept in {unit.id}: " + "; ".join(f"{s['scene']}: {s['reason']}" for s in skipped))
        by_kind = {name: 0 for name in KIND_NAMES.values()}
        observed = 0
        for sc in scenes:
            kinds = sc["arrays"]["pairs/kind"]
            for k, name in KIND_NAMES.items():
                by_kind[name] += int((kinds == k).sum())
            observed += int(sc["arrays"]["pairs/observed"][-1].sum()) if kinds.size else 0
        volumes = sum(len(sc["arrays"]["volume/frames"]) for sc in scenes)
        t = time.perf_counter()
        write_shard(
            unit.output,
            scenes,
            cfg.hash(PRODUCER_STAGE),
            attrs={
                "object_set": cfg.objects.name,
                "num_scenes": len(scenes),
                "num_volumes": volumes,
                "pairs_by_kind": by_kind,
                "skipped_scenes": json.dumps(skipped),
                "num_skipped_scenes": len(skipped),
                "unit": unit.id,
                **shard_attrs(gripper),
            },
            compression=cfg.scenes.compression,
            level=cfg.scenes.compression_level,
        )
        timers["write_s"] += time.perf_counter() - t
        counts = {
            "scenes": len(scenes),
            "scenes_skipped": len(skipped),
            "volumes": volumes,
            "objects": sum(sc["attrs"]["num_objects"] for sc in scenes),
            "objects_removed": sum(sc["attrs"]["removed"] for sc in scenes),
            "pairs": sum(by_kind.values()),
            "pairs_observed_last_volume": observed,
            **{f"pairs_{k}": v for k, v in by_kind.items()},
            **{k: round(v, 4) for k, v in timers.items()},
        }
        for sk in skipped:
            key = "skipped_fell_out" if "left the scene" in sk["reason"] else "skipped_other"
            counts[key] = counts.get(key, 0) + 1
        return counts
    finally:
        torch.set_num_threads(threads_before)


# --------------------------------------------------------------------------- the stage
def list_units(cfg, object_ids: list) -> list[Unit]:

    out = scenes_dir(cfg)
    per = cfg.scenes.scenes_per_shard
    n = math.ceil(cfg.scenes.num_scenes / per)
    return [
        Unit(
            id=f"shard-{i:05d}",
            output=str(out / shard_name(i)),
            payload={"first_scene": i * per, "count": min(per, cfg.scenes.num_scenes - i * per), "objects": list(object_ids)},
        )
        for i in range(n)
    ]


def check_shard(unit: Unit, path: Path) -> str | None:
    """The resume check of an existing shard beyond its schema and checksum: it is this unit's
    (``unit`` attribute), holds its scenes (kept + skipped = the unit's count) and its own
    count attributes agree with its data."""
    import h5py

    with h5py.File(path, "r") as f:
        a = f.attrs
        if str(a.get("unit", unit.id)) != unit.id:
            return f"written by unit {a.get('unit')!r}, not {unit.id}"
        made = int(a.get("num_scenes", 0)) + int(a.get("num_skipped_scenes", 0))
        if made != int(unit.payload["count"]):
            return f"holds {made} scenes (kept and skipped), this config's unit makes {unit.payload['count']}"
        claimed = {"scenes": a.get("num_scenes"), "volumes": a.get("num_volumes"), "pairs_by_kind": a.get("pairs_by_kind")}
        problems = count_disagreements(claimed, scene_counts(f), "its attributes")
    return "; ".join(problems) or None


def run(cfg) -> Summary:

    if cfg.volume.device == "cuda" and cfg.executor.name != "ray":
        # Local workers see this machine's devices: say it once, not once per shard. (On Ray the
        # driver may have no GPU while the units' nodes do.)

        resolve_device("cuda", "volume.device")
    pool, missing = labelled_objects(cfg)
    if not pool:
        raise FileNotFoundError(
            f"no label files for the objects of {meshes_dir(cfg)} in {labels_dir(cfg)}: "
            f"run `python -m datagen stage=label objects={cfg.objects.name}` first"
        )
    out = scenes_dir(cfg)
    units = list_units(cfg, [r.id for r in pool])
    with OutputLock(out, PRODUCER_STAGE, cfg.executor.lock_wait_s):
        summary = run_stage(PRODUCER_STAGE, cfg, units, process, out, desc=f"scenes {cfg.objects.name}", check=check_shard)
        # exactly this config's shards: no stray copies, none of a larger earlier run
        index = write_index(out, cfg.objects.name, cfg.hash(PRODUCER_STAGE), [Path(u.output).name for u in units])
        cards.write_scene_card(cfg, out, index)  # README.md: the dataset card
    summary.extra["index"] = str(out / INDEX_NAME)
    summary.extra["totals"] = index["totals"]
    if missing:
        summary.extra["objects_without_labels"] = missing
    return summary
