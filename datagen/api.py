"""The Python API: the pipeline's datasets, detector and stages from one's own code.

``import datagen`` stays light: these are reached as ``datagen.load_dataset``, ``datagen.detect``,
``datagen.run`` and ``datagen.VolumePairDataset``, and import torch, h5py or a simulator only
when called.

* :func:`load_dataset` -> a ``torch.utils.data.Dataset`` of a scenes folder, split by scene
  exactly as ``stage=train`` splits it (``training.dataset.VolumePairDataset.from_folder``).
* :func:`detect` -> ranked grasps in the world frame from a TSDF volume (a
  :class:`datagen.tsdf.TSDFVolume`, or an (X, Y, Z) array with its grid) or from depth views
  fused first, with a trained checkpoint (default: the shipped CPN).
* :func:`run` -> one stage, as ``python -m datagen stage=NAME key=value ...`` runs it (the same
  checks, outputs, ``run.json`` and log file), returning its summary.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np


def load_dataset(folder: str | Path, split: str = "train", **kwargs: Any):
    """The scene shards of ``folder`` (an ``<out>/scenes/<set>`` folder) as a torch Dataset of
    one TSDF volume and a balanced draw of its labelled pairs per sample (see
    :class:`training.dataset.VolumePairDataset` for the sample's tensors). ``split``: ``train``,
    ``val``, ``test`` (the scenes ``stage=train`` holds out with the same seed and fractions) or
    ``all``. Keyword arguments: ``pairs_per_volume``, ``positive_fraction``, ``augment``, ``seed``,
    ``val_fraction``, ``test_fraction``, ``crop``, ``mismatch`` (defaults: ``train.*`` of the
    config)."""
    from training.dataset import VolumePairDataset

    return VolumePairDataset.from_folder(folder, split=split, **kwargs)


def __getattr__(name: str):
    if name == "VolumePairDataset":
        from training.dataset import VolumePairDataset

        return VolumePairDataset
    raise AttributeError(name)


def _is_views(x: Any) -> bool:
    return isinstance(x, (list, tuple)) and len(x) > 0 and all(isinstance(v, (list, tuple)) and len(v) == 3 for v in x)


def detect(
    tsdf_or_depth_views: Any,
    checkpoint: str | Path | None = None,
    *,
    origin: Sequence[float] | None = None,
    voxel_size_m: float | None = None,
    truncation_m: float | None = None,
    device: str = "cpu",
    overrides: Sequence[str] = (),
):
    """Grasps detected by a trained model, best first, in the world frame
    (:class:`training.detector.Grasps`: ``T_world_grasp`` (G, 4, 4), ``width_m`` (G,), ``score``
    (G,), the contacts ``p1``, ``p2`` (G, 3), with per-step ``stats`` and ``timings``).

    ``tsdf_or_depth_views``: a :class:`datagen.tsdf.TSDFVolume`; or an (X, Y, Z) TSDF array in
    truncation units with ``origin`` (3,) metres (the world position of voxel (0, 0, 0)'s corner),
    ``voxel_size_m`` and ``truncation_m``; or depth views ``[(depth (H, W) m, K (3, 3),
    T_world_camera (4, 4) OpenCV), ...]``, fused into the config's workspace (``volume.*``: the
    tray floor at z = 0) at the checkpoint's voxel size. ``checkpoint``: a ``train`` stage's
    ``best.pt`` of any model kind (default: the shipped CPN). ``overrides``: config overrides as
    on the command line (``eval.*``, ``gripper.*``, ``volume.*``), checked the same way. The
    volume's voxel size must be the checkpoint's (the networks are trained at one)."""
    from datagen.cli import compose
    from datagen.tsdf import TSDFVolume, volume_origin
    from training.checkpoint import load_checkpoint
    from training.kinds import get_kind
    from training.methods import default_checkpoint

    path = Path(checkpoint) if checkpoint is not None else default_checkpoint("cpn")
    if path is None:
        raise FileNotFoundError("checkpoint: no shipped CPN checkpoint in this installation; pass checkpoint=PATH")
    meta = load_checkpoint(path)
    trained = meta.get("volume") or {}
    cfg = compose(list(overrides))
    if trained.get("voxel_size_m") and not any(o.startswith("volume.voxel_size_m=") for o in overrides):
        cfg.volume.voxel_size_m = float(trained["voxel_size_m"])
        cfg.volume.truncation_m = float(trained.get("truncation_m", cfg.volume.truncation_m))

    if isinstance(tsdf_or_depth_views, TSDFVolume):
        volume = tsdf_or_depth_views
    elif _is_views(tsdf_or_depth_views):
        volume = TSDFVolume(
            volume_origin(cfg.volume),
            cfg.volume.voxel_size_m,
            cfg.volume.shape,
            cfg.volume.truncation_m,
            device=device,
            slab_voxels=cfg.volume.slab_voxels,
        )
        for depth, K, T_world_camera in tsdf_or_depth_views:
            volume.integrate(
                np.asarray(depth, dtype=np.float32), np.asarray(K, dtype=np.float64), np.asarray(T_world_camera, dtype=np.float64)
            )
    else:
        arr = np.asarray(tsdf_or_depth_views)
        if arr.ndim != 3 or origin is None or voxel_size_m is None or truncation_m is None:
            raise ValueError(
                "detect: pass a TSDFVolume, depth views [(depth, K, T_world_camera), ...], or an "
                "(X, Y, Z) TSDF array with origin=, voxel_size_m= and truncation_m="
            )
        volume = TSDFVolume.from_arrays(arr, origin, voxel_size_m, truncation_m)
    want = trained.get("voxel_size_m")
    if want and abs(volume.voxel_size_m - float(want)) > 1e-3 * float(want):
        raise ValueError(
            f"detect: the volume has {volume.voxel_size_m * 1000:.3f} mm voxels, the checkpoint {path} "
            f"was trained on {float(want) * 1000:.3f} mm ones"
        )
    detector = get_kind(str(meta.get("model", "cpn"))).detector(str(path), cfg, device)
    return detector.detect(volume)


def _override(key: str, value: Any) -> str:
    key = key.replace("__", ".")
    if isinstance(value, bool):
        v = "true" if value else "false"
    elif value is None:
        v = "null"
    elif isinstance(value, (list, tuple)):
        v = "[" + ",".join(_override("_", x).split("=", 1)[1] for x in value) + "]"
    else:
        v = str(value)
    return f"{key}={v}"


def overrides_of(stage: str, overrides: Sequence[str] = (), **kwargs: Any) -> list[str]:
    """The command line's overrides for :func:`run`'s arguments (``objects__count=2`` is
    ``objects.count=2``; ``objects="primitive"`` chooses a group's option)."""
    return [f"stage={stage}", *overrides, *(_override(k, v) for k, v in kwargs.items())]


def run(stage: str, overrides: Sequence[str] = (), **kwargs: Any):
    """Run one stage as the command line would; its :class:`datagen.runner.Summary` (``ok``,
    ``failed``, ``out_dir``, ``success``, ...). ``run("meshes", objects="primitive",
    objects__count=2, out="outputs")`` is ``python -m datagen stage=meshes objects=primitive
    objects.count=2 out=outputs``. A bad value raises ``datagen.UsageError`` (a ValueError) naming
    the key; missing inputs raise FileNotFoundError or ValueError, as the command line's one-line
    errors say."""
    from datagen import runinfo
    from datagen.cli import compose
    from datagen.stages import get_stage, run_stage_module

    args = overrides_of(stage, overrides, **kwargs)
    cfg = compose(args)
    module = get_stage(cfg.stage.name)
    with runinfo.invocation(args, args):
        return run_stage_module(module, cfg)
