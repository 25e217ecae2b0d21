"""docs/dataset-format.md and the schema tables agree: every dataset of every file kind is
documented in its section with the same shape and dtype."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from datagen.schema import DATASETS, EXPORT_DATASETS

DOC = Path(__file__).resolve().parents[1] / "docs" / "dataset-format.md"
SECTION = {"analysis": "analysis", "labels": "labels", "scenes": "scenes"}


def _doc_tables(section: str) -> dict[str, tuple[str, str]]:
    text = DOC.read_text()
    m = re.search(rf"<!-- section: {section} -->(.*?)<!-- end: {section} -->", text, re.S)
    assert m, f"no {section} section in {DOC.name}"
    rows = {}
    for line in m.group(1).splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) >= 3 and cells[0].startswith("`"):
            for name in re.findall(r"`([^`]+)`", cells[0]):
                rows[name] = (cells[1].replace(" ", ""), cells[2].split()[0] if cells[2] else "")
    return rows


@pytest.mark.parametrize("kind", sorted(SECTION))
def test_every_dataset_is_documented_with_its_shape_and_dtype(kind):
    doc = _doc_tables(SECTION[kind])
    for name, (shape, dtype, _) in DATASETS[kind].items():
        assert name in doc, f"{kind}: {name} is not documented"
        doc_shape, doc_dtype = doc[name]
        assert doc_shape == shape.replace(" ", ""), f"{kind}/{name}: doc shape {doc_shape}, schema {shape}"
        assert doc_dtype == dtype, f"{kind}/{name}: doc dtype {doc_dtype}, schema {dtype}"


# --- exports: each layout's table in the "External readers" section
EXPORT_SECTION = {"acronym": "export-acronym", "scenes": "export-scenes"}


@pytest.mark.parametrize("fmt", sorted(EXPORT_SECTION))
def test_every_export_field_is_documented_with_its_shape_and_dtype(fmt):
    doc = _doc_tables(EXPORT_SECTION[fmt])
    for name, (shape, dtype, _) in EXPORT_DATASETS[fmt].items():
        assert name in doc, f"export {fmt}: {name} is not documented"
        assert doc[name] == (shape.replace(" ", ""), dtype), f"export {fmt}/{name}: doc {doc[name]}, schema {shape} {dtype}"


# --- the README: its quickstart runs as written, its Python examples run, its links resolve
README = DOC.parents[1] / "README.md"


def _blocks(text: str, lang: str) -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", text, re.S)


def test_readme_has_a_table_of_contents_whose_links_resolve():
    import unicodedata

    text = README.read_text()
    assert "## Contents" in text.split("## Quickstart")[0]
    anchors = set()
    for h in re.findall(r"^#{2,3} (.+)$", text, re.M):
        a = unicodedata.normalize("NFKD", h).lower()
        a = re.sub(r"[^\w\- ]", "", a).replace(" ", "-")
        anchors.add(a)
    for target in re.findall(r"\]\(#([^)]+)\)", text):
        assert target in anchors, f"README links to #{target}, which no heading makes"
    for path in re.findall(r"\]\((?!https?:|#)([^)#]+)", text):
        assert (README.parent / path).exists(), f"README links to {path}, which does not exist"
    results = DOC.parent / "results.md"
    for path in re.findall(r"\]\((?!https?:|#)([^)#]+)", results.read_text()):
        assert (results.parent / path).exists(), f"docs/results.md links to {path}"
    assert (README.parent / "LICENSE").read_text().count("Apache License") >= 1
    cff = (README.parent / "CITATION.cff").read_text()
    assert "cff-version: 1.2.0" in cff and "Volumetric-based Contact Point Detection for 7-DoF Grasping" in cff


def _quickstart() -> list[str]:
    text = README.read_text()
    block = text.split("<!-- quickstart -->", 1)[1]
    (code,) = _blocks(block, "bash")[:1]
    cmds = [l for l in code.splitlines() if l.strip() and not l.lstrip().startswith("#")]
    assert len(cmds) == 5 and all(c.startswith("python ") for c in cmds), cmds
    return cmds


@pytest.fixture(scope="module")
def quickstart_folder(tmp_path_factory):
    """A folder where the README's quickstart has run, command by command, as written (with
    this interpreter for ``python``)."""
    import subprocess
    import sys

    here = tmp_path_factory.mktemp("quickstart")
    for cmd in _quickstart():
        proc = subprocess.run(
            ["bash", "-c", f'python() {{ "{sys.executable}" "$@"; }}; {cmd}'],
            cwd=here,
            capture_output=True,
            text=True,
            timeout=900,
        )
        assert proc.returncode == 0, f"{cmd}\n{proc.stdout[-2000:]}\n{proc.stderr[-3000:]}"
        assert not [l for l in proc.stderr.splitlines() if l.startswith("error:")], proc.stderr[-2000:]
    return here, proc.stdout


@pytest.mark.slow
def test_the_quickstart_runs_as_written(quickstart_folder):
    here, last = quickstart_folder
    out = here / "outputs"
    for f in (
        "scenes/demo/index.json",
        "train/cpn/checkpoints/best.pt",
        "train/cpn/metrics.jsonl",
        "eval/default/results.json",
        "export/acronym/demo",
    ):
        assert (out / f).exists(), f
    for folder in ("meshes/demo", "analysis/demo", "labels/demo", "scenes/demo", "train/cpn", "eval/default"):
        assert (out / folder / "config.json").is_file() and (out / folder / "run.json").is_file(), folder
    n, keys = last.split(" ", 1)
    assert int(n) > 0 and "tsdf" in keys and "label" in keys


@pytest.mark.slow
def test_the_readme_python_examples_run(quickstart_folder, monkeypatch, capsys):
    here, _ = quickstart_folder
    monkeypatch.chdir(here)
    blocks = _blocks(README.read_text(), "python")
    assert len(blocks) >= 5
    for code in blocks:
        exec(compile(code, "README.md", "exec"), {"__name__": "__readme__"})
    printed = capsys.readouterr().out.splitlines()
    assert len(printed) >= len(blocks)


def test_import_datagen_loads_no_heavy_library():
    import subprocess
    import sys

    code = (
        "import sys, datagen; datagen.__version__; print(' '.join(sorted(m for m in sys.modules "
        "if m.split('.')[0] in ('torch', 'h5py', 'mujoco', 'numpy', 'hydra', 'training', 'trimesh'))))"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=README.parent)
    assert r.returncode == 0 and r.stdout.split() == [], (r.stdout, r.stderr[-2000:])
