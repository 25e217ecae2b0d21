"""Copy a trained checkpoint into checkpoints/ with the manifest of the data it was trained on.

    .venv/bin/python scripts/package_checkpoint.py OUT/train/cpn OUT/scenes/primitive [--name cpn-default]
    .venv/bin/python scripts/package_checkpoint.py OUT/train/vgn-authors OUT/vgndata/primitive --name vgn-default

        [--command "python -m datagen ..."]...

Writes checkpoints/<name>.pt (the weights-only best checkpoint), checkpoints/<name>.json and
checkpoints/<name>-learning_curve.png. The JSON: ``summary`` (objects, scenes, volumes and pairs
per kind of the data; the train / validation / test split by scenes and volumes), ``commands``
(the exact commands that made the data and the checkpoint, as given with ``--command``), the
training config, the final and best validation metrics, every epoch's metrics (``history``),
the test split's natural-prevalence figures (``test_split``, from the run's
``test_metrics.json``), the best epoch (the best validation AP, or the lowest validation loss
for a kind without AP, VGN's recipe), the dataset's index.json (shards with sha256 checksums, label counts),
the config of the stages that made it (for VGN's recipe folder, ``stage=vgndata``, in place of
the shard index: its grasp table's checksum and counts and its setup), and the training objects by content hash
(``trained_on.objects``, :mod:`training.heldout`), so that ``stage=eval`` can refuse to report
on them.

    .venv/bin/python scripts/package_checkpoint.py --objects-from OUT/meshes/primitive [--name cpn-default]

adds (or replaces) only ``trained_on.objects`` of an existing manifest, from an object set
rebuilt with the manifest's own ``objects`` config (checked key by key; the .pt is not touched).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def scrub(obj, prefix: str):
    """The same structure with the local output root replaced by ``<out>`` in every string
    (a shipped file must not carry the paths of the machine that made it)."""
    if isinstance(obj, str):
        return obj.replace(prefix, "<out>")
    if isinstance(obj, dict):
        return {k: scrub(v, prefix) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(scrub(v, prefix) for v in obj)
    return obj


def objects_of(meshes_set_dir: Path) -> dict:
    """``trained_on.objects`` from an object set folder (``OUT/meshes/<set>``)."""
    from datagen.catalog import load_catalog
    from training.heldout import objects_block

    records = load_catalog(meshes_set_dir)
    if not records:
        raise SystemExit(f"{meshes_set_dir}: no objects in catalog.json")
    return objects_block(records, meshes_set_dir.name)


def add_objects(name: str, meshes_set_dir: Path) -> None:
    """Add the training objects to an existing manifest, after checking that the object set was
    made with the manifest's own ``objects`` config (every key both have) and the same seed."""
    path = ROOT / "checkpoints" / f"{name}.json"
    card = json.loads(path.read_text())
    want = card["trained_on"]["scenes_config"]
    made = json.loads((meshes_set_dir / "config.json").read_text())["config"]
    diff = [k for k in want["objects"] if k in made["objects"] and made["objects"][k] != want["objects"][k]]
    if want.get("seed") != made.get("seed"):
        diff.append("seed")
    if diff:
        raise SystemExit(f"{meshes_set_dir}: made with other objects settings than {path.name} records: {diff}")
    block = objects_of(meshes_set_dir)
    if block["count"] != want["objects"]["count"]:
        raise SystemExit(
            f"{meshes_set_dir}: {block['count']} objects, the manifest trained on objects.count={want['objects']['count']}"
        )
    card["trained_on"]["objects"] = block
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(card, indent=2))
    tmp.replace(path)
    print(json.dumps({"manifest": str(path.relative_to(ROOT)), "objects": block["count"], "set": block["set"]}))


def summary_of(index: dict, objects: dict, split: dict | None) -> dict:
    """What the checkpoint was trained on, in totals: objects, scenes, volumes, pairs per kind,
    and the split of scenes and volumes into train / validation / test."""
    kinds: dict = {}
    for sh in index.get("shards", []):
        for k, v in (sh.get("pairs_by_kind") or {}).items():
            kinds[k] = kinds.get(k, 0) + int(v)
    out = {
        "objects": int(objects["count"]),
        "object_set": objects["set"],
        "scenes": sum(int(sh.get("scenes", 0)) for sh in index.get("shards", [])),
        "volumes": sum(int(sh.get("volumes", 0)) for sh in index.get("shards", [])),
        "shards": len(index.get("shards", [])),
        "pairs_by_kind": kinds,
        "pairs": sum(kinds.values()),
    }
    if split:
        out["split"] = {
            "train_scenes": len(split.get("train_scenes", [])),
            "val_scenes": len(split.get("val_scenes", [])),
            "test_scenes": len(split.get("test_scenes", [])),
            "train_volumes": split.get("train_volumes"),
            "val_volumes": split.get("val_volumes"),
            "test_volumes": split.get("test_volumes"),
            "empty_volumes": split.get("empty_volumes"),
            "voxel_size_m": split.get("voxel_size_m"),
            "shape": split.get("shape"),
        }
    return out


def recipe_index(data_dir: Path) -> dict:
    """A VGN recipe folder (``stage=vgndata``: ``grasps.csv`` and ``setup.json``) in place of a
    shard index: the grasp table's checksum and counts, the setup VGN's code reads."""
    import csv

    path = data_dir / "grasps.csv"
    with path.open() as fh:
        rows = list(csv.DictReader(fh))
    setup = json.loads((data_dir / "setup.json").read_text())
    return {
        "kind": "vgn_recipe",
        "grasps_csv_sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
        "grasps": len(rows),
        "positives": sum(int(float(r["label"])) for r in rows),
        "scenes": len({r["scene_id"] for r in rows}),
        "setup": {k: v for k, v in setup.items() if k != "intrinsic"},
    }


def recipe_summary(index: dict, objects: dict) -> dict:
    return {
        "objects": int(objects["count"]),
        "object_set": objects["set"],
        "scenes": index["scenes"],
        "grasps": index["grasps"],
        "positives": index["positives"],
        "recipe": "vgn",
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("train_dir", type=Path, nargs="?")
    ap.add_argument("data_dir", type=Path, nargs="?")
    ap.add_argument("--name", default="cpn-default")
    ap.add_argument(
        "--command", action="append", default=[], help="a command that made the data or the checkpoint (repeat, in order)"
    )
    ap.add_argument(
        "--objects-from",
        type=Path,
        default=None,
        help="only add trained_on.objects to an existing manifest, from this object set folder",
    )
    a = ap.parse_args()
    if a.objects_from is not None:
        add_objects(a.name, a.objects_from)
        return
    if a.train_dir is None or a.data_dir is None:
        ap.error("train_dir and data_dir are required (or --objects-from)")
    best = a.train_dir / "checkpoints" / "best.pt"
    metrics = [json.loads(line) for line in (a.train_dir / "metrics.jsonl").read_text().splitlines() if line.strip()]
    if not best.is_file() or not metrics:
        raise SystemExit(f"{a.train_dir}: no best.pt or metrics.jsonl")
    out = ROOT / "checkpoints"
    out.mkdir(exist_ok=True)
    dst = out / f"{a.name}.pt"
    data_root = a.data_dir.resolve().parent.parent
    prefix = str(data_root)
    import torch

    ckpt = torch.load(best, map_location="cpu", weights_only=True)
    ckpt = {k: (v if k == "model_state" else scrub(v, prefix)) for k, v in ckpt.items()}
    tmp = dst.with_suffix(".pt.tmp")
    torch.save(ckpt, tmp)
    tmp.replace(dst)
    scored = [m for m in metrics if m.get("val_ap") is not None]
    by_loss = [m for m in metrics if m.get("val_loss") is not None]
    # the trainer's own choice: the best validation AP, or (VGN on its own recipe, which has no
    # AP) the lowest validation loss
    best_epoch = (
        max(scored, key=lambda m: m["val_ap"])
        if scored
        else min(by_loss, key=lambda m: m["val_loss"])
        if by_loss
        else metrics[-1]
    )
    recipe = not (a.data_dir / "index.json").is_file() and (a.data_dir / "grasps.csv").is_file()
    stage_configs = {}
    for stage in ("meshes", "analysis", "labels", "vgndata" if recipe else "scenes"):
        cfg = data_root / stage / a.data_dir.name / "config.json"
        if cfg.is_file():
            stage_configs[stage] = json.loads(cfg.read_text())["config_hash"]
    index = recipe_index(a.data_dir) if recipe else json.loads((a.data_dir / "index.json").read_text())
    split = json.loads((a.train_dir / "data.json").read_text()) if (a.train_dir / "data.json").is_file() else None
    objects = objects_of(data_root / "meshes" / a.data_dir.name)
    test_path = a.train_dir / "test_metrics.json"
    curve = a.train_dir / "learning_curve.png"
    if curve.is_file():
        tmp_png = out / f"{a.name}-learning_curve.png.tmp"
        tmp_png.write_bytes(curve.read_bytes())
        tmp_png.replace(out / f"{a.name}-learning_curve.png")
    card = {
        "checkpoint": dst.name,
        "summary": recipe_summary(index, objects) if recipe else summary_of(index, objects, split),
        "commands": list(a.command),
        "sha256": hashlib.sha256(dst.read_bytes()).hexdigest(),
        "trained_on": {
            "index": index,
            "stage_config_hashes": stage_configs,
            "scenes_config": json.loads((a.data_dir / "config.json").read_text())["config"],
            "objects": objects,
        },
        "train_config": json.loads((a.train_dir / "config.json").read_text()),
        "data_split": split,
        "best_epoch": best_epoch,
        "final_epoch": metrics[-1],
        "history": metrics,
        "test_split": json.loads(test_path.read_text()) if test_path.is_file() else None,
        "learning_curve": f"{a.name}-learning_curve.png" if curve.is_file() else None,
    }
    card = scrub(card, prefix)
    tmp = out / f"{a.name}.json.tmp"
    tmp.write_text(json.dumps(card, indent=2))
    tmp.replace(out / f"{a.name}.json")
    print(
        json.dumps(
            {
                "checkpoint": str(dst.relative_to(ROOT)),
                "bytes": dst.stat().st_size,
                "best_epoch": best_epoch.get("epoch"),
                "val_ap": best_epoch.get("val_ap"),
                "val_accuracy": best_epoch.get("val_accuracy"),
            }
        )
    )


if __name__ == "__main__":
    main()
