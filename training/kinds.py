"""The model kinds one trainer loop and one checkpoint format serve: ``train.model=cpn|vgn|vpn``.

A :class:`~training.kind.ModelKind` says how to make the kind's hyper-parameters from the config
and the shard index (stored in the checkpoint as ``model_params``), build the module from them,
make its dataset over the shard volumes, batch it, compute its loss with per-sample outputs for
the metrics, and build its detector from a checkpoint for ``stage=eval``. Each kind lives in its
own module (:mod:`training.cpnkind`, :mod:`training.vgn`, :mod:`training.vpn`, each a ``KIND``);
this registry imports them at its top and owns loading a checkpoint of any kind
(:func:`load_model`). Nothing a kind imports points back here. The trainer
(:mod:`training.trainer`) goes through :func:`get_kind` only; a checkpoint records its kind under
``model`` (absent: ``cpn``, the only kind older checkpoints hold).
"""

from __future__ import annotations

import torch

from training import cpnkind, vgn, vpn
from training.checkpoint import kind_of, load_checkpoint, model_from
from training.kind import ModelKind

REGISTRY: dict[str, ModelKind] = {k.name: k for k in (cpnkind.KIND, vgn.KIND, vpn.KIND)}


def get_kind(name: str) -> ModelKind:
    """The registered kind ``name``; one-line error naming ``train.model`` and the choices."""
    if name not in REGISTRY:
        raise ValueError(f"train.model: unknown model kind {name!r}; choose from {sorted(REGISTRY)}")
    return REGISTRY[name]


def load_model(path, device="cpu"):
    """``(model, meta)``: the model of a checkpoint, of its kind (``meta["model"]``), in eval mode
    on ``device`` (``meta``: :func:`training.checkpoint.model_from`). The CPN's input convention is
    documented in :mod:`training.cpn` (``model.pair_scorer`` takes world points), the VGN's in
    :mod:`training.vgn`."""
    ckpt = load_checkpoint(path, map_location=torch.device(device))
    name = kind_of(ckpt)
    try:
        kind = get_kind(name)
    except ValueError:
        raise ValueError(f"{path}: checkpoint of model kind {name!r}, which this code does not know") from None
    return model_from(ckpt, path, kind.build, device)
