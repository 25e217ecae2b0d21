"""The whole data pipeline end to end: the tiny run, and the embedded default as `python -m datagen`."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import h5py
import pytest

from datagen.__main__ import main
from datagen.schema import check_file
from tests.conftest import TINY_PIPELINE

ROOT = Path(__file__).resolve().parents[1]


def test_tiny_pipeline_outputs_every_stage(tiny_dataset):
    cat = json.loads((tiny_dataset / "meshes" / "demo" / "catalog.json").read_text())
    ids = [o["id"] for o in cat["objects"]]
    assert len(ids) == 2
    for stage, kind in (("analysis", "analysis"), ("labels", "labels")):
        for oid in ids:
            with h5py.File(tiny_dataset / stage / "demo" / f"{oid}.h5", "r") as f:
                check_file(f, kind)
    index = json.loads((tiny_dataset / "scenes" / "demo" / "index.json").read_text())
    assert index["totals"]["scenes"] == 2 and len(index["shards"]) == 2
    for stage in ("meshes", "analysis", "labels", "scenes"):
        rows = [json.loads(l) for l in (tiny_dataset / stage / "demo" / "manifest.jsonl").read_text().splitlines()]
        assert rows and all(r["status"] == "ok" for r in rows)
        assert json.loads((tiny_dataset / stage / "demo" / "config.json").read_text())["config_hash"]


def test_rerun_skips_everything_and_reports_the_same_dataset(tiny_dataset, capsys):
    assert main([f"out={tiny_dataset}", *TINY_PIPELINE]) == 0
    out = capsys.readouterr().out
    assert "0 ok, 2 already done" in out  # meshes: nothing redone
    assert "2 in 2 shard(s)" in out  # the summary still describes the whole dataset


@pytest.mark.slow
def test_embedded_default_runs_as_the_readme_says(tmp_path):
    """`python -m datagen` with no arguments (here only out= moved to a temporary folder)."""
    proc = subprocess.run(
        [sys.executable, "-m", "datagen", f"out={tmp_path}"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=900,
        env={**__import__("os").environ, "CI": "true"},
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "== dataset 'demo'" in proc.stdout and "positive" in proc.stdout
    index = json.loads((tmp_path / "scenes" / "demo" / "index.json").read_text())
    assert index["totals"]["scenes"] >= 1
    assert index["totals"]["pairs_by_kind"]["positive"] > 0
