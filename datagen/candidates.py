"""A shard scene's grasp candidates: its pairs at every physically tried approach angle.

The candidates of a scene are the (pair, approach angle) grasps of its shard's pairs: for pairs
from a label file (kinds 0-2) every physically tried angle, the label positive where the angle's
success fraction reaches ``label.quality_threshold`` and the hand is free of the whole scene
(``pairs/approach_free``), with the kind saying why a negative is one (1 failed in the trials, 2
good alone but colliding in the scene); for re-paired pairs (kind 3) one grasp, at the first
approach angle free in the scene (angle 0 when none is or the scene did not check negatives).
The per-angle physics comes from the label files: a scene pair is matched to its label-file row
by its contacts carried back into the object frame. One table for the scene export
(:mod:`datagen.exports.scenes`), the VGN grasps (:mod:`datagen.vgngrid`) and their trainer.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np

from datagen import geometry as geo
from datagen.formats import labels
from datagen.pairs import KIND_REPAIRED

MATCH_TOL_M = 1e-5


@lru_cache(maxsize=64)
def _labels(path: str) -> dict:

    return labels.read(path, ("p1", "p2", "approach_angles", "physics/trials", "physics/success")).arrays


def _match_rows(lab: dict, p1_obj: np.ndarray, p2_obj: np.ndarray) -> np.ndarray:
    """Label-file row of each pair (contacts in the object frame), -1 where none is within tolerance."""
    from scipy.spatial import cKDTree

    if len(p1_obj) == 0 or len(lab["p1"]) == 0:
        return np.full(len(p1_obj), -1, np.int64)
    tree = cKDTree(np.hstack([lab["p1"], lab["p2"]]).astype(np.float64))
    dist, idx = tree.query(np.hstack([p1_obj, p2_obj]), k=1)
    return np.where(dist <= MATCH_TOL_M, idx, -1)


def scene_candidates(g, labels_dir: Path, threshold: float) -> dict:
    """Candidates (world frame) of one scene group of a shard; see the module docstring.
    ``frames`` are this project's grasp frames (:func:`datagen.geometry.grasp_frames` of the
    label file, in the world), ordered by object like every other array."""

    ids = [s.decode() if isinstance(s, bytes) else str(s) for s in g["objects/id"][()]]
    T_wo = g["objects/T_world_object"][()].astype(np.float64)
    P1, P2 = g["pairs/p1"][()].astype(np.float64), g["pairs/p2"][()].astype(np.float64)
    obj = g["pairs/object"][()].astype(np.int64)
    kind = g["pairs/kind"][()].astype(np.int64)
    free = g["pairs/approach_free"][()].astype(bool)
    angles = g["pairs/approach_angles"][()].astype(np.float64)
    A = len(angles)
    parts: dict[str, list] = {k: [] for k in ("pair", "angle", "label", "kind", "quality", "p1o", "p2o")}
    for k in np.unique(obj):
        m = np.flatnonzero(obj == k)
        T_ow = geo.invert(T_wo[k])
        p1o, p2o = geo.transform_points(T_ow, P1[m]), geo.transform_points(T_ow, P2[m])
        rep = kind[m] == KIND_REPAIRED
        if (~rep).any():
            lab = _labels(str(Path(labels_dir) / f"{ids[k]}.h5"))
            if len(lab["approach_angles"]) != A or not np.allclose(lab["approach_angles"], angles, atol=1e-6):
                raise ValueError(f"{ids[k]}: the label file's approach angles differ from the scene's")
            sel = m[~rep]
            rows = _match_rows(lab, p1o[~rep], p2o[~rep])
            if (rows < 0).any():
                raise ValueError(
                    f"{ids[k]}: {int((rows < 0).sum())} scene pair(s) have no row in its label file; "
                    "the labels changed after the scenes were made"
                )
            trials = lab["physics/trials"][rows].astype(np.int64)
            success = lab["physics/success"][rows].astype(np.int64)
            tried = trials > 0
            frac = np.where(tried, success / np.maximum(trials, 1), 0.0)
            good = tried & (frac >= threshold)
            pi, ai = np.nonzero(tried)
            pos = good[pi, ai] & free[sel[pi], ai]
            parts["pair"].append(sel[pi])
            parts["angle"].append(ai)
            parts["label"].append(pos)
            parts["kind"].append(np.where(pos, 0, np.where(good[pi, ai], 2, 1)))
            parts["quality"].append(frac[pi, ai])
            parts["p1o"].append(lab["p1"][rows][pi].astype(np.float64))
            parts["p2o"].append(lab["p2"][rows][pi].astype(np.float64))
        if rep.any():
            sel = m[rep]
            first_free = np.where(free[sel].any(axis=1), np.argmax(free[sel], axis=1), 0)
            parts["pair"].append(sel)
            parts["angle"].append(first_free)
            parts["label"].append(np.zeros(len(sel), bool))
            parts["kind"].append(np.full(len(sel), KIND_REPAIRED))
            parts["quality"].append(np.zeros(len(sel)))
            parts["p1o"].append(p1o[rep])
            parts["p2o"].append(p2o[rep])
    cat = {k: (np.concatenate(v) if v else np.zeros((0, 3) if k in ("p1o", "p2o") else 0)) for k, v in parts.items()}
    pair, ang = cat["pair"].astype(np.int64), cat["angle"].astype(np.int64)
    C = len(pair)
    if C and A:
        # frames of each distinct pair at every angle, then one per candidate (memory ~ pairs x angles)
        upair, first, inv = np.unique(pair, return_index=True, return_inverse=True)
        T_og = geo.grasp_frames(cat["p1o"][first], cat["p2o"][first], angles)[inv.reshape(-1), ang]
        frames = T_wo[obj[pair]] @ T_og
    else:
        frames = np.zeros((0, 4, 4))
    order = np.argsort(obj[pair], kind="stable")
    contacts = np.stack([P1[pair], P2[pair]], axis=1)
    return {
        "frames": frames[order],
        "contacts": contacts[order],
        "labels": cat["label"][order].astype(np.uint8),
        "kind": cat["kind"][order].astype(np.uint8),
        "quality": cat["quality"][order].astype(np.float32),
        "width": np.linalg.norm(contacts[:, 1] - contacts[:, 0], axis=1)[order].astype(np.float32),
        "object": obj[pair][order].astype(np.int16),
        "pair": pair[order].astype(np.int32),
        "angle": ang[order].astype(np.int16),
    }
