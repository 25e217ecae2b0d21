"""The user's own objects: every OBJ/STL/PLY (and URDF referencing meshes) under a folder.

Mesh files that a URDF of the folder references are imported through that URDF only (with its
scale and origins), not a second time on their own. A URDF object is the union of its
``<collision>`` geometry (``<visual>`` when it has none): meshes (filenames relative to the
URDF, a ``package://`` prefix stripped, ``scale`` applied), boxes, cylinders and spheres, each
placed by its ``<origin xyz rpy>``. Articulated URDFs (several links carrying geometry) are not
objects and are refused.

Inputs stay inside their folder (:func:`check_confined`): a mesh filename that is absolute or a
URL (``file://``, ``http://``) is refused, every file read must resolve inside
``objects.path`` (no ``..`` out of it, symlinks only to targets inside it) and be a regular
file.
"""

from __future__ import annotations

import hashlib
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from meshes import primitives as P

MESH_SUFFIXES = (".obj", ".stl", ".ply")
SUFFIXES = MESH_SUFFIXES + (".urdf",)


class BadFile(ValueError):
    """A file cannot be read as an object (bad input). The message says what is wrong."""


def safe_name(text: str, max_len: int = 40) -> str:
    s = re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("._-")
    return (s or "object")[:max_len]


def object_id(root: Path, path: Path) -> str:
    """Stable, filename-safe id from the path relative to the folder: ``file-<stem>-<hash6>``."""
    rel = path.relative_to(root).as_posix()
    return f"file-{safe_name(path.stem)}-{hashlib.sha256(rel.encode()).hexdigest()[:6]}"


def find_files(root: str | Path) -> list[Path]:
    """Importable files under ``root`` (sorted), minus meshes that a URDF there references.

    A file that escapes the folder (a symlink to a target outside it) is listed, so that its
    unit reports why it is skipped, but never opened here."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"objects.path: no such folder {root}")
    files = sorted(
        p
        for p in root.rglob("*")
        if p.is_file() and p.suffix.lower() in SUFFIXES and not any(part.startswith(".") for part in p.relative_to(root).parts)
    )
    referenced = set()
    for p in files:
        if p.suffix.lower() == ".urdf" and outside_reason(p, root) is None:
            try:
                for geom in _urdf_geometries(p, missing_ok=True, root=root):
                    if geom.get("file") is not None:
                        referenced.add(Path(geom["file"]).resolve())
            except BadFile:
                pass  # the URDF's own unit reports what is wrong with it
    return [p for p in files if p.suffix.lower() == ".urdf" or p.resolve() not in referenced]


def _floats(text: str | None, n: int, default: float) -> np.ndarray:
    if text is None:
        return np.full(n, default, dtype=np.float64)
    vals = [float(x) for x in text.split()]
    if len(vals) == 1 and n > 1:
        vals = vals * n
    if len(vals) != n or not np.isfinite(vals).all():
        raise BadFile(f"bad attribute value {text!r} (expected {n} numbers)")
    return np.asarray(vals, dtype=np.float64)


def _rpy_matrix(rpy: np.ndarray) -> np.ndarray:
    """URDF fixed-axis roll-pitch-yaw: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


_URL = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*:")


def outside_reason(path: Path, root: Path) -> str | None:
    """Why ``path`` may not be read as an input of folder ``root`` (None: it may): it resolves
    (symlinks followed) outside ``root``, or is not a regular file."""
    real = Path(path).resolve()
    if not real.is_relative_to(Path(root).resolve()):
        return f"resolves to {real}, outside objects.path {root}"
    if real.exists() and not real.is_file():
        return f"{real} is not a regular file"
    return None


def mesh_path(urdf: Path, fname: str, root: Path | None = None) -> Path:
    """The file a URDF's ``<mesh filename>`` names: relative to the URDF (``package://pkg/x``
    also tried without the package name), never absolute, never a URL, and with ``root``
    inside that folder. Raises BadFile."""
    rel = fname[len("package://") :] if fname.startswith("package://") else fname
    if _URL.match(rel) or rel.startswith("//"):
        raise BadFile(f"mesh filename {fname!r} is a URL; only paths relative to the URDF are read")
    if Path(rel).is_absolute() or rel.startswith("~"):
        raise BadFile(f"mesh filename {fname!r} is an absolute path; only paths relative to the URDF are read")
    f = urdf.parent / rel
    parts = Path(rel).parts
    if not f.is_file() and rel != fname and len(parts) > 1 and (urdf.parent / Path(*parts[1:])).is_file():
        f = urdf.parent / Path(*parts[1:])  # package://pkg/meshes/x.obj: the path without the package
    if root is not None:
        why = outside_reason(f, root)
        if why:
            raise BadFile(f"mesh filename {fname!r} {why}")
    return f


def check_confined(path: str | Path, root: str | Path) -> None:
    """Raise BadFile when an input file, or a mesh its URDF names, escapes folder ``root``."""
    path, root = Path(path), Path(root)
    why = outside_reason(path, root)
    if why:
        raise BadFile(why)
    if path.suffix.lower() == ".urdf":
        _urdf_geometries(path, missing_ok=True, root=root)


def _urdf_geometries(path: Path, missing_ok: bool = False, root: Path | None = None) -> list[dict]:
    """The geometry of a single-link URDF: [{"T": (4,4), "file"| "box"| ...}]; mesh files
    through :func:`mesh_path` (confined to ``root`` when given)."""
    try:
        tree = ET.parse(path)
    except (ET.ParseError, OSError) as e:
        raise BadFile(f"unreadable URDF ({e})") from None
    robot = tree.getroot()
    if robot.tag != "robot":
        raise BadFile(f"not a URDF (root element <{robot.tag}>, expected <robot>)")
    links = [ln for ln in robot.findall("link") if ln.find("collision") is not None or ln.find("visual") is not None]
    if not links:
        raise BadFile("URDF has no link with <collision> or <visual> geometry")
    if len(links) > 1:
        raise BadFile(f"articulated URDF ({len(links)} links with geometry); only single-link objects")
    link = links[0]
    elems = link.findall("collision") or link.findall("visual")
    out = []
    for el in elems:
        origin = el.find("origin")
        T = np.eye(4)
        if origin is not None:
            T[:3, :3] = _rpy_matrix(_floats(origin.get("rpy"), 3, 0.0))
            T[:3, 3] = _floats(origin.get("xyz"), 3, 0.0)
        geom = el.find("geometry")
        if geom is None or len(geom) == 0:
            raise BadFile(f"<{el.tag}> without <geometry>")
        g = geom[0]
        if g.tag == "mesh":
            fname = g.get("filename")
            if not fname:
                raise BadFile("<mesh> without a filename")
            f = mesh_path(path, fname, root)
            if not f.is_file() and not missing_ok:
                raise BadFile(f"mesh file {fname!r} not found (looked for {f})")
            out.append({"T": T, "file": str(f), "scale": _floats(g.get("scale"), 3, 1.0)})
        elif g.tag == "box":
            out.append({"T": T, "box": _floats(g.get("size"), 3, 0.0)})
        elif g.tag == "cylinder":
            out.append({"T": T, "cylinder": (float(g.get("radius", 0)), float(g.get("length", 0)))})
        elif g.tag == "sphere":
            out.append({"T": T, "sphere": float(g.get("radius", 0))})
        else:
            raise BadFile(f"unsupported URDF geometry <{g.tag}>")
    return out


def load_mesh_file(path: str | Path):
    """One triangle mesh from an OBJ/STL/PLY (scenes are concatenated). Raises BadFile."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise BadFile("file not found")
    if path.stat().st_size == 0:
        raise BadFile("empty file")
    from datagen.limits import check_mesh_header

    lie = check_mesh_header(path)
    if lie:
        raise BadFile(lie)
    try:
        loaded = trimesh.load(path, force="mesh", process=False)
    except Exception as e:  # noqa: BLE001 - any parser error is bad input
        raise BadFile(f"unreadable mesh ({type(e).__name__}: {e})") from None
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise BadFile("no triangles in the file")
    return loaded


def load_urdf(path: str | Path) -> list:
    """The URDF's geometry as a list of trimesh meshes in the link frame (metres)."""

    path = Path(path)
    meshes = []
    for g in _urdf_geometries(path):
        if "file" in g:
            try:
                m = load_mesh_file(g["file"])
            except BadFile as e:
                raise BadFile(f"mesh {Path(g['file']).name}: {e}") from None
            m.apply_transform(np.diag([*g["scale"], 1.0]))
        elif "box" in g:
            m = P.box(g["box"])
        elif "cylinder" in g:
            r, h = g["cylinder"]
            m = P.cylinder(r, h, 32)
        else:
            m = P.sphere(g["sphere"], 3)
        m.apply_transform(g["T"])
        meshes.append(m)
    if not meshes:
        raise BadFile("URDF has no geometry")
    return meshes


def load(path: str | Path) -> list:
    """Meshes of one importable file: [mesh] for OBJ/STL/PLY, the URDF's pieces for a URDF."""
    path = Path(path)
    if path.suffix.lower() == ".urdf":
        return load_urdf(path)
    return [load_mesh_file(path)]
