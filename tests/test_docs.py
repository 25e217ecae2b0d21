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
