"""Scene shards: the HDF5 writer and reader, and the set's ``index.json``.

One shard holds ``scenes.scenes_per_shard`` scenes, one group per scene (layout in
``docs/dataset-format.md``, section *scenes*). A scene is passed around as a plain dict::

    {"id": "scene-000000",
     "attrs": {"seed": int, "object_set": str, "num_objects": int, ...},
     "arrays": {"objects/id": (K,) str, "objects/T_world_object": (K,4,4) float64, ...},
     "group_attrs": {"volume": {"origin": (3,), "voxel_size_m": float, "truncation_m": float}}}

``write_shard`` and ``ShardReader.read_scene`` are exact inverses (same keys, dtypes, values);
both check a scene's arrays against ``DATASETS["scenes"]`` (:func:`datagen.formats.check_arrays`).
Files are written through :func:`datagen.fileio.atomic_output`; readers check
``schema_version`` with :func:`datagen.schema.check_file` and refuse an unknown one.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from datagen import logs
from datagen.fileio import atomic_output, hdf5_file, mismatch_problem, sha256_file, write_json_atomic
from datagen.formats import check_arrays
from datagen.pairs import KIND_NAMES
from datagen.schema import COMPRESSION, check_file, write_root_attrs

LOG = logs.get(__name__)  # the default of the ``log`` arguments below

KIND = "scenes"
INDEX_NAME = "index.json"
INDEX_VERSION = 1
# datasets chunked one volume / one frame per chunk, so reading one volume reads one chunk
PER_ITEM_CHUNKS = ("volume/tsdf", "volume/weight", "camera/depth")
STRING_ARRAYS = ("objects/id",)


def shard_name(index: int) -> str:
    return f"shard-{index:05d}.h5"


def _compression(kind: str, level: int) -> dict:
    if kind == "lzf":
        return dict(compression="lzf", shuffle=True)
    return dict(compression="gzip", compression_opts=int(level), shuffle=True)


def _attr_value(v):
    if isinstance(v, (dict, list, tuple)) and not isinstance(v, np.ndarray):
        if isinstance(v, dict) or any(isinstance(x, (dict, str)) for x in v):
            return json.dumps(v)
        return np.asarray(v)
    return v


def _read_attr(v):
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.generic):
        return v.item()
    return v


def write_scene(f, scene: dict, compression: str = "gzip", level: int = 1) -> None:
    """One scene group into an open h5py file (see the module docstring for ``scene``)."""
    import h5py

    g = f.create_group(scene["id"])
    for k, v in scene["attrs"].items():
        g.attrs[k] = _attr_value(v)
    big = _compression(compression, level)
    for name, data in scene["arrays"].items():
        if name in STRING_ARRAYS:
            g.create_dataset(name, data=np.asarray([str(s) for s in data], dtype=object), dtype=h5py.string_dtype("utf-8"))
            continue
        data = np.asarray(data)
        if name in PER_ITEM_CHUNKS and data.ndim >= 2 and data.size > 0:
            g.create_dataset(name, data=data, chunks=(1,) + data.shape[1:], **big)
        elif data.ndim > 0 and data.size >= 64:
            g.create_dataset(name, data=data, **COMPRESSION)
        else:
            g.create_dataset(name, data=data)
    for group, attrs in scene.get("group_attrs", {}).items():
        sub = g.require_group(group)
        for k, v in attrs.items():
            sub.attrs[k] = _attr_value(v)


def write_shard(
    path: str | Path, scenes: list[dict], config_hash: str, attrs: dict | None = None, compression: str = "gzip", level: int = 1
) -> Path:
    """Write a shard atomically (temporary file + rename). ``attrs`` go to the root."""
    if not scenes:
        raise ValueError(f"{path}: refusing to write a shard without scenes")
    for scene in scenes:  # every scene against the schema before anything is written
        check_arrays(KIND, {k: np.asarray(v) for k, v in scene["arrays"].items()}, f"{path}: scene {scene['id']}")
    with atomic_output(path) as tmp, hdf5_file(tmp) as f:
        write_root_attrs(f, KIND, config_hash, **{k: _attr_value(v) for k, v in (attrs or {}).items()})
        for scene in scenes:
            write_scene(f, scene, compression, level)
    return Path(path)


class ShardReader:
    """Reads a shard written by :func:`write_shard` (schema checked on open).

    ``scene_ids`` in file order; ``read_scene(id)`` returns the dict ``write_shard`` took;
    ``read_volume(id, v)`` one kept volume without touching the others."""

    def __init__(self, path: str | Path):
        import h5py

        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"no scene shard at {self.path}")
        try:
            self.file = h5py.File(self.path, "r")
        except OSError as e:
            raise OSError(f"{self.path}: not a readable HDF5 shard ({e})") from None
        try:
            check_file(self.file, KIND, self.path)
        except Exception:
            self.file.close()
            raise
        self.scene_ids = sorted(k for k in self.file)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self) -> None:
        self.file.close()

    @property
    def attrs(self) -> dict:
        return {k: _read_attr(v) for k, v in self.file.attrs.items()}

    def read_scene(self, scene_id: str, volumes: bool = True) -> dict:
        import h5py

        g = self.file[scene_id]
        arrays, group_attrs = {}, {}

        def visit(name, obj):
            if isinstance(obj, h5py.Dataset):
                if not volumes and name in ("volume/tsdf", "volume/weight"):
                    return
                if name in STRING_ARRAYS:
                    arrays[name] = np.asarray(obj.asstr()[()], dtype=object)
                else:
                    arrays[name] = obj[()]
            elif isinstance(obj, h5py.Group) and len(obj.attrs):
                group_attrs[name] = {k: _read_attr(v) for k, v in obj.attrs.items()}

        g.visititems(visit)
        check_arrays(KIND, arrays, f"{self.path}: scene {scene_id}")
        return {
            "id": scene_id,
            "attrs": {k: _read_attr(v) for k, v in g.attrs.items()},
            "arrays": arrays,
            "group_attrs": group_attrs,
        }

    def read_volume(self, scene_id: str, v: int) -> tuple[np.ndarray, np.ndarray]:
        """Volume ``v`` of a scene: tsdf (X,Y,Z) float16 and weight (X,Y,Z) uint8."""
        g = self.file[scene_id]["volume"]
        return g["tsdf"][v], g["weight"][v]


def shard_summary(path: str | Path) -> dict:
    """What index.json records about one shard (from its root attributes)."""
    with ShardReader(path) as r:
        a = r.attrs
        scenes = int(a.get("num_scenes", len(r.scene_ids)))
        volumes = int(a.get("num_volumes", 0))
        pairs = json.loads(a.get("pairs_by_kind", "{}"))
    return {"scenes": scenes, "volumes": volumes, "pairs_by_kind": pairs}


def write_index(folder: str | Path, object_set: str, config_hash: str, shard_names: list | None = None) -> dict:
    """Write ``index.json`` atomically for the shards of this config; returns the index.

    ``shard_names``: the shard files this config's units make (in order). Exactly those that
    exist are listed; the others are ``absent`` (skipped or failed units, see the manifest);
    any other ``*.h5`` in the folder (a stray copy, a shard of a larger earlier run) is named
    under ``ignored`` and never listed. Without ``shard_names`` every ``shard-*.h5`` is listed.
    A shard's checksum is reused from the previous index when its size and mtime did not
    change (re-runs do not re-read finished shards)."""
    folder = Path(folder)
    old = {}
    prev = folder / INDEX_NAME
    if prev.is_file():
        try:
            old = {s["path"]: s for s in json.loads(prev.read_text()).get("shards", [])}
        except (json.JSONDecodeError, KeyError, TypeError):
            old = {}
    present = sorted(p.name for p in folder.glob("*.h5") if not p.name.startswith("."))
    if shard_names is None:
        names = [n for n in present if n.startswith("shard-")]
    else:
        names = [n for n in shard_names if (folder / n).is_file()]
    shards = []
    totals = {"shards": 0, "scenes": 0, "volumes": 0, "pairs_by_kind": {}}
    for name in names:
        p = folder / name
        st = os.stat(p)
        entry = old.get(p.name)
        if entry and entry.get("bytes") == st.st_size and entry.get("mtime_ns") == st.st_mtime_ns:
            rec = dict(entry)
        else:
            rec = {"path": p.name, **shard_summary(p), "bytes": st.st_size, "mtime_ns": st.st_mtime_ns, "sha256": sha256_file(p)}
        shards.append(rec)
        totals["shards"] += 1
        totals["scenes"] += rec["scenes"]
        totals["volumes"] += rec["volumes"]
        for k, n in rec["pairs_by_kind"].items():
            totals["pairs_by_kind"][k] = totals["pairs_by_kind"].get(k, 0) + int(n)
    index = {
        "index_version": INDEX_VERSION,
        "kind": KIND,
        "object_set": object_set,
        "config_hash": config_hash,
        "shards": shards,
        "totals": totals,
    }
    if shard_names is not None:
        index["absent"] = [n for n in shard_names if not (folder / n).is_file()]
        index["ignored"] = [n for n in present if n not in set(names)]
    write_json_atomic(folder / INDEX_NAME, index)
    return index


def scene_counts(f) -> dict:
    """What a shard's data holds (an open h5py file): scenes, volumes, pairs per kind name."""
    import h5py

    scenes, volumes = 0, 0
    by_kind = {name: 0 for name in KIND_NAMES.values()}
    for g in f.values():
        if not isinstance(g, h5py.Group):
            continue
        scenes += 1
        if "volume/frames" in g:
            volumes += int(g["volume/frames"].shape[0])
        if "pairs/kind" in g:
            kinds = g["pairs/kind"][()]
            for k, name in KIND_NAMES.items():
                by_kind[name] += int((kinds == k).sum())
    return {"scenes": scenes, "volumes": volumes, "pairs_by_kind": by_kind}


def count_disagreements(claimed: dict, actual: dict, who: str) -> list:
    """``who says key=x, the data has y`` for every count of ``claimed`` (scenes, volumes,
    pairs_by_kind) that differs from ``actual`` (:func:`scene_counts`)."""
    out = []
    for key in ("scenes", "volumes"):
        if claimed.get(key) is not None and int(claimed[key]) != actual[key]:
            out.append(f"{who} says {key}={claimed[key]}, the data has {actual[key]}")
    kinds = claimed.get("pairs_by_kind")
    if isinstance(kinds, str):
        kinds = json.loads(kinds)
    for name, n in (kinds or {}).items():
        if int(n) != actual["pairs_by_kind"].get(name, 0):
            out.append(f"{who} says pairs_by_kind[{name}]={n}, the data has {actual['pairs_by_kind'].get(name, 0)}")
    return out


def checked_shards(folder: str | Path, mismatch: str = "refuse", log=LOG.info) -> tuple[list, dict]:
    """The shards of a scenes folder a reader may use, checked against ``index.json``.

    Returns (paths, index entries by file name). With an index: exactly the shards it lists
    (files it does not list are ignored, said once), each of which must exist and match its
    recorded size and sha256; a mismatch raises ``ValueError`` naming the file, or with
    ``mismatch="warn"`` is logged and the file used. Without an index: every ``*.h5`` of the
    folder, said once (no checksums to check). Counts are checked by the reader that opens the
    files (:func:`count_disagreements`)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(
            f"data: {folder} is not a folder of scene shards; run stage=scenes first "
            f"or pass data=DIR (a folder <out>/scenes/<set>)"
        )
    files = sorted(p for p in folder.glob("*.h5") if not p.name.startswith("."))
    if not (folder / INDEX_NAME).is_file():
        if files:
            log(f"[data] {folder} has no {INDEX_NAME}: using its {len(files)} shard(s) without checksum checks")
        return files, {}
    index = read_index(folder)
    entries = {Path(e["path"]).name: e for e in index.get("shards", [])}
    if not entries:
        raise FileNotFoundError(
            f"data: {INDEX_NAME} of {folder} lists no shard (every unit skipped or failed; see its manifest.jsonl)"
        )
    unlisted = [p.name for p in files if p.name not in entries]
    if unlisted:
        log(
            f"[data] ignoring {len(unlisted)} file(s) {INDEX_NAME} does not list: {', '.join(unlisted[:5])}"
            + (" ..." if len(unlisted) > 5 else "")
        )
    paths = []
    for name, e in entries.items():
        p = folder / name
        if not p.is_file():
            raise FileNotFoundError(f"data: {INDEX_NAME} of {folder} lists {name}, which is missing")
        problems = []
        size = p.stat().st_size
        if e.get("bytes") is not None and int(e["bytes"]) != size:
            problems.append(f"{size} bytes, {INDEX_NAME} recorded {e['bytes']}")
        elif e.get("sha256"):
            digest = sha256_file(p)
            if digest != e["sha256"]:
                problems.append(f"sha256 {digest[:12]}..., {INDEX_NAME} recorded {e['sha256'][:12]}...")
        if problems:
            mismatch_problem(f"{p}: " + "; ".join(problems), mismatch, log)
        paths.append(p)
    return paths, entries


def read_index(folder: str | Path) -> dict:
    path = Path(folder) / INDEX_NAME
    if not path.is_file():
        raise FileNotFoundError(f"no {INDEX_NAME} in {folder}: run `python -m datagen stage=scenes` first")
    index = json.loads(path.read_text())
    if index.get("index_version") != INDEX_VERSION:
        raise ValueError(f"{path}: index_version {index.get('index_version')!r} is not {INDEX_VERSION}")
    return index


def made_with(scenes_folder: Path, section: str) -> dict:
    """A section of the config the shards were made with (``config.json`` beside them), {} if absent."""
    path = Path(scenes_folder) / "config.json"
    try:
        return json.loads(path.read_text()).get("config", {}).get(section, {}) or {}
    except (OSError, ValueError):
        return {}
