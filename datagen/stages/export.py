"""stage=export format=acronym: per-object grasp files in the ACRONYM layout.

Existing trainers that read ACRONYM (``grasps/transforms``, ``grasps/qualities/flex/
object_in_gripper``, ``object/file``, ``object/scale``, ``gripper/type``) can use our physically
validated labels unchanged. Layout, under ``<out>/export/acronym/<set>/``::

    grasps/<object_id>.h5     one file per object
    meshes/<object_id>.obj    the object's mesh (object frame = centre of mass, metres)

Every tried (pair, approach angle) candidate becomes one grasp. ACRONYM's Franka frame has its
origin at the hand base, z the approach and the fingers opening along x; ours opens along y, so
``T_object_grasp = T_object_hand @ Rz(90 deg)``.
"""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from datagen import geometry as geo
from datagen.paths import labels_dir, meshes_dir, stage_dir
from datagen.units import SkipUnit, Unit, atomic_output, run_stage

# Our hand frame -> ACRONYM's franka_panda frame (fingers along x instead of y).
R_HAND_ACRONYM = geo.make_transform(geo.axis_angle_to_mat(np.array([0.0, 0.0, 1.0]), np.pi / 2), np.zeros(3))


def export_dir(cfg) -> Path:
    return stage_dir(cfg, "export", f"{cfg.format}/{cfg.objects.name}")


def grasps_from_labels(f, gripper, quality_threshold: float):
    """Tried candidates of one labels file -> dict of ACRONYM-ready arrays (G = tried pairs x angles)."""
    p1, p2 = f["p1"][()], f["p2"][()]
    angles = f["approach_angles"][()].astype(np.float64)
    trials = f["physics/trials"][()].astype(np.int64)
    success = f["physics/success"][()].astype(np.int64)
    pair, ang = np.nonzero(trials > 0)
    T_grasp = geo.grasp_frames(p1[pair], p2[pair], angles)[np.arange(len(pair)), ang]  # (G,4,4)
    T_hand = gripper.hand_poses(T_grasp)
    fraction = success[pair, ang] / trials[pair, ang]
    return {
        "transforms": T_hand @ R_HAND_ACRONYM,
        "object_in_gripper": (fraction >= quality_threshold).astype(np.int64),
        "success_fraction": fraction.astype(np.float32),
        "trials": trials[pair, ang].astype(np.uint8),
        "contacts": np.stack([p1[pair], p2[pair]], axis=1).astype(np.float32),
        "width_m": f["width_m"][()][pair].astype(np.float32),
        "pair_index": pair.astype(np.int32),
        "angle_index": ang.astype(np.int32),
    }


def process(unit: Unit, cfg, rng) -> dict:
    import h5py

    from datagen.schema import open_checked
    from meshes.catalog import load_object

    rec = load_object(unit.payload["object_dir"])
    src = Path(unit.payload["labels"])
    with open_checked(src, "labels") as f:
        g = grasps_from_labels(f, cfg.gripper.model(), cfg.label.quality_threshold)
    if len(g["transforms"]) == 0:
        raise SkipUnit(f"{rec.id}: no physically tried candidates in {src.name}")
    root = Path(unit.payload["root"])
    mesh_rel = f"meshes/{rec.id}.obj"
    (root / "meshes").mkdir(parents=True, exist_ok=True)
    with atomic_output(root / mesh_rel) as tmp:
        shutil.copyfile(rec.visual_path, tmp)
    with atomic_output(unit.output) as tmp:
        with h5py.File(tmp, "w") as out:
            out.attrs["producer"] = "datagen"
            out.attrs["source"] = str(src)
            out.attrs["config_hash"] = cfg.hash()
            out.create_dataset("grasps/transforms", data=g["transforms"])
            out.create_dataset("grasps/qualities/flex/object_in_gripper", data=g["object_in_gripper"])
            out.create_dataset("grasps/qualities/datagen/success_fraction", data=g["success_fraction"])
            out.create_dataset("grasps/qualities/datagen/trials", data=g["trials"])
            out.create_dataset("grasps/contacts", data=g["contacts"])
            out.create_dataset("grasps/width_m", data=g["width_m"])
            out.create_dataset("grasps/source_pair", data=g["pair_index"])
            out.create_dataset("grasps/source_angle", data=g["angle_index"])
            out.create_dataset("object/file", data=mesh_rel)
            out.create_dataset("object/scale", data=1.0)
            out.create_dataset("object/mass", data=float(rec.mass_kg))
            out.create_dataset("object/density", data=float(rec.density_kg_m3))
            out.create_dataset("object/volume", data=float(rec.volume_m3))
            out.create_dataset("object/com", data=np.zeros(3))
            out.create_dataset("object/inertia", data=np.asarray(rec.inertia, dtype=np.float64))
            out.create_dataset("object/friction", data=float(np.mean(cfg.label.friction_range)))
            out.create_dataset("gripper/type", data="franka_panda")
            out.create_dataset("gripper/configuration", data=g["width_m"])
    return {"grasps": int(len(g["transforms"])), "positive_grasps": int(g["object_in_gripper"].sum())}


def run(cfg):
    from meshes.catalog import load_catalog

    if cfg.format != "acronym":
        raise ValueError(f"format: unknown export format {cfg.format!r}; available: ['acronym']")
    src = Path(cfg.data) if cfg.data else labels_dir(cfg)
    if not src.is_dir():
        raise FileNotFoundError(f"no labels at {src}: run `python -m datagen stage=label` first (or set data=DIR)")
    records = {r.id: r for r in load_catalog(meshes_dir(cfg))}
    root = export_dir(cfg)
    units = []
    for path in sorted(src.glob("*.h5")):
        if path.stem not in records:
            continue
        units.append(Unit(id=path.stem, output=str(root / "grasps" / f"{path.stem}.h5"),
                          payload={"labels": str(path), "object_dir": records[path.stem].dir, "root": str(root)}))
    if not units:
        raise FileNotFoundError(f"no label files for the objects of set {cfg.objects.name!r} in {src}")
    # label files must be those their stage wrote (checksums in its manifest)
    from datagen.units import check_against_manifest

    check_against_manifest([Path(u.payload["labels"]) for u in units], src, cfg.data_mismatch)
    return run_stage("export", cfg, units, process, root, desc="export acronym")
