"""The code's structure: the dependency rule of docs/architecture.md, the linter, the formatter and
the type check (the same three the pre-commit hooks run).

The rule, checked on the imports (``ast``) of every module of the four packages (module-level
imports, imports inside functions and ``importlib.import_module`` with a literal name, all counted):

* the graph of project-internal imports has no cycle (no strongly connected component of more
  than one module); a failure prints one circle of each;
* every import points down the layer table core -> components -> exports -> drivers (the runner
  side, stages and the CLI), and no component (meshes, labeling, training) imports another;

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
# modules allowed to import the runner side: the stages, the runner side itself, the command line
# (__main__, cli: one run, hydra_cli: Hydra's flags and sweeps) and the Python API (datagen.api, which sits above the library like the CLI)
DRIVERS = RUNNER_SIDE | {"datagen.__main__", "datagen.cli", "datagen.hydra_cli", "datagen.api"}
# Known exceptions while a rework is under way; each entry names the import to be removed.
PENDING: set[tuple[str, str]] = set()
COMPONENTS = ("meshes", "labeling", "training")
ROOT_SCHEMA = "datagen.config"  # nests every component's section
SECTIONS = {f"{c}.config" for c in COMPONENTS}  # a component's own config section
CONFIG_BASE = "datagen.configbase"  # what every section is built from


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def _import_module_literal(node: ast.AST) -> str | None:
    """The module of ``importlib.import_module("a.b")`` (or ``import_module("a.b")``) with a
    literal name, else None."""
    if not isinstance(node, ast.Call) or not node.args or not isinstance(node.args[0], ast.Constant):
        return None
    f = node.func
    named = (isinstance(f, ast.Attribute) and f.attr == "import_module") or (isinstance(f, ast.Name) and f.id == "import_module")
    return node.args[0].value if named and isinstance(node.args[0].value, str) else None


def imported(path: Path) -> set[str]:
    """Every module an import statement of ``path`` names (``from a import b`` gives ``a`` and
    ``a.b``, since b may be a module), at any depth (lazy imports inside functions included), and
    every module ``importlib.import_module`` is called with by a literal name."""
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
        elif (name := _import_module_literal(node)) is not None:
            out.add(name)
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
    core = {m for m in mods if m.split(".")[0] == "datagen" and m not in DRIVERS and not is_stage(m) and m != "datagen.stages"}
    assert {"datagen.workunit", "datagen.fileio", ROOT_SCHEMA, CONFIG_BASE} <= core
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
    code = (
        "import sys, datagen.config; print(' '.join(sorted(m for m in sys.modules "
        "if m.split('.')[0] in ('meshes', 'labeling', 'training', 'numpy', 'torch', 'mujoco', 'h5py', "
        "'trimesh', 'fcl'))))"
    )
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.split() == sorted(["labeling", "labeling.config", "meshes", "meshes.config", "training", "training.config"])


def test_worker_side_and_file_io_do_not_import_the_runner():
    mods = modules()
    for mod in ("datagen.workunit", "datagen.fileio", "datagen.runtime", "datagen.executors"):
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


# ----------------------------------------------------------------------------- the import graph
def project_edges(mods: dict[str, set[str]]) -> dict[str, set[str]]:
    """The graph of project-internal imports: each module -> the project modules it imports (every
    kind counted: module level, inside functions, ``importlib.import_module`` with a literal name).
    A name resolves to the longest project module it starts with (``from a import b`` is a.b when
    a.b is a module, else a); a module's import of itself (``from . import x`` in a package) is not
    an edge."""
    edges: dict[str, set[str]] = {}
    for mod, names in mods.items():
        out = set()
        for name in names:
            while name and name not in mods:
                name = name.rpartition(".")[0]
            if name and name != mod:
                out.add(name)
        edges[mod] = out
    return edges


def strongly_connected(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (or one importing itself)
    (Tarjan, iterative), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    out = []
    for root in sorted(edges):
        if root in index:
            continue
        work = [(root, iter(sorted(edges[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(edges[w]))))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1 or v in edges[v]:
                    out.append(sorted(comp))
    return out


def a_cycle(edges: dict[str, set[str]], comp: list[str]) -> list[str]:
    """One circle through a component's first module: a -> b -> ... -> a (breadth first)."""
    start, members = comp[0], set(comp)
    prev: dict[str, str] = {}
    frontier = [start]
    while frontier:
        nxt = []
        for v in frontier:
            for w in sorted(edges[v] & members):
                if w == start:
                    path = [v]
                    while path[-1] != start:
                        path.append(prev[path[-1]])
                    return [start, *reversed(path[:-1]), start] if len(path) > 1 else [start, v, start]
                if w not in prev:
                    prev[w] = v
                    nxt.append(w)
        frontier = nxt
    return comp


def test_the_import_graph_has_no_cycle():
    edges = project_edges(modules())
    assert sum(map(len, edges.values())) > 250, "the graph should hold every project import"
    cycles = [" -> ".join(a_cycle(edges, c)) for c in strongly_connected(edges)]
    assert not cycles, "import cycles (every import counted, lazy ones too):\n" + "\n".join(cycles)


def test_the_cycle_check_finds_a_cycle_through_a_function_level_and_an_importlib_import(tmp_path, monkeypatch):
    # the checker itself: a circle closed by a lazy import and one closed by importlib are both found
    pkg = tmp_path / "training"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from training import b\n")
    (pkg / "b.py").write_text("def f():\n    from training.a import x\n")
    (pkg / "c.py").write_text("import importlib\nM = importlib.import_module('training.d')\n")
    (pkg / "d.py").write_text("from training.c import M\n")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    mods = {module_name(p): imported(p) for p in sorted(pkg.rglob("*.py"))}
    edges = project_edges(mods)
    assert strongly_connected(edges) == [["training.a", "training.b"], ["training.c", "training.d"]]
    assert a_cycle(edges, ["training.a", "training.b"]) == ["training.a", "training.b", "training.a"]


# The layers of docs/architecture.md, lowest first: a module imports only modules of its own layer
# or below. core: the shared library of datagen with every component's config section (which the
# root schema nests); components: meshes, labeling, training; exports: datagen/exports (readers of
# other projects' formats, built from the core and the components); drivers: the runner side, the
# stage registry and stages, the CLI.
LAYERS = ("core", "components", "exports", "drivers")
# Known exceptions to the layer table while a rework is under way, each the import to be removed.
LAYER_PENDING: set[tuple[str, str]] = set()


def layer(mod: str) -> str:
    top = mod.split(".")[0]
    if mod in DRIVERS or mod == "datagen.stages" or is_stage(mod):
        return "drivers"
    if mod == "datagen.exports" or mod.startswith("datagen.exports."):
        return "exports"
    if top in COMPONENTS and mod not in SECTIONS and mod != top:
        return "components"
    return "core"


def test_every_import_points_down_the_layer_table():
    edges = project_edges(modules())
    assert {layer(m) for m in edges} == set(LAYERS)
    problems = [
        f"{m} ({layer(m)}) imports {n} ({layer(n)})"
        for m in sorted(edges)
        for n in sorted(edges[m])
        if LAYERS.index(layer(n)) > LAYERS.index(layer(m)) and (m, n) not in LAYER_PENDING
    ]
    assert not problems, "\n".join(problems)
    assert all(n in edges[m] for m, n in LAYER_PENDING), "a pending exception is gone: drop it from LAYER_PENDING"


def test_no_component_imports_another():
    # meshes, labeling and training share only through the core (datagen's library, e.g. the
    # object catalog datagen.catalog); a component's config section is core (nested by the root)
    edges = project_edges(modules())
    problems = [
        f"{m} imports {n}"
        for m in sorted(edges)
        for n in sorted(edges[m])
        if layer(m) == layer(n) == "components" and m.split(".")[0] != n.split(".")[0]
    ]
    assert not problems, "\n".join(problems)


def _tool(module: str, *args: str) -> subprocess.CompletedProcess:
    pytest.importorskip(module, reason=f"{module} is a dev dependency: pip install -e '.[dev]'")
    return subprocess.run([sys.executable, "-m", module, *args], cwd=ROOT, capture_output=True, text=True, timeout=600)


def test_ruff_passes():
    r = _tool("ruff", "check", "--no-cache", ".")
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-2000:]


def test_the_tree_is_formatted():
    r = _tool("ruff", "format", "--no-cache", "--check", ".")
    assert r.returncode == 0, "run `ruff format .`:\n" + r.stdout[-4000:] + r.stderr[-2000:]


def test_mypy_passes_on_every_package(tmp_path):
    # the packages are listed in pyproject.toml ([tool.mypy] files); a fresh cache outside the checkout
    tomllib = pytest.importorskip("tomllib")  # Python 3.11+
    files = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["mypy"]["files"]
    assert sorted(files) == sorted(PACKAGES), "mypy checks every package"
    r = _tool("mypy", "--cache-dir", str(tmp_path / "mypy-cache"))
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-2000:]


def test_the_pre_commit_hooks_run_the_suite_s_linter_formatter_and_type_check():
    yaml = pytest.importorskip("yaml")
    config = yaml.safe_load((ROOT / ".pre-commit-config.yaml").read_text())
    hooks = {h["id"]: h for repo in config["repos"] for h in repo["hooks"]}
    assert set(hooks) >= {"ruff", "ruff-format", "mypy"}
    assert hooks["ruff"]["entry"].split()[:4] == ["python", "-m", "ruff", "check"]
    assert hooks["ruff-format"]["entry"].split()[:4] == ["python", "-m", "ruff", "format"]
    assert hooks["mypy"]["entry"].split()[:3] == ["python", "-m", "mypy"] and hooks["mypy"]["pass_filenames"] is False


def test_package_data_is_found_and_every_shipped_file_is_declared():
    # the folders found through the package (a source checkout: the top-level ones), and the
    # package-data globs of pyproject.toml cover every file in them (else a wheel lacks it)
    import fnmatch

    from datagen.resources import package_data

    tomllib = pytest.importorskip("tomllib")  # Python 3.11+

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
