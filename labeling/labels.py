"""What the trials decide: per-angle counts and the pair-level label rule (:func:`pair_labels`,
pooled over a pair's tried angles) and the label arrays of an object (:func:`aggregate`).
"""

from __future__ import annotations

import numpy as np

from labeling.planning import STRATUM_NONE, Plan
from labeling.trials import Results


def label_of(success, valid, threshold: float) -> np.ndarray:
    """The label rule on counts: success / valid as float32 >= threshold (False where no
    valid trial). :func:`pair_labels` and the sequential rule (:mod:`labeling.schedule`) both
    use it, so a settled label is exactly the label the counts give."""
    s, v = np.asarray(success, np.float64), np.asarray(valid, np.float64)
    q = np.where(v > 0, s / np.maximum(v, 1), np.nan).astype(np.float32)
    return np.nan_to_num(q, nan=-1.0) >= threshold


def _per_angle(plan: Plan, results: Results, shape: tuple[int, int]):
    N, A = shape
    K = plan.per_candidate
    valid = results.valid.reshape(-1, K).sum(axis=1)
    succ = results.success.reshape(-1, K).sum(axis=1)
    ran = results.ran.reshape(-1, K).sum(axis=1)
    trials = np.zeros((N, A), np.uint8)
    success = np.zeros((N, A), np.uint8)
    invalid = np.zeros((N, A), np.uint8)
    trials[plan.pair, plan.angle] = valid
    success[plan.pair, plan.angle] = succ
    invalid[plan.pair, plan.angle] = ran - valid  # trials run and invalid (skipped trials are not counted)
    return trials, success, invalid


def pair_labels(trials: np.ndarray, success: np.ndarray, threshold: float) -> dict:
    """Pair-level labels from per-angle counts (N,A).

    quality (N,) float32 = every success over every valid trial of the pair's tried angles
    (NaN where none): the chance that a collision-free approach of this pair holds, which is
    what a detector that picks the approach by collision alone gets; label = quality >=
    threshold. quality_best = the best angle's success fraction (the rule before: it labels a
    pair positive when one of its angles passed, and a max over noisy per-angle estimates is
    biased upward); angle_quality (N,A) float32 the per-angle fraction (NaN untried); the
    per-angle counts themselves are kept in the label file."""
    N, A = trials.shape
    frac = np.where(trials > 0, success / np.maximum(trials, 1), -1.0)
    best = frac.max(axis=1) if A else np.full(N, -1.0)
    tot = trials.sum(axis=1)
    quality = np.where(tot > 0, success.sum(axis=1) / np.maximum(tot, 1), np.nan).astype(np.float32)
    return {
        "quality": quality,
        "label": label_of(success.sum(axis=1), tot, threshold),
        "quality_best": np.where(best >= 0, best, np.nan).astype(np.float32),
        "angle_quality": np.where(frac >= 0, frac, np.nan).astype(np.float32),
        "tried": tot > 0,
    }


def aggregate(plan: Plan, results: Results, shape: tuple[int, int], threshold: float, alt: Results | None = None) -> dict:
    """Per-candidate counts scattered into the analysis grid and the per-pair labels.

    Returns trials, success, invalid (N,A) uint8; quality (N,) float32 = success fraction over
    all valid trials of the pair's tried angles (NaN where none); label (N,) bool = quality
    >= threshold (False where NaN); tried (N,) bool = the pair has at least one valid trial
    (exactly where quality is finite; a pair whose trials were all invalid shows only in
    ``invalid``); quality_best (N,), angle_quality (N,A) (:func:`pair_labels`); stratum (N,).
    With ``alt`` (the same trials under the other contact model): alt_trials, alt_success
    (N,A) uint8, alt_label (N,) bool and model_flip (N,) bool: tried under both and the
    labels differ; angle_flip (N,A) bool the same per candidate (pair, angle); audited (N,)
    bool: the pair ran at least one trial under the comparison model (the audit sample; the
    flip rate's denominator is the audited pairs tried under both)."""
    trials, success, invalid = _per_angle(plan, results, shape)
    out = {"trials": trials, "success": success, "invalid": invalid, **pair_labels(trials, success, threshold)}
    out["stratum"] = plan.stratum if plan.stratum is not None else np.full(shape[0], STRATUM_NONE, np.uint8)
    if alt is not None:
        at, asu, _ = _per_angle(plan, alt, shape)
        lab2 = pair_labels(at, asu, threshold)
        both = (trials > 0) & (at > 0)
        good = success >= threshold * np.maximum(trials, 1)
        good2 = asu >= threshold * np.maximum(at, 1)
        out.update(
            alt_trials=at,
            alt_success=asu,
            alt_label=lab2["label"],
            model_flip=out["tried"] & lab2["tried"] & (out["label"] != lab2["label"]),
            angle_flip=both & (good != good2),
        )
        ran2 = np.zeros(shape[0], bool)
        ran2[plan.pair[alt.ran.reshape(-1, plan.per_candidate).any(axis=1)]] = True
        out["audited"] = ran2
    return out
