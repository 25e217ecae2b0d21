"""Faults at cluster scale: temporaries on a folder shared by several hosts, a lost manifest,
units over their time limit, workers killed as the OOM killer would, a full disk, hostile input
files, and a real multi-node Ray cluster on loopback losing a node or its driver mid-stage."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from datagen.fileio import HOST, host_tag, tmp_name, tmp_writer
from datagen.units import Manifest, Unit, run_stage
from tests.unit_fns import runner_cfg, write_random

ROOT = Path(__file__).resolve().parents[1]


def _units(d: Path, n=4, suffix="json", **payload):
    return [Unit(id=f"u{i}", output=str(d / f"u{i}.{suffix}"), payload=dict(payload)) for i in range(n)]


def _rows(d: Path, unit=None):
    return [r for r in Manifest(d / "manifest.jsonl").read() if unit is None or r["unit"] == unit]


# ----------------------------------------------------------------------------- temporaries
def test_a_temporary_names_its_host_and_pid():
    t = tmp_name("/data/run/shard-00001.h5")
    assert t.name.startswith(f".shard-00001.h5.tmp-{host_tag(HOST)}-{os.getpid()}-")
    assert tmp_writer(t.name) == (host_tag(HOST), os.getpid())
    assert tmp_writer(".x.h5.tmp-node-7.cluster.local-4242-abcd1234") == ("node-7.cluster.local", 4242)
    assert tmp_writer(".x.h5.tmp-4242-abcd1234") == (None, 4242)       # the older host-less form
    assert tmp_writer("x.h5") is None


def test_only_temporaries_of_known_dead_holders_are_swept(tmp_path):
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        me = host_tag(HOST)
        files = {
            "this host, dead pid": (f".u0.json.tmp-{me}-999999999-aaaa", False),
            "this host, live pid": (f".u1.json.tmp-{me}-{live.pid}-bbbb", True),
            # another node's live pid may be any number here: never judged by this host's pids
            "other host, recent": (".u2.json.tmp-node-b-999999999-cccc", True),
            "other host, old": (".u3.json.tmp-node-b-999999998-dddd", False),
            "host-less, recent": (".u0.json.tmp-999999997-eeee", True),
        }
        for name, _ in files.values():
            (tmp_path / name).write_text("half")
        old = time.time() - 7200
        os.utime(tmp_path / files["other host, old"][0], (old, old))
        cfg = runner_cfg()
        cfg.executor.foreign_tmp_age_s = 3600.0
        s = run_stage("t", cfg, _units(tmp_path), write_random, tmp_path)
        assert s.ok == 4
        for what, (name, kept) in files.items():
            assert (tmp_path / name).exists() == kept, what
        # 0: another host's temporary is never swept, however old
        for what, (name, kept) in files.items():
            (tmp_path / name).write_text("half")
            os.utime(tmp_path / name, (old, old))
        cfg.executor.foreign_tmp_age_s = 0.0
        run_stage("t", cfg, _units(tmp_path), write_random, tmp_path)
        assert (tmp_path / files["other host, old"][0]).exists()
        assert (tmp_path / files["other host, recent"][0]).exists()
        assert not (tmp_path / files["this host, dead pid"][0]).exists()
    finally:
        live.kill()
        live.wait()


# ----------------------------------------------------------------------------- a lost manifest
def _stage_args(out: Path, stage: str):
    from tests.conftest import TINY_PIPELINE

    return [f"stage={stage}", f"out={out}", *TINY_PIPELINE]


def _copy_dataset(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst, symlinks=True)
    for lock in dst.rglob(".lock"):
        lock.unlink()
    return dst


def test_label_without_its_manifest_adopts_checked_outputs_and_redoes_the_rest(tiny_dataset, tmp_path, capsys):
    import h5py

    from datagen.__main__ import main

    out = _copy_dataset(tiny_dataset, tmp_path / "run")
    folder = out / "labels" / "demo"
    files = sorted(folder.glob("*.h5"))
    assert len(files) == 2
    before = {p.name: p.read_bytes() for p in files}
    (folder / "manifest.jsonl").unlink()
    with h5py.File(files[1], "r+") as f:       # another config's output cannot be adopted
        f.attrs["config_hash"] = "0" * 16
    capsys.readouterr()
    assert main(_stage_args(out, "label")) == 0
    said = capsys.readouterr().out
    assert "1 output(s) with no manifest record adopted" in said and "1 re-done" in said, said
    rows = {r["unit"]: r for r in Manifest(folder / "manifest.jsonl").read()}
    adopted = [u for u, r in rows.items() if r.get("adopted")]
    assert adopted == [files[0].stem] and rows[files[0].stem]["status"] == "done"
    assert rows[files[1].stem]["status"] == "ok"
    assert any(r["status"] == "redo" and "stage hash" in r["error"] for r in Manifest(folder / "manifest.jsonl").read())
    assert files[0].read_bytes() == before[files[0].name], "an adopted output is not rewritten"
    with h5py.File(files[1], "r") as f:
        assert f.attrs["config_hash"] != "0" * 16


def test_scenes_with_a_cut_manifest_adopt_shards_matching_their_index(tiny_dataset, tmp_path, capsys):
    from datagen.__main__ import main

    out = _copy_dataset(tiny_dataset, tmp_path / "run")
    folder = out / "scenes" / "demo"
    shards = sorted(folder.glob("shard-*.h5"))
    assert len(shards) == 2
    # the manifest cut in the middle of its first line (a driver killed while writing it)
    (folder / "manifest.jsonl").write_text((folder / "manifest.jsonl").read_text()[:40])
    raw = bytearray(shards[1].read_bytes())        # a flipped byte the index's sha256 catches
    raw[-200] ^= 0xFF
    shards[1].write_bytes(bytes(raw))
    mtime = shards[0].stat().st_mtime_ns
    capsys.readouterr()
    assert main(_stage_args(out, "scenes")) == 0
    said = capsys.readouterr().out
    assert "1 output(s) with no manifest record adopted" in said and "1 re-done" in said, said
    rows = Manifest(folder / "manifest.jsonl").read()
    done = [r for r in rows if r.get("adopted")]
    assert [r["unit"] for r in done] == [shards[0].stem] and done[0]["checksum_checked"]
    redo = [r for r in rows if r["status"] == "redo"]
    assert len(redo) == 1 and redo[0]["unit"] == shards[1].stem
    assert shards[0].stat().st_mtime_ns == mtime
    assert main(["stage=verify", f"data={folder}", f"out={tmp_path / 'v'}", "executor=serial", "progress=false"]) == 0
