"""Object records and the per-set catalog written by ``stage=meshes`` and read by every later stage.

Layout of one object set::

    <out>/meshes/<set>/catalog.json
    <out>/meshes/<set>/<object_id>/object.json
    <out>/meshes/<set>/<object_id>/visual.obj        # watertight, centred at the centre of mass
    <out>/meshes/<set>/<object_id>/hulls/hull_000.obj ...   # convex collision hulls (CoACD)

All geometry is in the object frame: origin at the centre of mass, metres.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

CATALOG_VERSION = 1


@dataclass
class ObjectRecord:
    id: str
    source: str  # generator spec or original file path
    kind: str  # sphere | box | cylinder | ... | procedural | file
    scale: float  # scale applied to the source geometry
    mass_kg: float
    inertia: list  # 3x3 about the centre of mass, object frame, kg m^2
    extents_m: list  # axis-aligned bounding box size, object frame
    volume_m3: float
    density_kg_m3: float
    num_vertices: int
    num_faces: int
    num_hulls: int
    visual_file: str = "visual.obj"  # relative to the object folder
    hull_files: list = field(default_factory=list)
    content_hash: str = ""
    convex: bool = False
    offset_m: list = field(default_factory=lambda: [0.0, 0.0, 0.0])  # object = scale * source + offset
    watertight: dict = field(default_factory=dict)  # imported files: how the solid was made (method, distances)
    dir: str = ""  # absolute folder, filled in when loaded (not stored)

    def to_dict(self) -> dict:
        d = asdict(self)
        d.pop("dir")
        return d

    @classmethod
    def from_dict(cls, d: dict, dir: str | Path = "") -> ObjectRecord:
        known = {k: v for k, v in d.items() if k in cls.__dataclass_fields__ and k != "dir"}
        return cls(**known, dir=str(dir))

    @property
    def visual_path(self) -> Path:
        return Path(self.dir) / self.visual_file

    @property
    def hull_paths(self) -> list[Path]:
        return [Path(self.dir) / h for h in self.hull_files]

    def load_mesh(self):
        import trimesh

        return trimesh.load(self.visual_path, force="mesh", process=False)

    def load_hulls(self):
        import trimesh

        return [trimesh.load(p, force="mesh", process=False) for p in self.hull_paths]

    def write(self, folder: Path) -> None:
        (Path(folder) / "object.json").write_text(json.dumps(self.to_dict(), indent=2))


def set_dir(out: str | Path, set_name: str) -> Path:
    return Path(out) / "meshes" / set_name


def load_object(folder: str | Path) -> ObjectRecord:
    folder = Path(folder)
    path = folder / "object.json"
    if not path.is_file():
        raise FileNotFoundError(f"no object.json in {folder}")
    return ObjectRecord.from_dict(json.loads(path.read_text()), dir=folder.resolve())


def load_catalog(folder: str | Path) -> list[ObjectRecord]:
    """All objects of a set folder, in catalog order. Clear error when the set was not built."""
    folder = Path(folder)
    cat = folder / "catalog.json"
    if not cat.is_file():
        raise FileNotFoundError(f"no object set at {folder} (missing catalog.json): run `python -m datagen stage=meshes` first")
    data = json.loads(cat.read_text())
    if data.get("catalog_version") != CATALOG_VERSION:
        raise ValueError(f"{cat}: catalog_version {data.get('catalog_version')!r} is not {CATALOG_VERSION}")
    return [load_object(folder / entry["id"]) for entry in data["objects"]]


def write_catalog(folder: str | Path, set_name: str, records: list[ObjectRecord], extra: dict | None = None) -> Path:
    folder = Path(folder)
    data = {
        "catalog_version": CATALOG_VERSION,
        "set": set_name,
        "count": len(records),
        "objects": [
            {
                "id": r.id,
                "kind": r.kind,
                "mass_kg": r.mass_kg,
                "extents_m": r.extents_m,
                "num_hulls": r.num_hulls,
                "num_vertices": r.num_vertices,
                **({"watertight": r.watertight} if r.watertight else {}),
            }
            for r in records
        ],
        **(extra or {}),
    }
    tmp = folder / "catalog.json.tmp"
    tmp.write_text(json.dumps(data, indent=2))
    tmp.replace(folder / "catalog.json")
    return folder / "catalog.json"


_RADII: dict = {}


def bounding_radius(rec) -> float:
    """Radius of a sphere about the centre of mass (the object frame's origin) containing the
    object's visual mesh and its collision hulls (m). Read once per process and object."""
    key = (str(rec.dir), rec.content_hash)
    r = _RADII.get(key)
    if r is None:
        import trimesh  # heavy: only where a radius is first read

        pts = [
            np.asarray(trimesh.load(p, force="mesh", process=False).vertices)
            for p in [rec.visual_path, *rec.hull_paths]
            if Path(p).is_file()
        ]
        # the extents' half diagonal about the box centre, when no file can be read
        r = float(max(np.linalg.norm(v, axis=1).max() for v in pts)) if pts else float(np.linalg.norm(rec.extents_m))
        _RADII[key] = r
    return r
