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
   objects, :class:`datagen.collision.HandCollisionChecker`), assign kinds, and mark per volume
   which pairs are observed.

A scene whose objects all left the tray (or whose simulation raised MuJoCo warnings) is not
written: it is counted in the shard's ``skipped_scenes`` attribute and the manifest counts. A
shard without any scene raises :class:`SkipUnit`. After the units, ``index.json`` lists the
shards with their checksums.
"""
from __future__ import annotations

import json
import math
import time
from functools import lru_cache
from pathlib import Path

import numpy as np

from datagen import geometry as geo
from datagen.paths import labels_dir, meshes_dir, scenes_dir
from datagen.units import OutputLock, SkipUnit, Summary, Unit, run_stage

PRODUCER_STAGE = "scenes"
TIMERS = ("drop_s", "render_s", "fuse_s", "pairs_s", "write_s")


# --------------------------------------------------------------------------- inputs
def labelled_objects(cfg) -> tuple[list, list]:
    """(records with a label file, ids of records without one), in catalog order."""
    from meshes.catalog import load_catalog

    records = load_catalog(meshes_dir(cfg))
    ldir = labels_dir(cfg)
    have = [r for r in records if (ldir / f"{r.id}.h5").is_file()]
    missing = [r.id for r in records if not (ldir / f"{r.id}.h5").is_file()]
    return have, missing


def load_labels(path: Path) -> dict:
    """The datasets of a label file this stage uses (schema checked)."""
    from datagen.schema import open_checked

    keys = ("p1", "p2", "n1", "n2", "width_m", "approach_angles", "quality", "label", "tried",
            "physics/trials", "physics/success")
    try:
        with open_checked(path, "labels") as f:
            missing = [k for k in keys if k not in f]
            if missing:
                raise SkipUnit(f"{path}: label file lacks {missing}")
            out = {k: f[k][()] for k in keys}
    except OSError as e:   # h5py's messages (a flipped byte: "inflate() failed") name no file
        raise OSError(f"{path}: unreadable label file ({str(e).splitlines()[0]}); re-run stage=label for it") from None
    n = len(out["p1"])
    for k in ("p2", "n1", "n2", "width_m", "quality", "label", "tried"):
        if len(out[k]) != n:
            raise SkipUnit(f"{path}: {k} has {len(out[k])} rows, p1 has {n}")
    out["label"] = out["label"].astype(bool) & out["tried"].astype(bool)
    out["tried"] = out["tried"].astype(bool)
    if out["physics/trials"].shape != (n, len(out["approach_angles"])):
        raise SkipUnit(f"{path}: physics/trials has shape {out['physics/trials'].shape}, "
                       f"expected ({n}, {len(out['approach_angles'])})")
    return out


# --------------------------------------------------------------------------- one scene
def camera_poses(cfg, rng: np.random.Generator) -> np.ndarray:
    """(F,4,4) OpenCV T_world_camera looking at the tray centre (plus camera.target_z_m)."""
    c = cfg.camera
    return geo.sample_viewpoints(rng, c.frames, [0.0, 0.0, c.target_z_m], tuple(c.radius_m), tuple(c.polar_deg),
                                 c.first_height_m)


def render_frames(drop, cfg, T_world_camera, rng) -> tuple[np.ndarray, np.ndarray]:
    """Depth images (F,H,W) float32 metres (noisy when camera.noise) and K (3,3)."""
    from datagen.render import DepthCamera, add_depth_noise, check_intrinsics

    c = cfg.camera
    K = geo.intrinsics(c.width, c.height, c.fov_y_deg)
    depths = np.empty((len(T_world_camera), c.height, c.width), dtype=np.float32)
    with DepthCamera(drop.model, c.width, c.height, c.near_m, c.far_m) as cam:
        check_intrinsics(K, c.width, c.height, cam.fov_y_deg)
        for f, T in enumerate(T_world_camera):
            d = cam.render(drop.data, T)
            if c.noise:
                d = add_depth_noise(d, rng, c.noise_axial_m, c.noise_lateral_px, c.dropout)
            depths[f] = d
    return depths, K


def scene_pairs(cfg, records, labels, drop, rng, gripper) -> dict:
    """Labelled pairs of the kept objects in the world frame, with kinds and approach_free.

    Returns arrays p1, p2, n1, n2 (M,3) float64, object (M,) int (index among the kept
    objects), kind (M,) uint8, quality (M,) float32, approach_free (M,A) bool, angles (A,), and
    T0 (M,4,4) the world grasp frame at angle 0 (the object-frame reference of the label files,
    carried by the pose; approach angle a is T0 turned by angles[a] about its y axis)."""
    from datagen.scene import (KIND_REPAIRED, assign_kinds, below_floor, bounding_radius, hand_reach_m,
                               repair_contacts, transfer_pairs)

    kept = np.flatnonzero(drop.kept)
    angles = None
    parts = {k: [] for k in ("p1", "p2", "n1", "n2", "object", "label", "tried", "quality", "repaired",
                             "T0", "good")}
    threshold = cfg.label.quality_threshold
    for new_k, k in enumerate(kept):  # loop over objects; each object's pairs are vectorised
        rec = records[k]
        lab = labels[rec.id]
        a = np.asarray(lab["approach_angles"], dtype=np.float64)
        if angles is None:
            angles = a
        elif a.shape != angles.shape or not np.allclose(a, angles):
            raise SkipUnit(f"label files disagree on approach_angles ({rec.id}: {len(a)} angles, "
                           f"others: {len(angles)}); re-run stage=analyze with one setting")
        T = drop.T_world_object[k]
        rows = np.flatnonzero(lab["tried"])
        p1, p2, n1, n2 = transfer_pairs(T, lab["p1"][rows], lab["p2"][rows], lab["n1"][rows], lab["n2"][rows])
        # Grasp frames at angle 0 built in the object frame and carried by the pose, so angle
        # index a means the same hand pose here as in the label file's physics/* columns.
        parts["T0"].append(T @ geo.grasp_frames(lab["p1"][rows], lab["p2"][rows], np.zeros(1))[:, 0])
        trials, success = lab["physics/trials"][rows], lab["physics/success"][rows]
        parts["good"].append((trials > 0) & (success >= threshold * np.maximum(trials, 1)))
        parts["p1"].append(p1), parts["p2"].append(p2), parts["n1"].append(n1), parts["n2"].append(n2)
        parts["object"].append(np.full(len(rows), new_k))
        parts["label"].append(lab["label"][rows]), parts["tried"].append(np.ones(len(rows), bool))
        parts["quality"].append(lab["quality"][rows].astype(np.float32))
        parts["repaired"].append(np.zeros(len(rows), bool))
        # re-paired negatives: positive first contacts with another contact of this object
        pos = np.flatnonzero(lab["label"])
        R = min(cfg.scenes.repaired_per_object, len(pos))
        if R > 0:
            src = rng.choice(pos, size=R, replace=False)
            pool_p = np.concatenate([lab["p1"], lab["p2"]])
            pool_n = np.concatenate([lab["n1"], lab["n2"]])
            g = geo.normalize(lab["p2"][src].astype(np.float64) - lab["p1"][src])
            sel, q, nq = repair_contacts(lab["p1"][src], lab["n1"][src], g, pool_p, pool_n, rng,
                                         min_width_m=cfg.analyze.min_width_m, max_width_m=gripper.max_opening_m,
                                         antipodal_max=cfg.scenes.repaired_antipodal_max,
                                         min_angle_deg=cfg.scenes.repaired_min_angle_deg)
            rp1, rq, rn1, rnq = transfer_pairs(T, lab["p1"][src][sel], q, lab["n1"][src][sel], nq)
            parts["p1"].append(rp1), parts["p2"].append(rq), parts["n1"].append(rn1), parts["n2"].append(rnq)
            parts["object"].append(np.full(len(sel), new_k))
            parts["label"].append(np.zeros(len(sel), bool)), parts["tried"].append(np.zeros(len(sel), bool))
            parts["quality"].append(np.zeros(len(sel), np.float32))
            parts["repaired"].append(np.ones(len(sel), bool))
            parts["T0"].append(T @ geo.grasp_frames(lab["p1"][src][sel], q, np.zeros(1))[:, 0])
            parts["good"].append(np.zeros((len(sel), len(a)), bool))
    if angles is None:
        angles = np.zeros(0)
    empty = {"p1": (0, 3), "p2": (0, 3), "n1": (0, 3), "n2": (0, 3), "T0": (0, 4, 4), "good": (0, len(angles))}
    cat = {k: (np.concatenate(v) if v else np.zeros(empty.get(k, 0))) for k, v in parts.items()}
    M = len(cat["p1"])
    approach_free = np.zeros((M, len(angles)), dtype=bool)
    if M and len(angles):
        T0 = cat["T0"]
        # the hand approaches open by the clearance on each side, as in the per-object analysis
        width = np.minimum(np.linalg.norm(cat["p2"] - cat["p1"], axis=1) + 2 * cfg.gripper.clearance_m,
                           gripper.max_opening_m)
        approach_free = ~below_floor(gripper, T0, angles, width)
        # the scene check decides the kind of physically good pairs; the others are negatives
        # whatever it says, so they are checked only on request (else approach_free is False)
        checked = cat["label"] | bool(cfg.scenes.check_negatives)
        approach_free[~checked] = False
        todo = np.flatnonzero(approach_free.any(axis=1))
        if len(todo):
            approach_free[todo] &= ~wall_checker(gripper, tuple(cfg.scenes.tray_size_m)).grasp_collisions(
                T0[todo], angles, width[todo])
        # objects one by one, each in its own frame with a checker built once per process: the
        # result is the OR over environment items either way, and no per-scene set-up is needed
        reach = hand_reach_m(gripper)
        for k in kept:
            rec = records[k]
            T_wo = drop.T_world_object[k]
            near = np.linalg.norm(T0[:, :3, 3] - T_wo[:3, 3], axis=1) <= reach + bounding_radius(rec)
            todo = np.flatnonzero(near & approach_free.any(axis=1))
            if len(todo):
                checker = object_checker(gripper, rec, cfg.analyze.collision_geometry, cfg.analyze.cover_spacing_m)
                T_og = geo.invert(T_wo) @ T0[todo]
                approach_free[todo] &= ~checker.grasp_collisions(T_og, angles, width[todo])
    kind = assign_kinds(cat["label"], cat["tried"], approach_free, cat["good"])
    kind[cat["repaired"]] = KIND_REPAIRED
    keep = kind != 255
    return {"p1": cat["p1"][keep], "p2": cat["p2"][keep], "n1": cat["n1"][keep], "n2": cat["n2"][keep],
            "object": cat["object"][keep].astype(np.int16), "kind": kind[keep],
            "quality": cat["quality"][keep].astype(np.float32), "approach_free": approach_free[keep],
            "T0": cat["T0"][keep],
            "angles": angles.astype(np.float32)}


def build_scene(scene_id: str, seed: int, pool: list, labels: dict, cfg, volume, gripper,
                timers: dict, T_start=None) -> tuple[dict | None, str]:
    """One scene as a shard dict (:mod:`datagen.shards`), or (None, reason) when skipped."""
    from datagen.scene import KIND_POSITIVE, drop_objects, observed_mask
    from datagen.tsdf import fuse_frames

    rng = np.random.default_rng(seed)
    count = int(rng.choice(np.asarray(cfg.scenes.object_counts)))
    records = [pool[i] for i in rng.integers(0, len(pool), size=count)]
    t = time.perf_counter()
    drop = drop_objects(records, rng, cfg.scenes, cfg.camera, timestep=cfg.scenes.timestep_s, T_start=T_start)
    timers["drop_s"] += time.perf_counter() - t
    if drop.warnings:
        return None, "mujoco warnings: " + "; ".join(drop.warnings)
    if not drop.kept.any():
        why = sorted(set(r for r in drop.reasons if r))
        return None, f"all {count} objects left the scene ({', '.join(why)})"
    t = time.perf_counter()
    T_wc = camera_poses(cfg, rng)
    depths, K = render_frames(drop, cfg, T_wc, rng)
    timers["render_s"] += time.perf_counter() - t
    t = time.perf_counter()
    tsdf, weight, frames = fuse_frames(volume, depths, K, T_wc, cfg.volume.keep_after)
    timers["fuse_s"] += time.perf_counter() - t
    t = time.perf_counter()
    pairs = scene_pairs(cfg, records, labels, drop, rng, gripper)
    observed = np.stack([observed_mask(tsdf[v], weight[v], volume.origin, volume.voxel_size_m, pairs["p1"],
                                       pairs["p2"], cfg.scenes.observed_tsdf_max) for v in range(len(frames))]) \
        if len(pairs["p1"]) else np.zeros((len(frames), 0), bool)
    timers["pairs_s"] += time.perf_counter() - t
    kept = np.flatnonzero(drop.kept)
    arrays = {
        "objects/id": np.asarray([records[k].id for k in kept], dtype=object),
        "objects/T_world_object": drop.T_world_object[kept].astype(np.float64),
        "objects/scale": np.asarray([records[k].scale for k in kept], dtype=np.float32),
        "camera/K": K.astype(np.float64),
        "camera/T_world_camera": T_wc.astype(np.float64),
        "volume/tsdf": tsdf,
        "volume/weight": weight,
        "volume/frames": frames,
        "pairs/p1": pairs["p1"].astype(np.float32),
        "pairs/p2": pairs["p2"].astype(np.float32),
        "pairs/n1": pairs["n1"].astype(np.float32),
        "pairs/n2": pairs["n2"].astype(np.float32),
        "pairs/object": pairs["object"],
        "pairs/label": (pairs["kind"] == KIND_POSITIVE).astype(np.uint8),
        "pairs/kind": pairs["kind"],
        "pairs/quality": pairs["quality"],
        "pairs/observed": observed,
        "pairs/approach_free": pairs["approach_free"],
        "pairs/approach_angles": pairs["angles"],
    }
    if cfg.scenes.store_depth:
        arrays["camera/depth"] = depths.astype(np.float16)
    attrs = {"seed": int(seed), "object_set": cfg.objects.name, "num_objects": int(len(kept)),
             "dropped": int(count), "removed": int(count - len(kept)), "settled": bool(drop.settled),
             "sim_time_s": float(drop.sim_time_s)}
    group_attrs = {"volume": {"origin": np.asarray(volume.origin, dtype=np.float64),
                              "voxel_size_m": float(volume.voxel_size_m), "truncation_m": float(volume.truncation_m)}}
    return {"id": scene_id, "attrs": attrs, "arrays": arrays, "group_attrs": group_attrs}, ""


# --------------------------------------------------------------------------- the unit
WALL_COVER_SPACING_M = 0.01   # the walls' pre-filter points: speed only, never the result


@lru_cache(maxsize=4)
def wall_checker(gripper, tray_size_m: tuple):
    """A checker holding the tray walls, built once per process: they are the same in every
    scene, and as large flat boxes they are the costliest part of an environment to set up."""
    import mujoco

    from datagen.collision import HandCollisionChecker
    from datagen.mjcf import tray, world
    from datagen.scene import tray_walls

    model = mujoco.MjModel.from_xml_string(world(tray(tray_size_m)))
    checker = HandCollisionChecker(gripper, cover_spacing_m=WALL_COVER_SPACING_M)
    checker.set_environment(*tray_walls(model))
    return checker


_OBJECT_CHECKERS: dict = {}
OBJECT_CHECKERS_MAX = 256     # checkers kept per process (one per object and setting)


def object_checker(gripper, rec, geometry: str, cover_spacing_m: float):
    """A checker holding one object in its own frame (visual mesh or hulls, as the analysis),
    built once per process and object: objects recur across scenes and shards."""
    from datagen.collision import HandCollisionChecker

    key = (gripper, str(rec.dir), rec.content_hash, geometry, float(cover_spacing_m))
    checker = _OBJECT_CHECKERS.get(key)
    if checker is None:
        if len(_OBJECT_CHECKERS) >= OBJECT_CHECKERS_MAX:
            _OBJECT_CHECKERS.pop(next(iter(_OBJECT_CHECKERS)))
        checker = HandCollisionChecker(gripper, cover_spacing_m=cover_spacing_m)
        checker.set_environment([rec.load_hulls() if geometry == "hulls" else rec.load_mesh()])
        _OBJECT_CHECKERS[key] = checker
    return checker


def process(unit: Unit, cfg, rng: np.random.Generator) -> dict:
    """One shard: ``payload`` has first_scene, count, objects (ids with label files)."""
    import torch

    from datagen.scene import KIND_NAMES
    from datagen.shards import write_shard
    from datagen.tsdf import TSDFVolume, resolve_device
    from meshes.catalog import load_catalog

    threads_before = torch.get_num_threads()
    torch.set_num_threads(max(1, int(cfg.executor.num_cpus_per_unit)))
    try:
        by_id = {r.id: r for r in load_catalog(meshes_dir(cfg))}
        ids = unit.payload["objects"]
        missing = [i for i in ids if i not in by_id]
        if missing:
            raise SkipUnit(f"objects {missing} are not in the catalog of {meshes_dir(cfg)}")
        pool = [by_id[i] for i in ids]
        labels = {i: load_labels(labels_dir(cfg) / f"{i}.h5") for i in ids}
        gripper = cfg.gripper.model()
        volume = TSDFVolume.from_config(cfg.volume, resolve_device(cfg.volume.device))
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
        write_shard(unit.output, scenes, cfg.hash(), attrs={
            "object_set": cfg.objects.name, "num_scenes": len(scenes), "num_volumes": volumes,
            "pairs_by_kind": by_kind, "skipped_scenes": json.dumps(skipped), "num_skipped_scenes": len(skipped),
            "unit": unit.id}, compression=cfg.scenes.compression, level=cfg.scenes.compression_level)
        timers["write_s"] += time.perf_counter() - t
        counts = {"scenes": len(scenes), "scenes_skipped": len(skipped), "volumes": volumes,
                  "objects": sum(sc["attrs"]["num_objects"] for sc in scenes),
                  "objects_removed": sum(sc["attrs"]["removed"] for sc in scenes),
                  "pairs": sum(by_kind.values()), "pairs_observed_last_volume": observed,
                  **{f"pairs_{k}": v for k, v in by_kind.items()},
                  **{k: round(v, 4) for k, v in timers.items()}}
        for sk in skipped:
            key = "skipped_fell_out" if "left the scene" in sk["reason"] else "skipped_other"
            counts[key] = counts.get(key, 0) + 1
        return counts
    finally:
        torch.set_num_threads(threads_before)


# --------------------------------------------------------------------------- the stage
def list_units(cfg, object_ids: list) -> list[Unit]:
    from datagen.shards import shard_name

    out = scenes_dir(cfg)
    per = cfg.scenes.scenes_per_shard
    n = math.ceil(cfg.scenes.num_scenes / per)
    return [Unit(id=f"shard-{i:05d}", output=str(out / shard_name(i)),
                 payload={"first_scene": i * per, "count": min(per, cfg.scenes.num_scenes - i * per),
                          "objects": list(object_ids)})
            for i in range(n)]


def check_shard(unit: Unit, path: Path) -> str | None:
    """The resume check of an existing shard beyond its schema and checksum: it is this unit's
    (``unit`` attribute), holds its scenes (kept + skipped = the unit's count) and its own
    count attributes agree with its data."""
    import h5py

    from datagen.shards import count_disagreements, scene_counts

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
    from datagen.shards import INDEX_NAME, write_index

    if cfg.volume.device == "cuda" and cfg.executor.name != "ray":
        # Local workers see this machine's devices: say it once, not once per shard. (On Ray the
        # driver may have no GPU while the units' nodes do.)
        from datagen.tsdf import resolve_device

        resolve_device("cuda")
    pool, missing = labelled_objects(cfg)
    if not pool:
        raise FileNotFoundError(f"no label files for the objects of {meshes_dir(cfg)} in {labels_dir(cfg)}: "
                                f"run `python -m datagen stage=label objects={cfg.objects.name}` first")
    out = scenes_dir(cfg)
    units = list_units(cfg, [r.id for r in pool])
    with OutputLock(out, PRODUCER_STAGE, cfg.executor.lock_wait_s):
        summary = run_stage(PRODUCER_STAGE, cfg, units, process, out, desc=f"scenes {cfg.objects.name}",
                            check=check_shard)
        # exactly this config's shards: no stray copies, none of a larger earlier run
        index = write_index(out, cfg.objects.name, cfg.hash(), [Path(u.output).name for u in units])
    summary.extra["index"] = str(out / INDEX_NAME)
    summary.extra["totals"] = index["totals"]
    if missing:
        summary.extra["objects_without_labels"] = missing
    return summary
