"""Pair classification figures of a CPN on scene shards, at the data's natural prevalence.

The trainer's validation figures (``val_ap``, ``val_accuracy`` in ``metrics.jsonl``) are computed
on pairs re-drawn to ``train.positive_fraction`` (50 %) positives per volume, repeating the few
positives of a volume many times: they select the model, they do not describe what a detector
meets. :func:`evaluate_pairs` scores **every observed pair of every volume once** (the natural
prevalence: positives are a small fraction) and reports

* overall: AP, accuracy (with a 95 % Wilson interval), precision, recall, the prevalence;
* per kind (``pairs/kind``: positive, physically failed, scene-colliding, re-paired): the count,
  the accuracy at the 0.5 threshold (Wilson interval) and, for each negative kind, the AP of the
  positives against that kind alone (how well the network separates them);
* beside it, labelled ``balanced``, the trainer's figure: AP and accuracy on the trainer's
  balanced draw (same sampler, :func:`training.dataset.draw_pairs`).

Use it on shards the model was neither trained nor selected on (a separate test split: other
scenes, other objects): ``scripts/classification_report.py CHECKPOINT SHARD_DIR``.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

KIND_NAMES = {0: "positive", 1: "physically failed", 2: "scene-colliding", 3: "re-paired"}


def kind_name(k: int) -> str:
    return KIND_NAMES.get(int(k), f"kind {int(k)}")


def score_volumes(model, index, records, device="cpu", chunk: int = 16384):
    """Scores of every observed pair of each volume: (prob, label, kind) flat arrays, and the
    (volume, pair) index of each row. One U-Net pass per volume; pairs in chunks."""
    import h5py
    import torch

    probs, labels, kinds, rows = [], [], [], []
    dev = torch.device(device)
    files = {}
    try:
        for vi, rec in enumerate(records):                                # volumes
            f = files.get(rec.shard) or files.setdefault(rec.shard, h5py.File(rec.shard, "r"))
            g = f[rec.scene]
            observed = g["pairs/observed"][rec.v].astype(bool)
            sel = np.flatnonzero(observed)
            if len(sel) == 0:
                continue
            tsdf = torch.as_tensor(g["volume/tsdf"][rec.v].astype(np.float32), device=dev)[None, None]
            origin = index.origins[rec.scene_key]
            vs = index.voxel_size_m
            w1 = (g["pairs/p1"][()][sel].astype(np.float64) - origin) / vs
            w2 = (g["pairs/p2"][()][sel].astype(np.float64) - origin) / vs
            with torch.no_grad():
                feats = model.features(tsdf)
                out = [torch.sigmoid(model.score(feats, torch.as_tensor(w1[s:s + chunk], dtype=torch.float32,
                                                                         device=dev)[None],
                                                 torch.as_tensor(w2[s:s + chunk], dtype=torch.float32,
                                                                 device=dev)[None])).float().cpu().numpy().ravel()
                       for s in range(0, len(sel), chunk)]
            probs.append(np.concatenate(out))
            labels.append(g["pairs/label"][()][sel].astype(bool))
            kinds.append(g["pairs/kind"][()][sel].astype(np.int64) if "pairs/kind" in g
                         else np.where(labels[-1], 0, 1))
            rows.append(np.stack([np.full(len(sel), vi), sel], axis=1))
    finally:
        for f in files.values():
            f.close()
    if not probs:
        return np.zeros(0), np.zeros(0, bool), np.zeros(0, np.int64), np.zeros((0, 2), np.int64)
    return np.concatenate(probs), np.concatenate(labels), np.concatenate(kinds), np.concatenate(rows)


def natural_metrics(prob: np.ndarray, label: np.ndarray, kind: np.ndarray, threshold: float = 0.5) -> dict:
    """The figures of the module doc from flat (prob, label, kind) arrays."""
    from training.evaluate import rate
    from training.trainer import average_precision, binary_metrics

    prob = np.asarray(prob, dtype=np.float64)
    y = np.asarray(label, dtype=bool)
    kind = np.asarray(kind, dtype=np.int64)
    pred = prob >= threshold
    m = binary_metrics(prob, y, threshold)
    out = {"pairs": int(len(y)), "positives": int(y.sum()), "prevalence": float(y.mean()) if len(y) else None,
           "ap": m["ap"], "accuracy": rate(int((pred == y).sum()), len(y)),
           "precision": m["precision"], "recall": m["recall"], "threshold": threshold, "by_kind": {}}
    for k in np.unique(kind):
        sel = kind == k
        row = {"pairs": int(sel.sum()), "accuracy": rate(int((pred[sel] == y[sel]).sum()), int(sel.sum())),
               "mean_score": float(prob[sel].mean())}
        if not y[sel].all():          # a negative kind: positives against this kind alone
            both = y | sel
            row["ap_vs_positives"] = average_precision(prob[both], y[both])
        out["by_kind"][kind_name(k)] = row
    return out


def balanced_draw(index, records, rows: np.ndarray, label: np.ndarray, pairs_per_volume: int,
                  positive_fraction: float, seed: int) -> np.ndarray:
    """Indices into the flat arrays of the trainer's balanced draw (``draw_pairs`` per volume,
    the validation stream), so the balanced figure is the one the trainer reports."""
    from training.dataset import _STREAM_VAL, draw_pairs

    picks = []
    for vi in range(len(records)):                                     # volumes
        rows_v = np.flatnonzero(rows[:, 0] == vi)
        if len(rows_v) == 0:
            continue
        rng = np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(_STREAM_VAL, 0, vi)))
        pos, neg = rows_v[label[rows_v]], rows_v[~label[rows_v]]
        picks.append(draw_pairs(rng, pos, neg, pairs_per_volume, positive_fraction))
    return np.concatenate(picks) if picks else np.zeros(0, np.int64)


def evaluate_pairs(checkpoint, data_dir, device: str = "cpu", pairs_per_volume: int = 512,
                   positive_fraction: float = 0.5, seed: int = 0) -> dict:
    """Natural-prevalence and balanced figures of a checkpoint on a folder of scene shards."""
    from training.checkpoint import load_model
    from training.dataset import find_shards, index_shards
    from training.trainer import binary_metrics

    model, meta = load_model(checkpoint, device)
    index = index_shards(find_shards(data_dir))
    trained_vs = (meta.get("volume") or {}).get("voxel_size_m")
    if trained_vs and abs(trained_vs - index.voxel_size_m) > 0.01 * trained_vs:
        raise ValueError(f"{data_dir}: {index.voxel_size_m * 1000:.1f} mm voxels, the checkpoint was trained on "
                         f"{trained_vs * 1000:.1f} mm")
    records = index.volumes
    prob, label, kind, rows = score_volumes(model, index, records, device)
    natural = natural_metrics(prob, label, kind)
    pick = balanced_draw(index, records, rows, label, pairs_per_volume, positive_fraction, seed)
    bal = binary_metrics(prob[pick], label[pick])
    return {"checkpoint": str(checkpoint), "data": str(data_dir), "volumes": len(records),
            "scenes": len(index.scene_keys), "natural": natural,
            "balanced": {"label": f"balanced: {pairs_per_volume} pairs per volume re-drawn to "
                                  f"{positive_fraction:.0%} positives (with repeats), as the trainer's validation",
                         "pairs": int(len(pick)), "ap": bal["ap"], "accuracy": bal["accuracy"]}}


def test_split_report(checkpoint, index, records, device: str = "cpu", cfg=None) -> dict | None:
    """The trainer's test-split figures: :func:`natural_metrics` of the checkpoint on every
    labelled item ``records`` observe, once (scenes neither trained nor selected on), with the
    split's size: the CPN's observed pairs, VGN's observed grasps (its kind's ``score_volumes``);
    None for a kind without one."""
    from training.checkpoint import load_model
    from training.kinds import get_kind

    model, meta = load_model(checkpoint, device)
    kind_of = get_kind(meta.get("model", "cpn"))
    if kind_of.score_volumes is None:
        return None
    prob, label, kind = kind_of.score_volumes(model, cfg, index, records, device)
    out = natural_metrics(prob, label, kind)
    out.update(split="test", checkpoint=str(checkpoint), epoch=int(meta.get("epoch", 0)),
               volumes=len(records), scenes=len({r.scene_key for r in records}))
    return out


def shard_objects(data_dir) -> list[str]:
    """Object ids used by the scenes of a shard folder (sorted, unique)."""
    import h5py

    from training.dataset import find_shards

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
    from meshes.catalog import load_catalog
    from training.heldout import seen_objects, training_objects

    trained = training_objects(checkpoint)
    data_dir = Path(data_dir)
    mdir = data_dir.parent.parent / "meshes" / data_dir.name
    if trained is None or not (mdir / "catalog.json").is_file():
        return {"status": "unknown", "seen": []}
    used = set(shard_objects(data_dir))
    records = [r for r in load_catalog(mdir) if r.id in used]
    seen = seen_objects(records, trained)
    return {"status": "seen objects" if seen else "held-out", "objects": len(records), "seen": seen}
