"""The code's structure: the dependency rule of docs/architecture.md, and the linter and type check.

The rule, checked on the imports (``ast``) of every module of the four packages:

* library modules (everything but the stage modules, the runner side and the CLI) never import
  the runner side (``datagen.runner``, its facade ``datagen.units``, ``datagen.executors``) or a
  stage;
* nothing imports a stage module (``datagen.stages.<name>``): stages are reached through the
  registry (``datagen.stages.get_stage``) by name;
* the worker side and the file I/O never import the runner (no cycle: runner -> executors ->
  worker -> fileio);
* the shared core of ``datagen`` never imports ``meshes``, ``labeling`` or ``training``, with one
  exception: the root schema (``datagen.config``) nests the components' config sections and
  imports exactly their config modules (``<component>.config``), which import nothing of the
  project but the config base (``datagen.configbase``).
"""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("datagen", "meshes", "labeling", "training")
RUNNER_SIDE = {"datagen.runner", "datagen.units", "datagen.executors"}
# modules allowed to import the runner side: the stages, the runner side itself, the CLI and the
# Python API (datagen.api, which sits above the library like the CLI)
DRIVERS = RUNNER_SIDE | {"datagen.__main__", "datagen.api"}
# Known exceptions while a rework is under way; each entry names the import to be removed.
PENDING: set[tuple[str, str]] = set()
COMPONENTS = ("meshes", "labeling", "training")
ROOT_SCHEMA = "datagen.config"                              # nests every component's section
SECTIONS = {f"{c}.config" for c in COMPONENTS}              # a component's own config section
CONFIG_BASE = "datagen.configbase"                          # what every section is built from


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def imported(path: Path) -> set[str]:
    """Every module an import statement of ``path`` names (``from a import b`` gives ``a`` and
    ``a.b``, since b may be a module), at any depth (lazy imports inside functions included)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = module_name(path).rpartition(".")[0] if path.name != "__init__.py" else module_name(path)
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join([*anchor, base] if base else anchor)
            out.add(base)
            out.update(f"{base}.{a.name}" for a in node.names)
    return out


def modules() -> dict[str, set[str]]:
    found = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            found[module_name(path)] = imported(path)
    return found


def is_stage(name: str) -> bool:
    return name.startswith("datagen.stages.") and name.count(".") == 2


def test_the_dependency_rule_holds_for_every_module():
    mods = modules()
    stages = {m for m in mods if is_stage(m)}
    assert {"datagen.stages.meshes", "datagen.stages.scenes", "datagen.stages.train"} <= stages
    problems = []
    for mod, imports in mods.items():
        library = mod not in DRIVERS and not is_stage(mod) and mod != "datagen.stages"
        for name in sorted(imports):
            if (mod, name) in PENDING:
                continue
            if name in stages:
                problems.append(f"{mod} imports the stage {name} (reach a stage through the registry)")
            elif library and name in RUNNER_SIDE:
                problems.append(f"{mod} (a library module) imports {name} (write files through datagen.fileio)")
    assert not problems, "\n".join(problems)


def _within(name: str, modules) -> bool:
    return any(name == m or name.startswith(m + ".") for m in modules)


def test_the_core_imports_no_component_but_the_root_schema_their_config_sections():
    mods = modules()
    core = {m for m in mods if m.split(".")[0] == "datagen" and m not in DRIVERS and not is_stage(m)
            and m != "datagen.stages"}
    assert {"datagen.worker", "datagen.fileio", ROOT_SCHEMA, CONFIG_BASE} <= core
    problems = []
    for mod in sorted(core):
        for name in sorted(mods[mod]):
            if name.split(".")[0] in COMPONENTS and not (mod == ROOT_SCHEMA and _within(name, SECTIONS)):
                problems.append(f"{mod} (the shared core) imports the component module {name}")
    assert not problems, "\n".join(problems)
    assert SECTIONS <= mods[ROOT_SCHEMA] and SECTIONS <= set(mods), "every component's section nested in the root"
    # a section pulls in nothing of the project but the config base (no component library code,
    # no root schema: no cycle), and the config base nothing of the project at all
    for mod in sorted(SECTIONS | {CONFIG_BASE}):
        own = {n for n in mods[mod] if n.split(".")[0] in PACKAGES}
        allowed = {CONFIG_BASE} if mod in SECTIONS else set()
        assert all(_within(n, allowed) for n in own), f"{mod} imports {sorted(own)}"


def test_the_root_schema_loads_no_component_library_and_no_heavy_library():
    code = ("import sys, datagen.config; print(' '.join(sorted(m for m in sys.modules "
            "if m.split('.')[0] in ('meshes', 'labeling', 'training', 'numpy', 'torch', 'mujoco', 'h5py', "
            "'trimesh', 'fcl'))))")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.split() == sorted(["labeling", "labeling.config", "meshes", "meshes.config", "training",
                                       "training.config"])


def test_worker_side_and_file_io_do_not_import_the_runner():
    mods = modules()
    for mod in ("datagen.worker", "datagen.fileio", "datagen.runtime", "datagen.executors"):
        assert not mods[mod] & {"datagen.runner", "datagen.units"}, mod
    assert not mods["datagen.fileio"] & {m for m in mods if m.startswith("datagen.") and m != "datagen.fileio"}


def test_the_import_parser_sees_lazy_and_relative_imports(tmp_path, monkeypatch):
    # the checker itself: an import inside a function and a relative import are both found
    pkg = tmp_path / "datagen" / "stages"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    src = pkg / "x.py"
    src.write_text("def f():\n    from datagen.units import run_stage\n    from . import meshes\n")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    assert {"datagen.units", "datagen.units.run_stage", "datagen.stages", "datagen.stages.meshes"} <= imported(src)


def _tool(module: str, *args: str) -> subprocess.CompletedProcess:
    pytest.importorskip(module, reason=f"{module} is a dev dependency: pip install -e '.[dev]'")
    return subprocess.run([sys.executable, "-m", module, *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=600)


def test_ruff_passes():
    r = _tool("ruff", "check", "--no-cache", ".")
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-2000:]


def test_mypy_passes_on_the_core(tmp_path):
    # the files are listed in pyproject.toml ([tool.mypy] files); a fresh cache outside the checkout
    r = _tool("mypy", "--cache-dir", str(tmp_path / "mypy-cache"))
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-2000:]


def test_package_data_is_found_and_every_shipped_file_is_declared():
    # the folders found through the package (a source checkout: the top-level ones), and the
    # package-data globs of pyproject.toml cover every file in them (else a wheel lacks it)
    import fnmatch

    from datagen.resources import package_data

    tomllib = pytest.importorskip("tomllib")     # Python 3.11+

    conf, ckpt, assets = package_data("conf"), package_data("checkpoints"), package_data("assets")
    assert (conf / "config.yaml").is_file() and (ckpt / "cpn-default.pt").is_file()
    assert (assets / "franka_hand" / "collision" / "hand.stl").is_file()
    setup = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    for package, folder in (("datagen.conf", conf), ("datagen.checkpoints", ckpt)):
        assert setup["package-dir"][package] == folder.name and package in setup["packages"]
        globs = setup["package-data"][package]
        files = [p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file() and "__pycache__" not in p.parts]
        assert files
        undeclared = [f for f in files if not any(fnmatch.fnmatch(f, g) and f.count("/") == g.count("/") for g in globs)]
        assert not undeclared, f"{package}: {undeclared} are not package data in pyproject.toml"
    listed = set(setup["packages"])
    found = {module_name(p.parent) for pkg in PACKAGES for p in (ROOT / pkg).rglob("__init__.py")}
    assert found <= listed, f"sub-packages missing from [tool.setuptools] packages: {sorted(found - listed)}"
