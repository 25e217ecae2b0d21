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
scenes, other objects): ``scripts/classification_report.py CHECKPOINT SHARD_DIR``
(:mod:`training.checkpointreport` gives these figures of a checkpoint file).
"""

from __future__ import annotations

import h5py
import numpy as np
import torch

from datagen.stats import rate
from training.dataset import _STREAM_VAL, draw_pairs
from training.metrics import average_precision, binary_metrics

KIND_NAMES = {0: "positive", 1: "physically failed", 2: "scene-colliding", 3: "re-paired"}


def kind_name(k: int) -> str:
    return KIND_NAMES.get(int(k), f"kind {int(k)}")


def score_volumes(model, index, records, device="cpu", chunk: int = 16384):
    """Scores of every observed pair of each volume: (prob, label, kind) flat arrays, and the
    (volume, pair) index of each row. One U-Net pass per volume; pairs in chunks."""
    probs, labels, kinds, rows = [], [], [], []
    dev = torch.device(device)
    files = {}
    try:
        for vi, rec in enumerate(records):  # volumes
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
                out = [
                    torch.sigmoid(
                        model.score(
                            feats,
                            torch.as_tensor(w1[s : s + chunk], dtype=torch.float32, device=dev)[None],
                            torch.as_tensor(w2[s : s + chunk], dtype=torch.float32, device=dev)[None],
                        )
                    )
                    .float()
                    .cpu()
                    .numpy()
                    .ravel()
                    for s in range(0, len(sel), chunk)
                ]
            probs.append(np.concatenate(out))
            labels.append(g["pairs/label"][()][sel].astype(bool))
            kinds.append(g["pairs/kind"][()][sel].astype(np.int64) if "pairs/kind" in g else np.where(labels[-1], 0, 1))
            rows.append(np.stack([np.full(len(sel), vi), sel], axis=1))
    finally:
        for f in files.values():
            f.close()
    if not probs:
        return np.zeros(0), np.zeros(0, bool), np.zeros(0, np.int64), np.zeros((0, 2), np.int64)
    return np.concatenate(probs), np.concatenate(labels), np.concatenate(kinds), np.concatenate(rows)


def natural_metrics(prob: np.ndarray, label: np.ndarray, kind: np.ndarray, threshold: float = 0.5) -> dict:
    """The figures of the module doc from flat (prob, label, kind) arrays."""
    prob = np.asarray(prob, dtype=np.float64)
    y = np.asarray(label, dtype=bool)
    kind = np.asarray(kind, dtype=np.int64)
    pred = prob >= threshold
    m = binary_metrics(prob, y, threshold)
    out = {
        "pairs": int(len(y)),
        "positives": int(y.sum()),
        "prevalence": float(y.mean()) if len(y) else None,
        "ap": m["ap"],
        "accuracy": rate(int((pred == y).sum()), len(y)),
        "precision": m["precision"],
        "recall": m["recall"],
        "threshold": threshold,
        "by_kind": {},
    }
    for k in np.unique(kind):
        sel = kind == k
        row = {
            "pairs": int(sel.sum()),
            "accuracy": rate(int((pred[sel] == y[sel]).sum()), int(sel.sum())),
            "mean_score": float(prob[sel].mean()),
        }
        if not y[sel].all():  # a negative kind: positives against this kind alone
            both = y | sel
            row["ap_vs_positives"] = average_precision(prob[both], y[both])
        out["by_kind"][kind_name(k)] = row
    return out


def balanced_draw(
    index, records, rows: np.ndarray, label: np.ndarray, pairs_per_volume: int, positive_fraction: float, seed: int
) -> np.ndarray:
    """Indices into the flat arrays of the trainer's balanced draw (``draw_pairs`` per volume,
    the validation stream), so the balanced figure is the one the trainer reports."""
    picks = []
    for vi in range(len(records)):  # volumes
        rows_v = np.flatnonzero(rows[:, 0] == vi)
        if len(rows_v) == 0:
            continue
        rng = np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(_STREAM_VAL, 0, vi)))
        pos, neg = rows_v[label[rows_v]], rows_v[~label[rows_v]]
        picks.append(draw_pairs(rng, pos, neg, pairs_per_volume, positive_fraction))
    return np.concatenate(picks) if picks else np.zeros(0, np.int64)
