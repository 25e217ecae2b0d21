"""Content digest of a run's evaluation and training results, for "same seed, same results" checks
across code changes (the HDF5 outputs have ``scripts/dataset_digest.py``).

    python scripts/eval_digest.py OUT [--json]

Hashes every ``eval/<name>/results.json`` under OUT with the keys that record when or how fast it
was made left out (the same rule as ``dataset_digest.py``: ``created``, ``*_s``, ``*seconds``, ...),
every ``train/<name>/metrics.jsonl`` the same way (also ``data_wait_fraction``, a timing share), and the tensors of every checkpoint under
``train/<name>/checkpoints/`` (names, dtypes, shapes, bytes). Prints one line per file
(``sha256  path``) and a total: equal digests mean equal results. The output root's own path is
written ``<out>`` before hashing, so runs into two folders compare.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from dataset_digest import _strip  # noqa: E402  (the one rule of what is volatile)

# timing figures of a training epoch that the shared rule's names do not catch
TIMING = frozenset({"data_wait_fraction"})


def json_digest(value) -> str:
    return hashlib.sha256(json.dumps(_strip(value, TIMING), sort_keys=True).encode()).hexdigest()


def _text(path: Path, out: Path) -> str:
    """The file's text with the run's output root written ``<out>`` (results name their checkpoint
    and inputs by absolute path, which differs between two runs compared)."""
    return path.read_text().replace(str(out.resolve()), "<out>")


def results_digest(path: Path, out: Path) -> str:
    return json_digest(json.loads(_text(path, out)))


def metrics_digest(path: Path, out: Path) -> str:
    return json_digest([json.loads(line) for line in _text(path, out).splitlines() if line.strip()])


def checkpoint_digest(path: Path) -> str:
    import torch

    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    h = hashlib.sha256()

    def walk(prefix: str, value) -> None:
        if isinstance(value, torch.Tensor):
            t = value.detach().cpu().contiguous()
            h.update(f"{prefix}|{t.dtype}|{tuple(t.shape)}".encode())
            h.update(t.numpy().tobytes() if t.dtype != torch.bfloat16 else t.float().numpy().tobytes())
        elif isinstance(value, dict):
            for k in sorted(value, key=str):
                walk(f"{prefix}/{k}", value[k])
        elif isinstance(value, (list, tuple)):
            for i, v in enumerate(value):
                walk(f"{prefix}/{i}", v)
        else:
            h.update(f"{prefix}|{json.dumps(_strip(value), sort_keys=True, default=str)}".encode())

    for key in ("model", "model_params", "model_state", "volume", "epoch"):
        if key in ckpt:
            walk(key, ckpt[key])
    return h.hexdigest()


def digest(out: Path) -> dict[str, str]:
    files: dict[str, str] = {}
    for p in sorted(out.glob("eval/*/results.json")):
        files[p.relative_to(out).as_posix()] = results_digest(p, out)
    for p in sorted(out.glob("train/*/metrics.jsonl")):
        files[p.relative_to(out).as_posix()] = metrics_digest(p, out)
    for p in sorted(out.glob("train/*/checkpoints/*.pt")):
        files[p.relative_to(out).as_posix()] = checkpoint_digest(p)
    return files


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--json", action="store_true", help="one JSON object instead of lines")
    args = ap.parse_args(argv)
    files = digest(args.out)
    if not files:
        print(f"no results.json, metrics.jsonl or checkpoint under {args.out}", file=sys.stderr)
        return 1
    total = hashlib.sha256("".join(f"{d}  {p}\n" for p, d in files.items()).encode()).hexdigest()
    if args.json:
        print(json.dumps({"files": files, "total": total}, sort_keys=True))
    else:
        for p, d in files.items():
            print(f"{d}  {p}")
        print(f"{total}  total ({len(files)} files)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
