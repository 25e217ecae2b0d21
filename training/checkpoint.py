"""Model checkpoints (every kind of :mod:`training.kinds`): ``torch.save`` of plain tensors and
dicts, loaded with ``weights_only=True``.

A checkpoint is a dict (the format name stays ``cpn-checkpoint`` for every kind, so readers of
older files keep working):

* ``format`` ``"cpn-checkpoint"``, ``format_version`` (int), ``schema_version`` (the scene shard
  schema it was trained on), ``created`` (UTC ISO 8601), ``torch_version``;
* ``epoch`` (int): epochs completed; ``model`` (str): the kind (``cpn``, ``vgn``, ``vpn``;
  absent in older checkpoints, which are all ``cpn``); ``model_params``: the kind's
  hyper-parameters as a dict (:class:`training.cpn.CPNParams`, :class:`training.vgn.VGNParams`);
  ``model_state``: the state dict;
* ``optimizer_state`` and ``scaler_state`` (absent in a weights-only checkpoint such as ``best.pt``);
* ``config`` (the resolved config dict) and ``config_hash``; ``volume``: ``shape`` (X, Y, Z),
  ``voxel_size_m``, ``truncation_m`` of the training volumes; ``data``: shards and scene split;
* ``history``: the per-epoch metrics (as in ``metrics.jsonl``); ``best``: epoch and metric of the
  best validation epoch so far;
* ``partial`` (only in ``partial.pt``, an epoch in progress): the batches done and what they
  accumulated (losses, scores, labels, kinds), their seconds and torch's random state after them
  (``training.trainer``).
"""

from __future__ import annotations

import datetime as _dt
from collections.abc import Callable
from pathlib import Path

import torch

from datagen.fileio import atomic_output

FORMAT = "cpn-checkpoint"
FORMAT_VERSION = 1


def save_checkpoint(path, payload: dict) -> Path:
    """Write ``payload`` (plain types and tensors) atomically to ``path``."""
    payload = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "torch_version": str(torch.__version__),
        **payload,
    }
    with atomic_output(path) as tmp:
        torch.save(payload, tmp)
    return Path(path)


def _load_reason(e: Exception) -> str:
    """One line of why ``torch.load(weights_only=True)`` refused a file: the global it would have
    had to import (a pickle that runs code asks for one), else the error's first line. (Torch's
    own message goes on for lines and suggests ``weights_only=False``, which would run the code.)"""
    lines = [line.strip() for line in str(e).splitlines() if line.strip()]
    for line in lines:
        if "GLOBAL" in line:
            return line[:200]
    return (lines[0] if lines else type(e).__name__)[:200]


def load_checkpoint(path, map_location="cpu") -> dict:
    """The checkpoint dict; refuses files that are not CPN checkpoints of a known version."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # noqa: BLE001 - a clear message for any unreadable file
        raise ValueError(
            f"checkpoint {path} cannot be read as a weights-only torch file ({_load_reason(e)}); "
            f"a file that needs more than tensors and plain types is never loaded"
        ) from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise ValueError(f"{path} is not a CPN checkpoint (no format={FORMAT!r})")
    if int(ckpt.get("format_version", -1)) != FORMAT_VERSION:
        raise ValueError(
            f"{path}: checkpoint format_version {ckpt.get('format_version')} is not supported "
            f"(this reader knows {FORMAT_VERSION})"
        )
    return ckpt


def model_from(ckpt: dict, path, build: Callable[[dict, str], torch.nn.Module], device="cpu"):
    """``(model, meta)`` of a checkpoint dict read from ``path``: the module ``build(model_params,
    device)`` with the checkpoint's weights, in eval mode on ``device``.

    ``meta`` is the checkpoint without the tensors: ``model``, ``epoch``, ``model_params``, ``volume``
    (``shape``, ``voxel_size_m``, ``truncation_m`` of the training volumes: apply the model to
    volumes of the same voxel size), ``config``, ``history``, ``best``, ``schema_version``, ...
    Which ``build`` a checkpoint needs is its kind's (:func:`training.kinds.load_model` looks it up
    by ``model``); a kind's own detector passes its own (:func:`load_kind_model`)."""
    device = torch.device(device)
    model = build(ckpt["model_params"], str(device))
    model.load_state_dict(ckpt["model_state"])
    model.eval()
    meta = {k: v for k, v in ckpt.items() if k not in ("model_state", "optimizer_state", "scaler_state")}
    meta["model"] = kind_of(ckpt)
    meta["path"] = str(path)
    return model, meta


def kind_of(ckpt: dict) -> str:
    """The model kind a checkpoint holds (``model``; absent in older files, which are all CPNs)."""
    return str(ckpt.get("model", "cpn"))


def load_kind_model(path, kind: str, build: Callable[[dict, str], torch.nn.Module], device="cpu"):
    """``(model, meta)`` of a checkpoint that must hold a model of kind ``kind`` (one-line error
    naming the kind found otherwise), built by that kind's ``build``: see :func:`model_from`."""
    ckpt = load_checkpoint(path, map_location=torch.device(device))
    if kind_of(ckpt) != kind:
        raise ValueError(f"checkpoint {path} holds a {kind_of(ckpt)!r} model, not a {kind.upper()} (model: {kind!r})")
    return model_from(ckpt, path, build, device)


def checkpoint_gripper(ckpt: dict) -> str:
    """The gripper a checkpoint was trained for: its config's gripper (a file gripper's
    ``export_name``), the Franka for a checkpoint without one."""
    g = (ckpt.get("config") or {}).get("gripper") or {}
    name = str(g.get("name", "franka"))
    return str(g.get("export_name") or name) if name == "file" else name


def refuse_other_gripper_checkpoints(checkpoints: dict, gripper_name: str) -> None:
    """A ValueError (one line) when a checkpoint of ``{method: path}`` was trained for another
    gripper than ``gripper_name``: a network trained on one gripper's labels predicts its grasps."""
    for method, path in checkpoints.items():
        if path is None:
            continue
        trained = checkpoint_gripper(load_checkpoint(path))
        if trained != gripper_name:
            raise ValueError(
                f"{method} checkpoint {path} was trained for gripper {trained!r}, this run's gripper is "
                f"{gripper_name!r}: train one on {gripper_name} data (stage=train) or choose gripper={trained}"
            )
