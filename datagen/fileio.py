"""File I/O shared by every module: atomic outputs, JSON, checksums, the manifest's JSON lines.

* :func:`atomic_output` writes through a temporary path beside the final one
  (``.<name>.tmp-<host>-<pid>-<hex>``, :func:`tmp_name`) and renames it when complete, so a reader
  never sees half an output; :func:`tmp_writer` reads the writer back from such a name.
* :func:`sha256_file` and :func:`output_digest` are the checksums recorded in manifests and indexes.
* :class:`Manifest` reads and appends ``manifest.jsonl``; :func:`check_against_manifest` is a
  reader's check of outputs against the checksums their stage recorded.

numpy is the only import beyond the standard library: library modules (shards, trainer,
checkpoints, exports) write through this module, never through the stage runner.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import logging
import os
import re
import shutil
import socket
import time
import uuid
from collections.abc import Iterable
from pathlib import Path

import numpy as np

LOG = logging.getLogger("datagen.fileio")  # the default of the ``log`` arguments below

HOST = socket.gethostname()


def host_tag(host: str) -> str:
    """A host name as it appears in a temporary's name (filename-safe, at most 64 characters)."""
    return re.sub(r"[^A-Za-z0-9._-]", "_", host)[:64] or "unknown"


def tmp_name(final: str | Path) -> Path:
    """The temporary path of a write to ``final``: ``.<name>.tmp-<host>-<pid>-<hex>`` beside it, so
    that on a folder shared by several nodes a sweep can tell whose it is (:func:`tmp_writer`)."""
    final = Path(final)
    return final.with_name(f".{final.name}.tmp-{host_tag(HOST)}-{os.getpid()}-{uuid.uuid4().hex[:8]}")


def tmp_writer(name: str) -> tuple[str | None, int] | None:
    """(host, pid) of the writer of a temporary named by :func:`tmp_name`; (None, pid) for the
    older host-less ``.<name>.tmp-<pid>-<hex>``; None for a name of neither form."""
    if ".tmp-" not in name:
        return None
    parts = name.rpartition(".tmp-")[2].rsplit("-", 2)
    if len(parts) == 3 and parts[1].isdigit() and parts[0]:
        return parts[0], int(parts[1])
    if len(parts) == 2 and parts[0].isdigit():
        return None, int(parts[0])
    return None


class DiskFull(OSError):
    """An output could not be written for want of space (or quota); the message names it."""

    def __str__(self) -> str:
        return str(self.strerror)


@contextlib.contextmanager
def hdf5_file(path: str | Path):
    """An HDF5 file for writing, built in memory and written to ``path`` in one plain write
    when the block ends. A disk that fills up then raises ``OSError`` (ENOSPC) from that write,
    where the HDF5 library writing to disk directly can fail inside its own clean-up (and has
    crashed the process); nothing is written when the block raises."""
    import h5py

    f = h5py.File(f"{Path(path).name}-{uuid.uuid4().hex}", "w", driver="core", backing_store=False)
    try:
        yield f
        f.flush()
        image = f.id.get_file_image()
    finally:
        f.close()
    with open(path, "wb") as out:
        out.write(image)
        out.flush()
        os.fsync(out.fileno())


@contextlib.contextmanager
def atomic_output(final: str | Path):
    """Yield a temporary path beside ``final``; rename it to ``final`` when the block succeeds.

    Works for a file or a folder. On an exception the temporary path is removed and ``final``
    is untouched, so a reader never sees half an output."""
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_name(final)
    try:
        yield tmp
        if final.is_dir() and tmp.is_dir():
            shutil.rmtree(final)
        os.replace(tmp, final)
    except OSError as e:
        if e.errno in (errno.ENOSPC, errno.EDQUOT):
            raise DiskFull(
                e.errno,
                f"no space left on the device of {final} while writing it ({e.strerror}); "
                f"nothing was kept of it: free space there and run the same command again",
                str(final),
            ) from None
        raise
    finally:
        if tmp.is_dir():
            shutil.rmtree(tmp, ignore_errors=True)
        elif tmp.exists():
            tmp.unlink()


def write_json_atomic(path: str | Path, data) -> Path:
    """``data`` as indented JSON (numpy scalars and arrays, paths allowed), written atomically."""
    with atomic_output(path) as tmp:
        Path(tmp).write_text(json.dumps(data, indent=2, default=json_default))
    return Path(path)


def write_check_report(output: str | Path, file: str | Path, counts: dict, problems: list[str]) -> str | None:
    """One checked file's report ``{"file", "counts", "problems"}`` written atomically to ``output``
    (``counts["problems"]`` set); returns the one-line summary of its problems, None when clean."""
    counts["problems"] = len(problems)
    write_json_atomic(output, {"file": str(file), "counts": counts, "problems": problems})
    if not problems:
        return None
    return f"{Path(file).name}: " + "; ".join(problems[:5]) + (" ..." if len(problems) > 5 else "")


def json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def copy_atomic(src: str | Path, dst: str | Path) -> None:
    """Copy through a temporary beside ``dst`` and rename: a reader never sees half a file."""
    with atomic_output(dst) as tmp:
        shutil.copyfile(src, tmp)


def sha256_file(path: str | Path, block: int = 1 << 20) -> str:
    """sha256 of a file's bytes (hex)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(block):
            h.update(chunk)
    return h.hexdigest()


def output_digest(path: str | Path) -> str:
    """sha256 of a unit's output: the file's bytes, or for a folder its files' relative paths
    and contents in sorted order."""
    p = Path(path)
    if not p.is_dir():
        return sha256_file(p)
    h = hashlib.sha256()
    for f in sorted(x for x in p.rglob("*") if x.is_file()):
        h.update(f.relative_to(p).as_posix().encode() + b"\0" + bytes.fromhex(sha256_file(f)))
    return h.hexdigest()


class Manifest:
    """Append-only JSON lines, written by the driver process only."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)

    def append(self, record: dict) -> None:
        record = {"time": time.strftime("%Y-%m-%dT%H:%M:%S"), **record}
        line = json.dumps(record, default=json_default) + "\n"
        with open(self.path, "ab+") as f:
            # a last line cut by a crash (no newline) ends here, so this record is a line of its own
            if f.seek(0, os.SEEK_END) > 0:
                f.seek(-1, os.SEEK_END)
                if f.read(1) != b"\n":
                    line = "\n" + line
            f.write(line.encode())
            f.flush()
            os.fsync(f.fileno())

    def read(self) -> list[dict]:
        if not self.path.is_file():
            return []
        rows = []
        for line in self.path.read_text().splitlines():
            line = line.strip()
            if line:
                try:
                    rows.append(json.loads(line))
                except json.JSONDecodeError:
                    continue  # a line cut by a crash of the driver; the unit's output decides
        return rows


def mismatch_problem(message: str, mismatch: str, log=LOG.warning) -> None:
    """Refuse data that disagrees with its index (``ValueError``) or, told to, warn and go on."""
    if mismatch == "warn":
        log(f"[data] warning: {message} (used anyway: data_mismatch=warn)")
        return
    raise ValueError(f"data: {message}; regenerate it, or pass data_mismatch=warn to use it anyway")


def check_against_manifest(paths: Iterable[Path], folder: str | Path, mismatch: str = "refuse", log=LOG.info) -> int:
    """Check outputs (files ``<unit id>.<ext>``, folders ``<unit id>``) of a stage folder against
    the sha256 its manifest recorded when they were written (a reader's check where there is
    no index.json: label files for export, object folders for eval). A mismatch is
    refused naming the file (or, ``mismatch="warn"``, logged). Returns how many were checked;
    files without a recorded checksum (older manifests) are not checked."""
    recorded = {}
    for r in Manifest(Path(folder) / "manifest.jsonl").read():
        if r.get("status") in ("ok", "done") and r.get("sha256"):
            recorded[r["unit"]] = r["sha256"]
        elif r.get("status") == "redo":
            recorded.pop(r["unit"], None)
    checked = 0
    for p in paths:
        p = Path(p)
        want = recorded.get(p.name if p.is_dir() else p.stem)
        if want is None:
            continue
        digest = output_digest(p)
        checked += 1
        if digest != want:
            mismatch_problem(
                f"{p}: sha256 {digest[:12]}..., its manifest recorded {want[:12]}... when it was written", mismatch, log
            )
    return checked


def save_figure(fig, path: str | Path, dpi: float | None = None) -> Path:
    """A matplotlib figure written atomically as a PNG (``dpi``: the figure's own when None), then
    closed, so a loop of plots holds no figures."""
    import matplotlib.pyplot as plt

    with atomic_output(path) as tmp:
        fig.savefig(tmp, format="png", **({} if dpi is None else {"dpi": dpi}))
    plt.close(fig)
    return Path(path)
