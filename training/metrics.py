"""The binary classifiers' loss and figures, one home for the trainer, every model kind's loss and
the classification reports: the (class-weighted) cross-entropy, average precision, the threshold
figures.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F


def bce_loss(logits: torch.Tensor, labels: torch.Tensor, class_weighted: bool = False) -> torch.Tensor:
    """Mean binary cross-entropy; ``class_weighted`` weighs the batch's two classes equally."""
    weight = None
    if class_weighted:
        n, pos = labels.numel(), labels.sum()
        neg = n - pos
        if pos > 0 and neg > 0:
            weight = torch.where(labels > 0.5, n / (2 * pos), n / (2 * neg))
    return F.binary_cross_entropy_with_logits(logits, labels, weight=weight)


def average_precision(scores: np.ndarray, labels: np.ndarray) -> float | None:
    """Area under the step precision-recall curve, sum_k (R_k - R_{k-1}) P_k over the distinct
    score thresholds (tied scores form one threshold). None without positives."""
    scores = np.asarray(scores, dtype=np.float64).ravel()
    labels = np.asarray(labels).ravel().astype(bool)
    n_pos = int(labels.sum())
    if n_pos == 0:
        return None
    order = np.argsort(-scores, kind="mergesort")
    s, y = scores[order], labels[order]
    tp = np.cumsum(y)
    fp = np.cumsum(~y)
    last = np.r_[np.flatnonzero(np.diff(s) != 0), len(s) - 1]
    tp, fp = tp[last], fp[last]
    precision = tp / (tp + fp)
    recall = tp / n_pos
    return float(np.sum(np.diff(np.r_[0.0, recall]) * precision))


def binary_metrics(prob: np.ndarray, labels: np.ndarray, threshold: float = 0.5) -> dict:
    """accuracy, precision, recall, ap, positive_rate (predicted) and label_positive_rate."""
    prob = np.asarray(prob, dtype=np.float64).ravel()
    y = np.asarray(labels).ravel() > 0.5
    pred = prob >= threshold
    tp = int((pred & y).sum())
    n_pred, n_pos = int(pred.sum()), int(y.sum())
    return {
        "accuracy": float((pred == y).mean()) if len(y) else None,
        "precision": tp / n_pred if n_pred else None,
        "recall": tp / n_pos if n_pos else None,
        "ap": average_precision(prob, y),
        "positive_rate": float(pred.mean()) if len(y) else None,
        "label_positive_rate": float(y.mean()) if len(y) else None,
    }
