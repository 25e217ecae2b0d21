"""Categories, file names and mesh files of the exports.

ACRONYM names a grasp file ``<Category>_<id>_<scale>.h5`` and its mesh ``meshes/<Category>/<id>.obj``
(readers split the stem at ``_``: so neither the category nor the id may hold one). The category
of an object comes, in order, from the user's mapping (``export.categories``: a JSON object
``{object id or fnmatch pattern: Category}``, first matching key wins, exact ids before
patterns), else from the object set: the generator's kind for generated objects (``box`` ->
``Box``, ``tri_prism`` -> ``TriPrism``, ``procedural`` -> ``Procedural``), and for imported
files the name of the folder that holds the source file (``mugs/cup.obj`` -> ``Mugs``), or the
set name for files at the top of the folder.
"""

from __future__ import annotations

import fnmatch
import json
import re
import shutil
from pathlib import Path

from datagen.fileio import atomic_output

# Exported meshes are the object's visual.obj, already scaled to metres: the scale a reader
# applies (object/scale, obj_scales, and the scale in the ACRONYM file name) is 1.
MESH_SCALE = 1.0
_SAFE = re.compile(r"[^A-Za-z0-9.-]+")


def camel(name: str) -> str:
    """``tri_prism`` -> ``TriPrism``; characters other than letters and digits split words."""
    words = [w for w in re.split(r"[^A-Za-z0-9]+", str(name)) if w]
    return "".join(w[:1].upper() + w[1:] for w in words) or "Object"


def safe_id(object_id: str) -> str:
    """The object id with every run of characters other than letters, digits, '.' and '-'
    replaced by '-' (so ``_`` never appears in an exported name)."""
    return _SAFE.sub("-", str(object_id)).strip("-") or "object"


def load_category_map(path: str | None) -> dict:
    """The user's mapping ``{id or pattern: Category}`` (empty without ``export.categories``)."""
    if not path:
        return {}
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"export.categories: no such file {p}")
    try:
        data = json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"export.categories: {p} is not valid JSON ({e.msg} at line {e.lineno})") from None
    if not isinstance(data, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in data.items()):
        raise ValueError(f"export.categories: {p} must hold one JSON object of strings {{id or pattern: Category}}")
    for key, cat in data.items():
        if not re.fullmatch(r"[A-Za-z0-9.-]+", cat):
            raise ValueError(
                f"export.categories: {p}: category {cat!r} of {key!r} may only hold letters, digits, "
                f"'.' and '-' (readers split file names at '_')"
            )
    return data


def category_of(rec, set_name: str, mapping: dict, objects_root: str | None = None) -> str:
    """Category of one object (see the module docstring)."""
    if rec.id in mapping:
        return mapping[rec.id]
    for pattern, cat in mapping.items():
        if fnmatch.fnmatchcase(rec.id, pattern):
            return cat
    if rec.kind in ("file", "urdf"):
        src = Path(rec.source)
        parent = src.parent
        if objects_root and parent.resolve() == Path(objects_root).resolve():
            return camel(set_name)
        return camel(parent.name) if parent.name else camel(set_name)
    return camel(rec.kind)


def scale_text(scale: float) -> str:
    """The scale as ACRONYM writes it in a file name (Python's shortest repr of the float)."""
    return repr(float(scale))


def grasp_file_name(category: str, object_id: str, scale: float = MESH_SCALE) -> str:
    return f"{category}_{safe_id(object_id)}_{scale_text(scale)}.h5"


def mesh_rel_path(category: str, object_id: str) -> str:
    """Mesh path relative to the export root, as ``object/file`` and ``obj_paths`` store it."""
    return f"meshes/{category}/{safe_id(object_id)}.obj"


def copy_mesh(rec, root: Path, rel: str) -> Path:
    """Copy the object's visual.obj to ``root / rel`` (atomically; kept when already there)."""

    dst = Path(root) / rel
    if dst.is_file() and dst.stat().st_size == Path(rec.visual_path).stat().st_size:
        return dst
    with atomic_output(dst) as tmp:
        shutil.copyfile(rec.visual_path, tmp)
    return dst
