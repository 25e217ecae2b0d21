"""The lock file (requirements.lock): a pip constraints file of the exact versions the test suite
passed with, and the checks scripts/setup.sh makes against it.

    python scripts/lockfile.py freeze OUT    write OUT from the distributions of this interpreter
    python scripts/lockfile.py matches LOCK  exit 0 when LOCK was made for this Python and platform
    python scripts/lockfile.py missing LOCK  name every requirement of the installed project
                                             that LOCK does not pin (one line each)

Run it with the interpreter of the environment in question (the venv's python). Standard library
only, Python 3.10+.
"""

from __future__ import annotations

import re
import sys
import sysconfig
from importlib import metadata
from pathlib import Path

PROJECT = "datagen"
# Installer tools are not the project's dependencies (pip freeze leaves them out too).
SKIP = {PROJECT, "pip", "setuptools", "wheel", "distribute"}


def canonical(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def this_python() -> tuple[str, str]:
    return f"{sys.version_info[0]}.{sys.version_info[1]}", sysconfig.get_platform()


def header(lock: Path) -> dict[str, str]:
    out = {}
    for line in lock.read_text().splitlines():
        m = re.match(r"#\s*(python|platform):\s*(\S+)", line)
        if m:
            out[m.group(1)] = m.group(2)
    return out


def pinned(lock: Path) -> dict[str, str]:
    out = {}
    for line in lock.read_text().splitlines():
        m = re.match(r"\s*([A-Za-z0-9][A-Za-z0-9._-]*)\s*==\s*([^\s;#]+)", line)
        if m:
            out[canonical(m.group(1))] = m.group(2)
    return out


def freeze(out: Path) -> None:
    rows = {}
    for dist in metadata.distributions():
        name = dist.metadata["Name"]
        if not name or canonical(name) in SKIP:
            continue
        # A local label (torch 2.13.0+cpu) is the build, not the release: pinning the public
        # version lets each machine keep its own build (CPU wheel here, CUDA wheel there).
        rows[canonical(name)] = f"{name}=={dist.version.split('+')[0]}"
    py, plat = this_python()
    text = [
        "# Exact versions the test suite passed with: a pip constraints file (pip install -c).",
        "# Written by `make lock` (scripts/lock.sh); edit pyproject.toml, not this file.",
        f"# python: {py}",
        f"# platform: {plat}",
        *[rows[k] for k in sorted(rows)],
    ]
    out.write_text("\n".join(text) + "\n")
    print(f"[lock] {len(rows)} distributions pinned for CPython {py} on {plat}")


def matches(lock: Path) -> int:
    want = header(lock)
    py, plat = this_python()
    if want.get("python") == py and want.get("platform") == plat:
        return 0
    print(
        f"{lock.name} was made for Python {want.get('python', '?')} on {want.get('platform', '?')}, this is Python {py} on {plat}"
    )
    return 3


def missing(lock: Path) -> int:
    have = pinned(lock)
    names = set()
    for req in metadata.requires(PROJECT) or []:
        m = re.match(r"\s*([A-Za-z0-9][A-Za-z0-9._-]*)", req)
        if m:
            names.add(canonical(m.group(1)))
    absent = sorted(n for n in names if n not in have)
    for n in absent:
        print(n)
    return 0


def main(argv: list[str]) -> int:
    if len(argv) != 2 or argv[0] not in ("freeze", "matches", "missing"):
        print(__doc__.strip().splitlines()[2], file=sys.stderr)
        return 2
    cmd, path = argv[0], Path(argv[1])
    if cmd == "freeze":
        freeze(path)
        return 0
    if not path.is_file():
        print(f"{path}: no such lock file", file=sys.stderr)
        return 2
    return matches(path) if cmd == "matches" else missing(path)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
