"""Content digest of a run's outputs, for "same seed, same data" checks across code changes.

    python scripts/dataset_digest.py OUT [--json] [--ignore ATTR ...]

Walks every HDF5 file under OUT and hashes each dataset's dtype, shape and bytes and every
attribute, leaving out the attributes that record when or by which run a file was made
(``created``, ``producer``) or how fast (timings, also inside JSON text attributes). Prints one line
per file (``sha256  path``) and a total, so two runs of the same config made by different code
can be compared file by file: equal digests mean equal data. ``--ignore ATTR`` (repeatable) leaves
out attributes of that name too (also inside JSON text attributes), e.g. ``config_hash`` when
comparing runs whose code hashes the config differently.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

VOLATILE = {"created", "producer", "started", "finished", "host", "pid"}


def volatile(key: str, ignore: frozenset = frozenset()) -> bool:
    """Keys that record when, where or how fast a file was made, not what it holds: timings
    (``*seconds``, ``*_s``, ``*_per_cpu_s``) vary run to run on the same data; and ``ignore``."""
    return key in VOLATILE or key in ignore or key.endswith(("seconds", "_s")) or "_per_cpu_s" in key or "_per_s" in key


def _maybe_json(v, ignore: frozenset = frozenset()):
    """A JSON text attribute (e.g. per-file stats) with its timing keys dropped, else v."""
    if isinstance(v, bytes):
        v = v.decode(errors="replace")
    if isinstance(v, str) and v[:1] in "{[":
        try:
            return json.dumps(_strip(json.loads(v), ignore), sort_keys=True)
        except ValueError:
            return v
    return v


def _attr_bytes(v) -> bytes:
    import numpy as np

    a = np.asarray(v)
    if a.dtype.kind in "OSU":
        return repr(a.tolist()).encode()
    return a.dtype.str.encode() + repr(a.shape).encode() + a.tobytes()


def h5_digest(path: Path, ignore: frozenset = frozenset()) -> str:
    import h5py
    import numpy as np

    h = hashlib.sha256()

    def add(name, obj):
        h.update(name.encode())
        for k in sorted(obj.attrs):
            if volatile(k, ignore):
                continue
            h.update(k.encode())
            h.update(_attr_bytes(_maybe_json(obj.attrs[k], ignore)))
        if isinstance(obj, h5py.Dataset):
            data = obj[()]
            a = np.asarray(data)
            h.update(a.dtype.str.encode() + repr(a.shape).encode())
            h.update(repr(a.tolist()).encode() if a.dtype.kind in "OSU" else a.tobytes())

    with h5py.File(path, "r") as f:
        add("/", f)
        f.visititems(add)
    return h.hexdigest()


def _strip(o, ignore: frozenset = frozenset()):
    if isinstance(o, dict):
        return {k: _strip(v, ignore) for k, v in sorted(o.items()) if not volatile(k, ignore)}
    if isinstance(o, list):
        return [_strip(v, ignore) for v in o]
    return o


def digests(root: Path, ignore: frozenset = frozenset()) -> dict[str, str]:
    out = {}
    for p in sorted(root.rglob("*")):
        if not p.is_file() or p.name.startswith("."):
            continue
        rel = str(p.relative_to(root))
        if p.suffix == ".h5":
            out[rel] = h5_digest(p, ignore)
        elif p.suffix in (".obj", ".npz"):
            out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--json", action="store_true", help="one JSON object instead of lines")
    ap.add_argument(
        "--ignore",
        action="append",
        default=[],
        metavar="ATTR",
        help="leave out attributes of this name too (repeatable), e.g. config_hash",
    )
    a = ap.parse_args(argv)
    if not a.out.is_dir():
        print(f"error: {a.out} is not a folder", file=sys.stderr)
        return 2
    d = digests(a.out, frozenset(a.ignore))
    total = hashlib.sha256("".join(f"{k}{v}" for k, v in d.items()).encode()).hexdigest()
    if a.json:
        print(json.dumps({"files": d, "total": total}))
    else:
        for k, v in d.items():
            print(f"{v}  {k}")
        print(f"{total}  TOTAL ({len(d)} files)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
