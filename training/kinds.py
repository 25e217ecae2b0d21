"""The model kinds one trainer loop and one checkpoint format serve: ``train.model=cpn|vgn|vpn``.

A :class:`ModelKind` says how to make the kind's hyper-parameters from the config and the shard
index (stored in the checkpoint as ``model_params``), build the module from them, make its
dataset over the shard volumes, batch it, compute its loss with per-sample outputs for the
metrics, and build its detector from a checkpoint for ``stage=eval``. The trainer
(:mod:`training.trainer`) and :func:`training.checkpoint.load_model` go through
:func:`get_kind` only; a checkpoint records its kind under ``model`` (absent: ``cpn``, the
only kind older checkpoints hold).

The trainer sets ``model.train_options`` (a dict of ``train.*`` flags a loss may read:
``class_weighted``) before the loop; a loss runs under the trainer's autocast on CUDA.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import torch


@dataclass(frozen=True)
class ModelKind:
    name: str                                   # "cpn" | "vgn" | "vpn"
    params: Callable[[Any, Any], dict]          # (cfg, shard_index) -> JSON-able model params stored in the checkpoint
    build: Callable[[dict, str], torch.nn.Module]   # (params, device) -> module
    dataset: Callable[..., torch.utils.data.Dataset]  # (cfg, index, records, augment, seed, stream) -> dataset
    collate: Callable[[list], dict] | None      # None = torch default collate
    loss: Callable[[torch.nn.Module, dict], tuple]  # (model, batch on device) -> (loss, scores, labels, kinds) numpy (N,)
    detector: Callable[[str, Any, str], Any]    # (checkpoint path, cfg, device) -> object with .name and .detect(volume)
    # (model, cfg, index, records, device) -> (prob, label, kind) of every labelled item the volumes
    # observe, once (the natural prevalence of the trainer's test split); None: no test figures
    score_volumes: Callable[..., tuple] | None = None


# ------------------------------------------------------------------------------ CPN
def _cpn_params(cfg, index) -> dict:
    from training.trainer import model_params

    return model_params(cfg.train, index.voxel_size_m, cfg.gripper.max_opening_m).to_dict()


def _cpn_build(params: dict, device="cpu") -> torch.nn.Module:
    from training.cpn import CPNParams, build_model

    return build_model(CPNParams.from_dict(params), device)


def _cpn_dataset(cfg, index, records, augment: bool, seed: int, stream: int):
    from training.dataset import VolumePairDataset

    t = cfg.train
    return VolumePairDataset(index, records, t.pairs_per_volume, t.positive_fraction, augment, seed, stream,
                             crop=list(t.crop_voxels) or None)


def _cpn_loss(model, b: dict) -> tuple:
    from training.trainer import bce_loss

    logits = model(b["tsdf"], b["w1"], b["w2"])
    weighted = bool(getattr(model, "train_options", {}).get("class_weighted", False))
    loss = bce_loss(logits.float(), b["label"], weighted)
    return (loss, torch.sigmoid(logits.detach().float()).cpu().numpy().ravel(), b["label"].cpu().numpy().ravel(),
            b["kind"].cpu().numpy().ravel())


def _cpn_detector(path, cfg, device="cpu"):
    from training.detector import CPNScorer, PairDetector

    return PairDetector(CPNScorer(path, device, min_score=cfg.eval.cpn_min_score), cfg.gripper.model(), cfg.eval)


def _cpn_score_volumes(model, cfg, index, records, device="cpu") -> tuple:
    from training.classification import score_volumes

    prob, label, kind, _ = score_volumes(model, index, records, device)
    return prob, label, kind


# ------------------------------------------------------------------------------ VGN
def _vgn(attr: str) -> Callable:
    def call(*args, **kwargs):
        from training import vgn

        return getattr(vgn, attr)(*args, **kwargs)
    call.__name__ = attr
    return call


# ------------------------------------------------------------------------------ VPN
def _vpn_kind() -> ModelKind | None:
    """The VPN's kind from :mod:`training.vpn` (its ``KIND``), when that module exists; it is
    registered on the first :func:`get_kind` (the VPN module imports this one for ModelKind)."""
    import importlib

    try:
        vpn = importlib.import_module("training.vpn")
    except ModuleNotFoundError as e:
        if e.name != "training.vpn":      # the module exists but an import inside it failed
            raise
        return None
    return getattr(vpn, "KIND", None)


REGISTRY: dict[str, ModelKind] = {
    "cpn": ModelKind("cpn", _cpn_params, _cpn_build, _cpn_dataset, None, _cpn_loss, _cpn_detector,
                     _cpn_score_volumes),
    "vgn": ModelKind("vgn", _vgn("kind_params"), _vgn("kind_build"), _vgn("kind_dataset"), None, _vgn("vgn_loss"),
                     _vgn("kind_detector"), _vgn("score_volumes")),
}


def get_kind(name: str) -> ModelKind:
    """The registered kind ``name``; one-line error naming ``train.model`` and the choices."""
    if "vpn" not in REGISTRY:
        kind = _vpn_kind()
        if kind is not None:
            REGISTRY["vpn"] = kind
    if name not in REGISTRY:
        raise ValueError(f"train.model: unknown model kind {name!r}; choose from {sorted(REGISTRY)}")
    return REGISTRY[name]
