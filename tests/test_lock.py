"""requirements.lock and scripts/lockfile.py: the lock pins public versions (so the CPU and the
CUDA build of torch both satisfy it), knows its Python and platform, and setup can tell which
dependencies it lacks."""

from __future__ import annotations

import re
import subprocess
import sys
from importlib import metadata
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LOCKFILE = ROOT / "scripts" / "lockfile.py"


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(LOCKFILE), *args], capture_output=True, text=True, timeout=60)


def test_freeze_pins_this_environment_at_public_versions(tmp_path):
    lock = tmp_path / "requirements.lock"
    assert _run("freeze", str(lock)).returncode == 0
    text = lock.read_text()
    pins = dict(re.findall(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==(\S+)$", text, re.M))
    torch = metadata.version("torch")
    assert pins["torch"] == torch.split("+")[0] and "+" not in "".join(pins.values())
    assert pins["numpy"] == metadata.version("numpy")
    assert "datagen" not in {k.lower() for k in pins} and "pip" not in pins
    assert _run("matches", str(lock)).returncode == 0


def test_a_lock_of_another_python_is_named_in_one_line(tmp_path):
    lock = tmp_path / "requirements.lock"
    lock.write_text("# python: 2.7\n# platform: win32\nnumpy==1.0\n")
    proc = _run("matches", str(lock))
    assert proc.returncode == 3
    (line,) = proc.stdout.strip().splitlines()
    assert "Python 2.7 on win32" in line and f"Python {sys.version_info[0]}.{sys.version_info[1]}" in line


def test_missing_names_the_requirements_the_lock_does_not_pin(tmp_path):
    full = tmp_path / "full.lock"
    assert _run("freeze", str(full)).returncode == 0
    assert _run("missing", str(full)).stdout.split() == []
    partial = tmp_path / "partial.lock"
    partial.write_text(
        "".join(l + "\n" for l in full.read_text().splitlines() if not l.lower().startswith(("numpy==", "h5py==")))
    )
    assert _run("missing", str(partial)).stdout.split() == ["h5py", "numpy"]


def test_the_committed_lock_pins_torch_without_a_build_label():
    text = (ROOT / "requirements.lock").read_text()
    assert re.search(r"^# python: 3\.\d+$", text, re.M) and re.search(r"^# platform: \S+$", text, re.M)
    (torch,) = re.findall(r"^torch==(\S+)$", text, re.M)
    assert "+" not in torch  # a CPU user keeps the CPU wheel; nothing pulls a CUDA build
