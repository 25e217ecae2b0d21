"""stage=verify data=DIR: check a dataset folder (analysis, labels or scene shards) and report.

An export folder (stage=export) is handed to :mod:`datagen.exports.check`.

One unit per HDF5 file, run on the configured executor. Each file is checked for: a known
``schema_version`` and kind; every dataset's name, dtype and shape against the schema table
(:func:`datagen.formats.check_arrays`, per scene group in a shard); finite values in every floating-point dataset; consistent sizes
(pairs, angles, volumes); unit normals; ``success <= trials``; TSDF values within [-1, 1];
rigid object poses; for scene shards, a file's own count attributes (``num_scenes``,
``num_volumes``, ``pairs_by_kind``) against its data, and, when the folder has an
``index.json``, the sha256 checksum and counts recorded there (a folder of shards without one
is said in the summary; a file the index does not list is a problem). Reports go to ``<out>/verify/<parent>-<folder>/`` (e.g. ``scenes-demo``):
``report.json`` plus one JSON per file; the command exits 1 when any file has a problem.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from datagen import logs
from datagen.fileio import sha256_file, write_check_report, write_json_atomic
from datagen.paths import stage_dir
from datagen.runner import OutputLock, run_stage
from datagen.workunit import Unit

STAGE = "verify"  # feeds the unit seeds (datagen.workunit.seed_sequence): never renamed
log = logs.get(__name__)


class DatasetProblem(Exception):
    pass


def _walk(group):
    import h5py

    out = {}
    group.visititems(lambda name, obj: out.__setitem__(name, obj) if isinstance(obj, h5py.Dataset) else None)
    return out


# Datasets where NaN has a documented meaning: a pair's quality is NaN exactly when it was not
# tried physically (checked against `tried` below).
NAN_MEANS_UNTRIED = {"quality", "quality_best"}
# per (pair, angle): NaN exactly where that angle has no valid trial (checked against its counts)
NAN_MEANS_ANGLE_UNTRIED = {"physics/angle_quality": "physics/trials"}


def _check_finite(datasets: dict, problems: list) -> None:
    for name, ds in datasets.items():
        if name in NAN_MEANS_UNTRIED and "tried" in datasets:
            tried = datasets["tried"][()].astype(bool)
            finite = np.isfinite(ds[()])
            if (finite != tried).any():
                problems.append(f"{name}: {int((finite != tried).sum())} value(s) finite where not tried or NaN where tried")
            continue
        if name in NAN_MEANS_ANGLE_UNTRIED and NAN_MEANS_ANGLE_UNTRIED[name] in datasets:
            tried = datasets[NAN_MEANS_ANGLE_UNTRIED[name]][()] > 0
            finite = np.isfinite(ds[()])
            if finite.shape != tried.shape or (finite != tried).any():
                problems.append(f"{name}: finite where {NAN_MEANS_ANGLE_UNTRIED[name]} is 0 or NaN where it is not")
            continue
        if ds.dtype.kind == "f" and ds.size:
            data = ds[()]
            bad = ~np.isfinite(data)
            if bad.any():
                problems.append(f"{name}: {int(bad.sum())} non-finite value(s)")


def _check_pairs(ds: dict, problems: list, prefix: str = "") -> int:
    """Shared checks of a pair block (p1, p2, n1, n2 and per-pair arrays). Returns M."""
    need = [f"{prefix}{k}" for k in ("p1", "p2", "n1", "n2")]
    missing = [k for k in need if k not in ds]
    if missing:
        problems.append(f"missing datasets {missing}")
        return 0
    m = ds[need[0]].shape[0]
    for k in need:
        if ds[k].shape != (m, 3):
            problems.append(f"{k}: shape {ds[k].shape}, expected ({m}, 3)")
    for k in need[2:]:
        n = ds[k][()]
        if n.size and np.abs(np.linalg.norm(n, axis=-1) - 1).max() > 1e-3:
            problems.append(f"{k}: normals are not unit length")
    for name, d in ds.items():
        if name.startswith(prefix) and d.ndim >= 1 and name not in need and "/" not in name[len(prefix) :]:
            if name.endswith("approach_angles") or name.endswith("observed"):
                continue
            if d.shape[0] != m:
                problems.append(f"{name}: first dimension {d.shape[0]}, expected {m} pairs")
    return m


def schema_problems(f, kind: str, ds: dict) -> list[str]:
    """Shapes and dtypes against the schema table (:func:`datagen.formats.check_arrays`): the
    file's datasets, or for a shard each scene group's."""
    import h5py

    from datagen.formats import DatasetError, check_arrays

    if kind not in ("analysis", "labels", "scenes"):
        return []
    groups = {"schema": ds} if kind != "scenes" else {sid: _walk(g) for sid, g in f.items() if isinstance(g, h5py.Group)}
    problems = []
    for name, datasets in groups.items():
        try:
            check_arrays(kind, datasets, name)
        except DatasetError as e:
            problems.append(str(e))
    return problems


def check_object_file(f, ds: dict, problems: list) -> dict:
    n = _check_pairs(ds, problems)
    a = ds["approach_angles"].shape[0] if "approach_angles" in ds else 0
    if "collision_free" in ds and ds["collision_free"].shape != (n, a):
        problems.append(f"collision_free: shape {ds['collision_free'].shape}, expected ({n}, {a})")
    counts = {"pairs": n, "analytic_ok": int(ds["analytic_ok"][()].sum()) if "analytic_ok" in ds else 0}
    if "physics/trials" in ds:
        trials, success = ds["physics/trials"][()], ds["physics/success"][()]
        if trials.shape != (n, a) or success.shape != (n, a):
            problems.append(f"physics/trials {trials.shape} / success {success.shape}, expected ({n}, {a})")
        elif (success > trials).any():
            problems.append("physics/success exceeds physics/trials")
        counts["trials"] = int(trials.sum())
        counts["positives"] = int(ds["label"][()].sum()) if "label" in ds else 0
    return counts


def check_scene_file(f, problems: list) -> dict:
    import h5py

    counts = {"scenes": 0, "volumes": 0, "pairs": 0, "positives": 0}
    for sid, scene in f.items():
        if not isinstance(scene, h5py.Group):
            continue
        ds = _walk(scene)
        where = f"{sid}/"
        local: list = []
        m = _check_pairs(ds, local, prefix="pairs/")
        if "volume/tsdf" in ds:
            tsdf = ds["volume/tsdf"]
            v = tsdf.shape[0]
            data = tsdf[()].astype(np.float32)
            if np.isfinite(data).all() and (np.abs(data) > 1.0 + 1e-3).any():
                local.append("volume/tsdf: values outside [-1, 1]")
            if "pairs/observed" in ds and ds["pairs/observed"].shape != (v, m):
                local.append(f"pairs/observed: shape {ds['pairs/observed'].shape}, expected ({v}, {m})")
            counts["volumes"] += v
        else:
            local.append("missing volume/tsdf")
        if "objects/T_world_object" in ds:
            T = ds["objects/T_world_object"][()]
            R = T[:, :3, :3]
            if T.size and np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max() > 1e-4:
                local.append("objects/T_world_object: rotations are not orthonormal")
        if "pairs/label" in ds:
            counts["positives"] += int(ds["pairs/label"][()].sum())
        counts["scenes"] += 1
        counts["pairs"] += m
        problems.extend(where + p for p in local)
    return counts


def scene_count_problems(f, expected: dict | None, unlisted: bool) -> list:
    """A shard's counts against its own attributes (always) and its index.json entry (if any)."""
    from datagen.shards import count_disagreements, scene_counts

    actual = scene_counts(f)
    a = f.attrs
    own = {"scenes": a.get("num_scenes"), "volumes": a.get("num_volumes"), "pairs_by_kind": a.get("pairs_by_kind")}
    problems = count_disagreements(own, actual, "its attributes")
    if expected:
        problems += count_disagreements(expected, actual, "index.json")
    if unlisted:
        problems.append("not listed in index.json (a stray or stale file: readers ignore it)")
    return problems


def process(unit: Unit, cfg, rng) -> dict:
    import h5py

    from datagen.limits import InputTooLarge
    from datagen.schema import SchemaError, check_file

    path = Path(unit.payload["path"])
    problems: list[str] = []
    counts: dict = {"files": 1}
    expected = unit.payload.get("index_entry")
    if expected and expected.get("sha256"):
        digest = sha256_file(path)
        if digest != expected["sha256"]:
            problems.append(f"checksum mismatch: index.json has {expected['sha256'][:12]}..., file is {digest[:12]}...")
    try:
        with h5py.File(path, "r") as f:
            check_file(f, None, path)
            kind = f.attrs.get("kind")
            kind = kind.decode() if isinstance(kind, bytes) else kind
            ds = _walk(f)
            problems.extend(schema_problems(f, kind, ds))
            _check_finite(ds, problems)
            if kind == "scenes":
                counts.update(check_scene_file(f, problems))
                problems.extend(scene_count_problems(f, expected, unit.payload.get("unlisted", False)))
            else:
                counts.update(check_object_file(f, ds, problems))
    except (OSError, SchemaError, InputTooLarge) as e:
        problems.append(str(e).splitlines()[0])
    summary = write_check_report(unit.output, path, counts, problems)
    if summary:
        raise DatasetProblem(summary)
    return counts


def run(cfg):
    if not cfg.data:
        raise ValueError("data: stage=verify needs data=DIR (an analysis, labels or scenes folder)")
    src = Path(cfg.data)
    if not src.is_dir():
        raise FileNotFoundError(f"data: no such folder {src}")
    # --- exports (ACRONYM, scenes) have their own checks: datagen.exports.check
    from datagen.exports import check as export_check

    export = export_check.detect(src)
    if export is not None:
        return run_export_check(cfg, *export)
    # ---
    files = sorted(src.glob("*.h5"))
    index = {}
    if (src / "index.json").is_file():
        data = json.loads((src / "index.json").read_text())
        index = {Path(s["path"]).name: s for s in data.get("shards", [])}
        for name in index:
            if not (src / name).is_file():
                raise FileNotFoundError(f"index.json lists {name}, which is missing from {src}")
    if not files:
        raise FileNotFoundError(f"no HDF5 files in {src}")
    out = stage_dir(cfg, STAGE, f"{src.parent.name}-{src.name}")
    with OutputLock(out, "verify", cfg.executor.lock_wait_s) as lock:
        return _verify(cfg, src, files, index, out, lock)


def _verify(cfg, src: Path, files: list, index: dict, out: Path, lock) -> object:
    for p in out.iterdir():  # a check is always made afresh (under the lock)
        if p != lock.path:
            shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
    cfg.executor.retries = 0  # a problem is not transient
    has_index = (src / "index.json").is_file()
    units = [
        Unit(
            id=p.stem,
            output=str(out / f"{p.stem}.json"),
            payload={"path": str(p.resolve()), "index_entry": index.get(p.name), "unlisted": has_index and p.name not in index},
        )
        for p in files
    ]
    summary = run_stage(STAGE, cfg, units, process, out, desc="verify")
    if not has_index and any(p.name.startswith("shard-") for p in files):
        summary.extra["note"] = f"{src} has no index.json: checksums not checked (internal counts were)"
        log.info(f"[verify] {summary.extra['note']}")
    # A file with problems is a failed unit (its counts are not summed): total them from the
    # per-file reports so report.json says how many problems the dataset has.
    reports = [json.loads(Path(u.output).read_text()) for u in units if Path(u.output).is_file()]
    summary.counts["problems"] = sum(len(r["problems"]) for r in reports)
    summary.extra["files_with_problems"] = sorted(Path(r["file"]).name for r in reports if r["problems"])
    write_json_atomic(out / "report.json", summary.to_dict())
    return summary


def run_export_check(cfg, fmt: str, root: Path):
    """Check an export folder's files (:func:`datagen.exports.check.process`, one unit per file)."""
    from datagen.exports import check as export_check

    if fmt == "acronym":
        files = sorted((root / "grasps").glob("*.h5"))
    elif fmt == "vgn":
        files = sorted((root / "scenes").glob("*.npz")) + [root / "grasps.csv"]
    else:
        files = sorted((root / "scene_contacts").glob("*.npz"))
    if not files:
        raise FileNotFoundError(f"no {'grasp' if fmt == 'acronym' else 'scene'} files in {root}")
    out = stage_dir(cfg, STAGE, f"export-{fmt}-{root.name}")
    shutil.rmtree(out, ignore_errors=True)  # a check is always made afresh
    cfg.executor.retries = 0  # a problem is not transient
    units = [
        Unit(
            id=p.stem,
            output=str(out / f"{p.stem}.json"),
            payload={"path": str(p.resolve()), "root": str(root.resolve()), "format": fmt},
        )
        for p in files
    ]
    summary = run_stage(STAGE, cfg, units, export_check.process, out, desc=f"verify {fmt} export")
    reports = [json.loads(Path(u.output).read_text()) for u in units if Path(u.output).is_file()]
    summary.counts = {}
    for r in reports:  # failed units' counts are summed too: the report describes the whole export
        for k, v in r["counts"].items():
            if k.endswith("_mm"):
                summary.counts[k] = max(summary.counts.get(k, 0.0), v)
            else:
                summary.counts[k] = summary.counts.get(k, 0) + v
    summary.extra["format"] = fmt
    summary.extra["files_with_problems"] = sorted(Path(r["file"]).name for r in reports if r["problems"])
    write_json_atomic(out / "report.json", summary.to_dict())
    return summary
