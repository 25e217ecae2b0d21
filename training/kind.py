"""What a model kind is (:class:`ModelKind`): the one type every kind's module fills in and the
registry (:mod:`training.kinds`) gathers. It imports nothing of the project, so a kind's module
(:mod:`training.cpnkind`, :mod:`training.vgn`, :mod:`training.vpn`) imports it without pointing
back at the registry.

The trainer sets ``model.train_options`` (a dict of ``train.*`` flags a loss may read:
``class_weighted``) before the loop; a loss runs under the trainer's autocast on CUDA.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch


@dataclass(frozen=True)
class ModelKind:
    name: str  # "cpn" | "vgn" | "vpn"
    params: Callable[[Any, Any], dict]  # (cfg, shard_index) -> JSON-able model params stored in the checkpoint
    build: Callable[[dict, str], torch.nn.Module]  # (params, device) -> module
    dataset: Callable[..., torch.utils.data.Dataset]  # (cfg, index, records, augment, seed, stream) -> dataset
    collate: Callable[[list], dict] | None  # None = torch default collate
    loss: Callable[[torch.nn.Module, dict], tuple]  # (model, batch on device) -> (loss, scores, labels, kinds) numpy (N,)
    detector: Callable[[str, Any, str], Any]  # (checkpoint path, cfg, device) -> object with .name and .detect(volume)
    # (model, cfg, index, records, device) -> (prob, label, kind) of every labelled item the volumes
    # observe, once (the natural prevalence of the trainer's test split); None: no test figures
    score_volumes: Callable[..., tuple] | None = None
