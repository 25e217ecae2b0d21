"""What made a stage's outputs: ``run.json`` beside its ``config.json``, one log file per run.

The CLI (and :func:`datagen.run`) wrap a run in :func:`invocation` (its command line, its
overrides, the sweep job); the driver calls :func:`record` when it writes ``config.json``, which
writes ``run.json`` (command line, overrides, code version: the git commit of a source checkout
or the installed package version, Python, platform, CPU, the dependencies' versions) and starts
the run's log file ``run-<UTC time>-<pid>.log`` beside the manifest (:mod:`datagen.logs`). A run
that adds to a folder later writes its own log file; ``run.json`` describes the latest run and
names its log.
"""

from __future__ import annotations

import contextlib
import json
import os
import platform
import shlex
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

RUN_NAME = "run.json"
# the distributions whose versions shape what a run makes (present ones are recorded)
DEPENDENCIES = (
    "numpy",
    "scipy",
    "mujoco",
    "trimesh",
    "python-fcl",
    "coacd",
    "manifold3d",
    "point-cloud-utils",
    "h5py",
    "torch",
    "ray",
    "hydra-core",
    "omegaconf",
    "scikit-image",
    "hydra-submitit-launcher",
    "hydra-ray-launcher",
    "submitit",
    "tensorboard",
)
_REPO = Path(__file__).resolve().parents[1]

_current: dict[str, Any] | None = None
_cache: dict[str, Any] = {}


@contextlib.contextmanager
def invocation(argv: list[str], overrides: list[str], job: str | None = None) -> Iterator[dict]:
    """The command line of the run in progress (for :func:`record`); the run's log files are
    closed when it ends."""
    from datagen import logs

    global _current
    previous = _current
    _current = {"argv": list(argv), "overrides": list(overrides), "job": job, "logs": []}
    try:
        yield _current
    finally:
        for handler in _current["logs"]:
            logs.detach(handler)
        _current = previous


def code_version() -> dict:
    """``{"package": version, "commit": sha or None, "dirty": bool or None}``: the git commit
    when the code runs from a source checkout, else only the installed package's version."""
    if "code" in _cache:
        return _cache["code"]
    import datagen

    out: dict[str, Any] = {"package": datagen.__version__, "commit": None, "dirty": None}
    if (_REPO / ".git").exists() and (_REPO / "pyproject.toml").is_file():
        try:
            sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=_REPO, capture_output=True, text=True, timeout=10)
            if sha.returncode == 0:
                out["commit"] = sha.stdout.strip()
                st = subprocess.run(
                    ["git", "status", "--porcelain", "--untracked-files=no"],
                    cwd=_REPO,
                    capture_output=True,
                    text=True,
                    timeout=30,
                )
                out["dirty"] = bool(st.stdout.strip()) if st.returncode == 0 else None
        except (OSError, subprocess.SubprocessError):
            pass
    _cache["code"] = out
    return out


def dependency_versions() -> dict:
    if "deps" not in _cache:
        from importlib import metadata

        found = {}
        for name in DEPENDENCIES:
            try:
                found[name] = metadata.version(name)
            except metadata.PackageNotFoundError:
                continue
        _cache["deps"] = found
    return _cache["deps"]


def cpu_model() -> str:
    """The CPU's model name (Linux ``/proc/cpuinfo``; elsewhere what ``platform`` says)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def run_record(stage: str, config_hash: str) -> dict:
    cur = _current or {}
    argv = cur.get("argv")
    return {
        "stage": stage,
        "config_hash": config_hash,
        "command": None if argv is None else shlex.join(["python", "-m", "datagen", *argv]),
        "argv": argv,
        "overrides": cur.get("overrides"),
        "sweep_job": cur.get("job"),
        "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "cwd": os.getcwd(),
        "code": code_version(),
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "cpu": cpu_model(),
        "cpus": os.cpu_count(),
        "dependencies": dependency_versions(),
    }


def record(out_dir: str | Path, stage: str, config_hash: str) -> None:
    """``run.json`` in ``out_dir`` and, inside an :func:`invocation`, the run's log file there."""
    from datagen import logs
    from datagen.fileio import write_json_atomic

    out_dir = Path(out_dir)
    rec = run_record(stage, config_hash)
    if _current is not None:
        name = f"run-{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}-{os.getpid()}.log"
        n = 2
        while (out_dir / name).exists():  # two runs of one process within a second: each its own file
            name = f"{name.rsplit('.log', 1)[0].split('~')[0]}~{n}.log"
            n += 1
        handler = logs.attach(out_dir / name)
        _current["logs"].append(handler)
        rec["log"] = name
        logs.get(__name__).debug("%s run: %s", stage, rec["command"])
    write_json_atomic(out_dir / RUN_NAME, rec)


def read(out_dir: str | Path) -> dict | None:
    p = Path(out_dir) / RUN_NAME
    return json.loads(p.read_text()) if p.is_file() else None
