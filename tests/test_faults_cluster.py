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
