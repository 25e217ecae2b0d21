"""One training loop for every model kind (``train.model``: :mod:`training.kinds`): the kind's
loss, Adam with a per-epoch schedule, AMP on CUDA, checkpoints, resume.

Outputs in the run folder ``<out>/train/<train.name>/`` (see docs/dataset-format.md, section
train): ``checkpoints/last.pt`` (every epoch, full state for resuming), ``checkpoints/epoch-NNNN.pt``
(every ``checkpoint_every`` epochs, the newest ``keep_checkpoints`` kept), ``checkpoints/best.pt``
(weights only, best validation AP), ``metrics.jsonl`` (one line per epoch), ``learning_curve.png``
and ``data.json`` (the shards, their checksums and the scene split).
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import torch

from datagen import logs
from datagen.fileio import atomic_output, copy_atomic, save_figure, sha256_file, write_json_atomic
from datagen.progress import progress
from datagen.runtime import cpu_threads, resolve_device
from datagen.schema import SCHEMA_VERSION
from datagen.shards import checked_shards
from training import tensorboard
from training.checkpoint import load_checkpoint, save_checkpoint
from training.checkpointreport import test_split_report
from training.classification import natural_metrics, score_volumes
from training.cpn import count_parameters
from training.dataset import (
    _STREAM_TRAIN,
    _STREAM_VAL,
    find_shards,
    first_scenes,
    index_shards,
    make_loader,
    split_train_val_test,
)
from training.kinds import get_kind
from training.metrics import binary_metrics

LOG = logs.get(__name__)  # the default of the ``log`` arguments below


# ------------------------------------------------------------------------------ pure pieces
def lr_at(epoch: int, tcfg) -> float:
    """Learning rate of epoch ``epoch`` (0-based): cosine from lr to lr * lr_final_fraction over the
    run, step (x 0.1 every ``step_epochs``, default a third of the run) or constant."""
    if tcfg.schedule == "constant" or tcfg.epochs <= 1:
        return float(tcfg.lr)
    if tcfg.schedule == "step":
        every = tcfg.step_epochs or max(1, math.ceil(tcfg.epochs / 3))
        return float(tcfg.lr * 0.1 ** (epoch // every))
    lo = tcfg.lr * tcfg.lr_final_fraction
    return float(lo + (tcfg.lr - lo) * 0.5 * (1 + math.cos(math.pi * epoch / (tcfg.epochs - 1))))


def plot_learning_curve(history: list, path) -> None:
    """Loss, validation AP/accuracy and learning rate against the epoch, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [h["epoch"] for h in history]

    def col(k):
        return [np.nan if h.get(k) is None else h[k] for h in history]

    fig, ax = plt.subplots(1, 3, figsize=(13, 3.8))
    ax[0].plot(ep, col("train_loss"), "o-", label="train")
    ax[0].plot(ep, col("val_loss"), "s-", label="validation")
    ax[0].set(xlabel="epoch", ylabel="BCE loss", title="loss")
    ax[1].plot(ep, col("val_ap"), "s-", label="val AP (balanced)")
    ax[1].plot(ep, col("val_accuracy"), "^-", label="val accuracy (balanced)")
    ax[1].plot(ep, col("val_natural_ap"), "s:", label="val AP (natural prevalence)")
    ax[1].plot(ep, col("train_accuracy"), "o--", label="train accuracy")
    ax[1].set(xlabel="epoch", ylim=(0, 1.02), title="pair classification")
    ax[2].plot(ep, col("lr"), "o-")
    ax[2].set(xlabel="epoch", ylabel="learning rate", title="schedule")
    for a in ax[:2]:
        a.legend(loc="best", fontsize=8)
    from matplotlib.ticker import MaxNLocator

    for a in ax:
        a.grid(alpha=0.3)
        a.xaxis.set_major_locator(MaxNLocator(integer=True))
    fig.tight_layout()
    save_figure(fig, path, dpi=100)


# ------------------------------------------------------------------------------ the loop
class RunPaths:
    def __init__(self, out_dir):
        self.root = Path(out_dir)
        self.checkpoints = self.root / "checkpoints"
        self.last = self.checkpoints / "last.pt"
        self.partial = self.checkpoints / "partial.pt"  # the epoch in progress (train.save_minutes)
        self.best = self.checkpoints / "best.pt"
        self.metrics = self.root / "metrics.jsonl"
        self.curve = self.root / "learning_curve.png"
        self.data = self.root / "data.json"
        self.test = self.root / "test_metrics.json"

    def epoch(self, e: int) -> Path:
        return self.checkpoints / f"epoch-{e:04d}.pt"


def _to(batch: dict, device) -> dict:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


def _run_batches(
    model, loader, device, use_amp, loss_fn, optimizer=None, scaler=None, bar=None, done=None, save=None, save_s=0.0
):
    """One pass; trains when ``optimizer`` is given. ``loss_fn(model, batch) -> (loss, scores,
    labels, kinds)`` (:class:`training.kind.ModelKind`). Returns (mean loss over samples,
    scores, labels, kinds, wait s).

    ``done``: the accumulators of a pass interrupted part way (:func:`_partial_accumulators`),
    continued by this one (the loader then yields the batches after those); ``save(acc)`` is
    called with the accumulators after a batch whenever ``save_s`` seconds have passed since
    the pass began or last saved."""
    acc = done or {"losses": [], "probs": [], "labels": [], "kinds": [], "wait": 0.0, "batches": 0}
    losses, probs, labels, kinds = acc["losses"], acc["probs"], acc["labels"], acc["kinds"]
    wait = float(acc["wait"])
    tick = saved = time.perf_counter()
    for batch in loader:
        wait += time.perf_counter() - tick
        b = _to(batch, device)
        with torch.autocast(device_type=device.type, dtype=torch.float16, enabled=use_amp):
            if optimizer is None:
                with torch.no_grad():
                    loss, p, y, k = loss_fn(model, b)
            else:
                loss, p, y, k = loss_fn(model, b)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"training loss is {loss.item()}; lower train.lr or check the data")
        if optimizer is not None:
            optimizer.zero_grad(set_to_none=True)
            scaler.scale(loss).backward()
            scaler.step(optimizer)
            scaler.update()
        n = len(y)
        losses.append((loss.item(), n))
        probs.append(np.asarray(p, dtype=np.float32).ravel())
        labels.append(np.asarray(y).ravel())
        kinds.append(np.asarray(k).ravel())
        acc["batches"] += 1
        if bar is not None:
            bar.update(1)
            bar.set_postfix_str(f"loss={loss.item():.3f}")
        if save is not None and save_s > 0 and time.perf_counter() - saved >= save_s:
            acc["wait"] = wait
            save(acc)
            saved = time.perf_counter()
        tick = time.perf_counter()
    if not losses:
        return None, np.zeros(0), np.zeros(0), np.zeros(0, np.int64), wait
    total = max(sum(n for _, n in losses), 1)
    return (sum(l * n for l, n in losses) / total, np.concatenate(probs), np.concatenate(labels), np.concatenate(kinds), wait)


def _partial_payload(acc: dict, batch_volumes: int, train_seconds: float) -> dict:
    """The accumulators of an epoch in progress as plain tensors (a weights-only checkpoint):
    the batches done, their losses and scores, and torch's random state after them."""

    def cat(parts, dtype):
        return torch.from_numpy(np.concatenate(parts).astype(dtype)) if parts else torch.zeros(0)

    return {
        "batches": int(acc["batches"]),
        "batch_volumes": int(batch_volumes),
        "losses": torch.tensor(acc["losses"], dtype=torch.float64).reshape(-1, 2),
        "probs": cat(acc["probs"], np.float32),
        "labels": cat(acc["labels"], np.float32),
        "kinds": cat(acc["kinds"], np.int64),
        "wait": float(acc["wait"]),
        "train_seconds": float(train_seconds),
        "torch_rng": torch.get_rng_state(),
    }


def _partial_accumulators(part: dict) -> dict:
    """:func:`_run_batches`' accumulators back from :func:`_partial_payload`."""
    return {
        "losses": [(float(l), int(n)) for l, n in part["losses"].tolist()],
        "probs": [part["probs"].numpy()] if len(part["probs"]) else [],
        "labels": [part["labels"].numpy()] if len(part["labels"]) else [],
        "kinds": [part["kinds"].numpy()] if len(part["kinds"]) else [],
        "wait": float(part["wait"]),
        "batches": int(part["batches"]),
    }


def _usable_partial(path: Path, epoch: int, kind_name: str, params: dict, batch_volumes: int, log) -> dict | None:
    """The epoch in progress saved at ``path`` when it continues this run (the epoch after the
    last finished one, the same model and batch size), else None (a stale file is removed)."""
    if not path.is_file():
        return None
    try:
        ckpt = load_checkpoint(path)
    except ValueError as e:
        log(f"[train] {path} cannot be read ({e}); the epoch starts again")
        path.unlink()
        return None
    part = ckpt.get("partial") or {}
    why = None
    if ckpt.get("model", "cpn") != kind_name or ckpt.get("model_params") != params:
        why = "another model"
    elif int(ckpt.get("epoch", -1)) != epoch:
        why = f"epoch {int(ckpt.get('epoch', -1)) + 1}, the run is at epoch {epoch + 1}"
    elif int(part.get("batch_volumes", -1)) != int(batch_volumes):
        why = f"batches of {part.get('batch_volumes')} volumes, train.batch_volumes is {batch_volumes}"
    if why:
        log(f"[train] {path} holds {why}: not resumed from, removed")
        path.unlink()
        return None
    return ckpt


def _clean_run(paths: RunPaths) -> None:
    """train.resume=false: drop the previous run's checkpoints and metrics in this run folder."""
    if paths.checkpoints.is_dir():
        for p in paths.checkpoints.glob("*.pt"):
            p.unlink()
    for p in (paths.metrics, paths.curve, paths.test):
        if p.exists():
            p.unlink()


def describe_data(index, data_dir, train_keys, val_keys, train_records, val_records) -> dict:
    shards = []
    for info, path in zip(index.shard_info, index.shards, strict=False):
        shards.append({**info, "sha256": sha256_file(path)})
    return {
        "data_dir": str(data_dir),
        "shards": shards,
        "shape": list(index.shape),
        "voxel_size_m": index.voxel_size_m,
        "truncation_m": index.truncation_m,
        "train_scenes": list(train_keys),
        "val_scenes": list(val_keys),
        "train_volumes": len(train_records),
        "val_volumes": len(val_records),
        "train_positive_pairs": int(sum(r.positives for r in train_records)),
        "train_negative_pairs": int(sum(r.negatives for r in train_records)),
        "empty_volumes": index.empty_volumes,
    }


def check_same_data(recorded: Path, data: dict) -> None:
    """Refuse to resume a run on other data than it began with: the shards (by name and sha256)
    and the scene split of this start against the run's ``data.json``. A folder that has grown
    since (more shards written into it) would otherwise change the split under a half-trained
    model without a word."""
    if not recorded.is_file():
        return
    before = json.loads(recorded.read_text())

    def shards(d):
        return {(e["name"], e.get("sha256")) for e in d.get("shards", [])}

    old, new = shards(before), shards(data)
    if old != new:
        added, gone = sorted(n for n, _ in new - old), sorted(n for n, _ in old - new)
        raise ValueError(
            f"train.resume: the data changed since this run began ({len(old)} shards then, {len(new)} now; "
            f"new or changed: {', '.join(added[:3]) or 'none'}{' ...' if len(added) > 3 else ''}; "
            f"gone or changed: {', '.join(gone[:3]) or 'none'}{' ...' if len(gone) > 3 else ''}): resume on the same "
            "shards (a folder holding only those), or use another train.name, or train.resume=false"
        )
    for split in ("train_scenes", "val_scenes", "test_scenes"):
        if split in before and list(before[split]) != list(data.get(split, [])):
            raise ValueError(
                f"train.resume: the {split.replace('_', ' ')} differ from this run's start ({len(before[split])} then, "
                f"{len(data.get(split, []))} now; train.val_fraction, train.test_fraction, train.max_scenes and seed "
                "must stay as they were): use another train.name, or train.resume=false"
            )


def train(cfg, data_dir, out_dir, log=LOG.info) -> dict:
    """Train (or resume) a model of kind ``train.model`` on the scene shards in ``data_dir``; outputs in ``out_dir``.

    Returns a summary dict: epochs_done, epochs_run, best (epoch, val_ap), last metrics row, paths."""
    t = cfg.train
    paths = RunPaths(out_dir)
    paths.checkpoints.mkdir(parents=True, exist_ok=True)
    device = torch.device(resolve_device(t.device, "train.device"))
    torch.set_num_threads(cpu_threads(t.threads))
    use_amp = bool(t.amp and device.type == "cuda")
    data_dir = Path(data_dir)

    shard_paths, entries = checked_shards(data_dir, cfg.data_mismatch, log)
    index = index_shards(shard_paths or find_shards(data_dir), entries, cfg.data_mismatch, log, gripper=cfg.gripper.model())
    train_keys, val_keys, test_keys = split_train_val_test(index.scene_keys, t.val_fraction, t.test_fraction, cfg.seed)
    train_keys = first_scenes(train_keys, t.max_scenes, cfg.seed)
    train_records, val_records = index.select(train_keys), index.select(val_keys)
    test_records = index.select(test_keys)
    if not train_records:
        raise ValueError(f"data: no training volume with observed pairs in {data_dir}")
    data = describe_data(index, data_dir, train_keys, val_keys, train_records, val_records)
    data.update(test_scenes=list(test_keys), test_volumes=len(test_records))
    if t.resume and (paths.last.is_file() or paths.partial.is_file()):
        check_same_data(paths.data, data)
    write_json_atomic(paths.data, data)
    if (data_dir / "index.json").is_file():
        copy_atomic(data_dir / "index.json", paths.root / "data_index.json")

    kind = get_kind(t.model)
    params = kind.params(cfg, index)
    torch.manual_seed(int(np.random.SeedSequence(int(cfg.seed), spawn_key=(7,)).generate_state(1)[0]))
    model = kind.build(params, device)
    model.train_options = {"class_weighted": bool(t.class_weighted)}
    optimizer = torch.optim.Adam(model.parameters(), lr=t.lr, weight_decay=t.weight_decay)
    scaler = torch.amp.GradScaler(device.type, enabled=use_amp)

    start, history, best = 0, [], {"epoch": None, "val_ap": None, "train_loss": None}
    if t.resume and paths.last.is_file():
        ckpt = load_checkpoint(paths.last, device)
        if ckpt.get("model", "cpn") != kind.name:
            raise ValueError(
                f"train.resume: {paths.last} holds a {ckpt.get('model', 'cpn')} model, the config asks "
                f"for train.model={kind.name}; use another train.name or train.resume=false"
            )
        if ckpt["model_params"] != params:
            raise ValueError(
                f"train.resume: {paths.last} holds a model with {ckpt['model_params']}, the config "
                f"asks for {params}; use another train.name or train.resume=false"
            )
        model.load_state_dict(ckpt["model_state"])
        optimizer.load_state_dict(ckpt["optimizer_state"])
        if ckpt.get("scaler_state"):
            scaler.load_state_dict(ckpt["scaler_state"])
        start, history, best = int(ckpt["epoch"]), list(ckpt["history"]), dict(ckpt["best"])
        log(f"[train] resuming {paths.root} after epoch {start}")
    elif not t.resume:
        _clean_run(paths)
    resumed = _usable_partial(paths.partial, start, kind.name, params, t.batch_volumes, log) if t.resume else None

    log(
        f"[train] {len(train_records)} training volumes ({len(train_keys)} scenes), {len(val_records)} "
        f"validation volumes ({len(val_keys)} scenes), grid {index.shape} at {index.voxel_size_m * 1000:.1f} mm; "
        f"{kind.name.upper()} {params.get('channels')}, {count_parameters(model) / 1e6:.2f} M parameters, on {device}"
    )

    pin = device.type == "cuda"
    train_ds = kind.dataset(cfg, index, train_records, t.augment, cfg.seed, _STREAM_TRAIN)
    val_ds = kind.dataset(cfg, index, val_records, False, cfg.seed, _STREAM_VAL)
    train_loader = make_loader(train_ds, t.batch_volumes, True, t.num_workers, cfg.seed, pin, collate=kind.collate)
    val_loader = (
        make_loader(val_ds, t.batch_volumes, False, t.num_workers, cfg.seed, pin, fixed_epoch=0, collate=kind.collate)
        if len(val_ds)
        else None
    )

    def payload(epoch, full=True):
        d = {
            "schema_version": SCHEMA_VERSION,
            "epoch": epoch,
            "model": kind.name,
            "model_params": params,
            "model_state": model.state_dict(),
            "config": cfg.to_dict(),
            "config_hash": cfg.hash("train"),
            "volume": {"shape": list(index.shape), "voxel_size_m": index.voxel_size_m, "truncation_m": index.truncation_m},
            "data": data,
            "history": history,
            "best": best,
        }
        if full:
            d["optimizer_state"] = optimizer.state_dict()
            d["scaler_state"] = scaler.state_dict() if use_amp else {}
        return d

    t_run = time.perf_counter()
    epochs_run = 0
    try:
        for epoch in range(start, t.epochs):
            if (
                t.stop_when_stalled
                and val_loader is not None
                and best["epoch"] is not None
                and epoch - best["epoch"] >= t.patience
            ):
                # checked before each epoch, so a run that has stopped stays stopped when run again
                log(
                    f"[train] stopping after epoch {epoch}: no better validation AP for {t.patience} epochs "
                    f"(train.patience; best epoch {best['epoch']}, AP {best['val_ap']:.4g})"
                )
                break
            lr = lr_at(epoch, t)
            for g in optimizer.param_groups:
                g["lr"] = lr
            t0 = time.perf_counter()
            done, before_s = None, 0.0
            if resumed is not None and epoch == start:
                # the epoch was saved part way: its model, optimiser and random state after the
                # batches done, the loader continuing with the batches after them
                model.load_state_dict(resumed["model_state"])
                optimizer.load_state_dict(resumed["optimizer_state"])
                if resumed.get("scaler_state"):
                    scaler.load_state_dict(resumed["scaler_state"])
                part = resumed["partial"]
                torch.set_rng_state(part["torch_rng"])
                done, before_s = _partial_accumulators(part), float(part["train_seconds"])
                log(f"[train] resuming epoch {epoch + 1} after batch {done['batches']} ({paths.partial})")
            resumed = None
            model.train()
            train_loader.sampler.set_epoch(epoch, skip=done["batches"] * t.batch_volumes if done else 0)
            bar = progress(
                total=len(train_loader) + (done["batches"] if done else 0),
                initial=done["batches"] if done else 0,
                desc=f"train {epoch + 1}/{t.epochs}",
                unit="batch",
                enabled=cfg.progress,
            )

            def save_partial(acc, epoch=epoch, t0=t0, before_s=before_s):
                save_checkpoint(
                    paths.partial,
                    {**payload(epoch), "partial": _partial_payload(acc, t.batch_volumes, before_s + time.perf_counter() - t0)},
                )

            tr_loss, tr_p, tr_y, _, wait = _run_batches(
                model, train_loader, device, use_amp, kind.loss, optimizer, scaler, bar, done, save_partial, 60.0 * t.save_minutes
            )
            bar.close()
            t_train = before_s + time.perf_counter() - t0
            row = {"epoch": epoch + 1, "lr": lr, "train_loss": tr_loss}
            trm = binary_metrics(tr_p, tr_y)
            row.update(train_accuracy=trm["accuracy"], train_ap=trm["ap"])
            t1 = time.perf_counter()
            if val_loader is not None:
                model.eval()
                va_loss, va_p, va_y, va_k, _ = _run_batches(model, val_loader, device, use_amp, kind.loss)
                row["val_loss"] = va_loss
                row.update({f"val_{k}": v for k, v in binary_metrics(va_p, va_y).items()})
                for k in np.unique(va_k):
                    sel = va_k == k
                    row[f"val_accuracy_kind_{int(k)}"] = float(((va_p[sel] >= 0.5) == (va_y[sel] > 0.5)).mean())
                # The balanced figures above select the model; beside them every observed pair of the
                # validation volumes once, at its natural prevalence (training.classification; the
                # CPN scores pairs, the other kinds their own grasp representations).
                if kind.name == "cpn":
                    nat_p, nat_y, nat_k, _ = score_volumes(model, index, val_records, device)
                    nat = natural_metrics(nat_p, nat_y, nat_k)
                    row.update(
                        val_natural_ap=nat["ap"],
                        val_natural_accuracy=nat["accuracy"]["rate"],
                        val_natural_prevalence=nat["prevalence"],
                    )
            row.update(
                train_seconds=round(t_train, 3),
                val_seconds=round(time.perf_counter() - t1, 3),
                seconds=round(time.perf_counter() - t0, 3),
                train_volumes_per_s=round(len(train_ds) / t_train, 4),
                data_wait_fraction=round(wait / t_train, 4),
            )
            history.append(row)
            score = row.get("val_ap")
            improved = (
                (best["val_ap"] is None or (score is not None and score > best["val_ap"]))
                if val_loader is not None
                else (best["train_loss"] is None or tr_loss < best["train_loss"])
            )
            if improved:
                best = {"epoch": epoch + 1, "val_ap": score, "train_loss": tr_loss}
            save_checkpoint(paths.last, payload(epoch + 1))
            paths.partial.unlink(missing_ok=True)  # the epoch is in last.pt now
            if (epoch + 1) % t.checkpoint_every == 0 or epoch + 1 == t.epochs:
                copy_atomic(paths.last, paths.epoch(epoch + 1))
                if t.keep_checkpoints:
                    for old in sorted(paths.checkpoints.glob("epoch-*.pt"))[: -t.keep_checkpoints]:
                        old.unlink()
            if improved:
                save_checkpoint(paths.best, payload(epoch + 1, full=False))
            _write_metrics(paths, history)
            epochs_run += 1
            log(
                f"[train] epoch {epoch + 1}/{t.epochs}: "
                + ", ".join(
                    f"{k}={v:.4g}"
                    for k, v in row.items()
                    if k in ("train_loss", "val_loss", "val_accuracy", "val_ap", "seconds") and v is not None
                )
            )
            if t.max_minutes and time.perf_counter() - t_run > 60 * t.max_minutes and epoch + 1 < t.epochs:
                log(f"[train] stopping after epoch {epoch + 1}: train.max_minutes={t.max_minutes} reached; run again to continue")
                break
    finally:
        for ds in (train_ds, val_ds):
            if hasattr(ds, "close"):
                ds.close()
    if history:
        _write_metrics(paths, history)
    test = None
    if test_records and kind.score_volumes is not None and (epochs_run or not paths.test.is_file()) and paths.best.is_file():
        # The reported figures: the selected checkpoint on scenes it was neither trained nor selected on.

        test = test_split_report(paths.best, index, test_records, device, cfg)
        write_json_atomic(paths.test, test)
        log(
            f"[train] test split ({len(test_keys)} scenes, {test['pairs']} pairs at prevalence "
            f"{test['prevalence']:.3f}): AP {test['ap']:.3f}, accuracy {test['accuracy']['rate']:.3f} -> {paths.test}"
        )
    return {
        "epochs_done": history[-1]["epoch"] if history else 0,
        "epochs_run": epochs_run,
        "best": best,
        "last": history[-1] if history else {},
        "device": str(device),
        "parameters": count_parameters(model),
        "train_volumes": len(train_records),
        "val_volumes": len(val_records),
        "test_volumes": len(test_records),
        "test": test,
        "checkpoint": str(paths.best if paths.best.exists() else paths.last),
        "seconds": time.perf_counter() - t_run,
    }


def _write_metrics(paths: RunPaths, history: list) -> None:
    with atomic_output(paths.metrics) as tmp:
        Path(tmp).write_text("".join(json.dumps(r) + "\n" for r in history))
    plot_learning_curve(history, paths.curve)
    tensorboard.write_history(paths.root, history)  # the same scalars for TensorBoard (when installed)
