"""The CPN as a model kind (``train.model=cpn``, :data:`KIND`): its hyper-parameters from
``train.*`` and the training volumes, the module (:mod:`training.cpn`), its pair dataset, loss,
detector and the test split's scores. Registered by :mod:`training.kinds`.
"""

from __future__ import annotations

import torch

from training.classification import score_volumes
from training.cpn import CPNParams, build_from_params
from training.dataset import VolumePairDataset
from training.detector import CPNScorer, PairDetector
from training.kind import ModelKind
from training.metrics import bce_loss

NAME = "cpn"


def model_params(tcfg, voxel_size_m: float, max_opening_m: float = 0.08) -> CPNParams:
    """CPN hyper-parameters from the train config and the training volumes' voxel size."""
    return CPNParams(
        channels=tcfg.resolved_channels(),
        feature_scales=tcfg.feature_scales,
        head_hidden=list(tcfg.head_hidden),
        pair_geometry=tcfg.pair_geometry,
        voxel_size_m=float(voxel_size_m),
        width_scale_m=float(max_opening_m),
    )


def params(cfg, index) -> dict:
    return model_params(cfg.train, index.voxel_size_m, cfg.gripper.max_opening_m).to_dict()


def dataset(cfg, index, records, augment: bool, seed: int, stream: int):
    t = cfg.train
    return VolumePairDataset(
        index, records, t.pairs_per_volume, t.positive_fraction, augment, seed, stream, crop=list(t.crop_voxels) or None
    )


def loss(model, b: dict) -> tuple:
    logits = model(b["tsdf"], b["w1"], b["w2"])
    weighted = bool(getattr(model, "train_options", {}).get("class_weighted", False))
    value = bce_loss(logits.float(), b["label"], weighted)
    return (
        value,
        torch.sigmoid(logits.detach().float()).cpu().numpy().ravel(),
        b["label"].cpu().numpy().ravel(),
        b["kind"].cpu().numpy().ravel(),
    )


def detector(path, cfg, device="cpu"):
    return PairDetector(CPNScorer(path, device, min_score=cfg.eval.cpn_min_score), cfg.gripper.model(), cfg.eval)


def natural_scores(model, cfg, index, records, device="cpu") -> tuple:
    prob, label, kind, _ = score_volumes(model, index, records, device)
    return prob, label, kind


KIND = ModelKind(NAME, params, build_from_params, dataset, None, loss, detector, natural_scores)
