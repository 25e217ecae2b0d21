"""The classification figures of a checkpoint file: on a folder of scene shards at the natural
prevalence and on the trainer's balanced draw (:func:`evaluate_pairs`), on the trainer's test split
(:func:`test_split_report`), and whether the shards' objects are held out from its training
(:func:`held_out_status`). The figures themselves are :mod:`training.classification`'s.
"""

from __future__ import annotations

from pathlib import Path

import h5py

from datagen.catalog import load_catalog
from training.classification import balanced_draw, natural_metrics, score_volumes
from training.dataset import find_shards, index_shards
from training.heldout import seen_objects, training_objects
from training.kinds import get_kind, load_model
from training.metrics import binary_metrics


def evaluate_pairs(
    checkpoint, data_dir, device: str = "cpu", pairs_per_volume: int = 512, positive_fraction: float = 0.5, seed: int = 0
) -> dict:
    """Natural-prevalence and balanced figures of a checkpoint on a folder of scene shards."""
    model, meta = load_model(checkpoint, device)
    index = index_shards(find_shards(data_dir))
    trained_vs = (meta.get("volume") or {}).get("voxel_size_m")
    if trained_vs and abs(trained_vs - index.voxel_size_m) > 0.01 * trained_vs:
        raise ValueError(
            f"{data_dir}: {index.voxel_size_m * 1000:.1f} mm voxels, the checkpoint was trained on {trained_vs * 1000:.1f} mm"
        )
    records = index.volumes
    prob, label, kind, rows = score_volumes(model, index, records, device)
    natural = natural_metrics(prob, label, kind)
    pick = balanced_draw(index, records, rows, label, pairs_per_volume, positive_fraction, seed)
    bal = binary_metrics(prob[pick], label[pick])
    return {
        "checkpoint": str(checkpoint),
        "data": str(data_dir),
        "volumes": len(records),
        "scenes": len(index.scene_keys),
        "natural": natural,
        "balanced": {
            "label": f"balanced: {pairs_per_volume} pairs per volume re-drawn to "
            f"{positive_fraction:.0%} positives (with repeats), as the trainer's validation",
            "pairs": int(len(pick)),
            "ap": bal["ap"],
            "accuracy": bal["accuracy"],
        },
    }


def test_split_report(checkpoint, index, records, device: str = "cpu", cfg=None) -> dict | None:
    """The trainer's test-split figures: :func:`natural_metrics` of the checkpoint on every
    labelled item ``records`` observe, once (scenes neither trained nor selected on), with the
    split's size: the CPN's observed pairs, VGN's observed grasps (its kind's ``score_volumes``);
    None for a kind without one."""
    model, meta = load_model(checkpoint, device)
    kind_of = get_kind(meta.get("model", "cpn"))
    if kind_of.score_volumes is None:
        return None
    prob, label, kind = kind_of.score_volumes(model, cfg, index, records, device)
    out = natural_metrics(prob, label, kind)
    out.update(
        split="test",
        checkpoint=str(checkpoint),
        epoch=int(meta.get("epoch", 0)),
        volumes=len(records),
        scenes=len({r.scene_key for r in records}),
    )
    return out


def shard_objects(data_dir) -> list[str]:
    """Object ids used by the scenes of a shard folder (sorted, unique)."""
    ids = set()
    for p in find_shards(data_dir):
        with h5py.File(p, "r") as f:
            for name in f:
                if isinstance(f[name], h5py.Group) and "objects/id" in f[name]:
                    ids.update(v.decode() if isinstance(v, bytes) else str(v) for v in f[name]["objects/id"][()])
    return sorted(ids)


def held_out_status(checkpoint, data_dir) -> dict:
    """Whether the shards' objects are among the checkpoint's training objects (by content hash,
    :mod:`training.heldout`), using the object set beside the shards (``<out>/meshes/<set>``)."""
    trained = training_objects(checkpoint)
    data_dir = Path(data_dir)
    mdir = data_dir.parent.parent / "meshes" / data_dir.name
    if trained is None or not (mdir / "catalog.json").is_file():
        return {"status": "unknown", "seen": []}
    used = set(shard_objects(data_dir))
    records = [r for r in load_catalog(mdir) if r.id in used]
    seen = seen_objects(records, trained)
    return {"status": "seen objects" if seen else "held-out", "objects": len(records), "seen": seen}
