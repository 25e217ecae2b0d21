"""Faults a hostile or careless user causes: killed drivers, damaged outputs, two runs into one
folder, values that pass a type check but break the run, datasets that disagree with their
index, inputs that point outside their folder."""
from __future__ import annotations

import json
import re
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from datagen.__main__ import UsageError, compose
from datagen.config import Config, ConfigError, validate
from datagen import executors, units
from datagen.units import Manifest, Unit, run_stage
from tests import unit_fns
from tests.unit_fns import write_random

ROOT = Path(__file__).resolve().parents[1]


def _cfg(executor="serial", **kw) -> Config:
    cfg = Config()
    cfg.executor.name = executor
    cfg.executor.workers = 2
    cfg.progress = False
    for k, v in kw.items():
        setattr(cfg, k, v)
    return cfg


def _units(d: Path, n=4, suffix="json", **payload):
    return [Unit(id=f"u{i}", output=str(d / f"u{i}.{suffix}"), payload=dict(payload)) for i in range(n)]


def _rows(d: Path, unit=None):
    return [r for r in Manifest(d / "manifest.jsonl").read() if unit is None or r["unit"] == unit]


# ----------------------------------------------------------------------------- no orphans
def _children(pid: int) -> set:
    """Every descendant of ``pid`` (from /proc)."""
    parents = {}
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                stat = (p / "stat").read_text()
            except OSError:
                continue
            ppid = int(stat.rpartition(")")[2].split()[1])
            parents.setdefault(ppid, set()).add(int(p.name))
    out, todo = set(), [pid]
    while todo:
        for c in parents.get(todo.pop(), ()):
            if c not in out:
                out.add(c)
                todo.append(c)
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[0]
    except OSError:
        return False
    return state != "Z"


DRIVER = """
import sys
from pathlib import Path
from datagen.config import Config
from datagen.units import Unit, run_stage
from tests.unit_fns import slow_write

out = Path(sys.argv[1])
cfg = Config()
cfg.executor.name, cfg.executor.workers, cfg.progress = "process", 2, False
units = [Unit(id=f"u{i}", output=str(out / f"u{i}.json"), payload={"sleep": float(sys.argv[2])}) for i in range(4)]
run_stage("t", cfg, units, slow_write, out)
"""


def _start_driver(out: Path, sleep: float) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen([sys.executable, "-c", DRIVER, str(out), str(sleep)], cwd=ROOT, env=env)


def _wait_for_workers(proc, n=2, timeout=60.0) -> set:
    t = time.monotonic()
    while time.monotonic() - t < timeout:
        kids = _children(proc.pid)
        if len(kids) >= n:
            time.sleep(1.5)          # let them import and start their units
            return _children(proc.pid)
        time.sleep(0.2)
    raise AssertionError("the driver started no workers")


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc")
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_no_worker_outlives_a_killed_driver(sig, tmp_path):
    proc = _start_driver(tmp_path, sleep=60)
    kids = _wait_for_workers(proc)
    try:
        os.kill(proc.pid, sig)
        proc.wait(timeout=10)
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and any(_alive(k) for k in kids):
            time.sleep(0.1)
        survivors = [k for k in kids if _alive(k)]
        assert not survivors, f"processes {survivors} outlived their driver"
    finally:
        for k in kids:
            try:
                os.kill(k, signal.SIGKILL)
            except ProcessLookupError:
                pass


def test_an_output_no_manifest_records_is_redone_and_counted(tmp_path):
    """A worker that finished after its driver died leaves an output without a manifest line."""
    cfg = _cfg()
    run_stage("t", cfg, _units(tmp_path), write_random, tmp_path)
    before = (tmp_path / "u1.json").read_bytes()
    lines = (tmp_path / "manifest.jsonl").read_text().splitlines()
    (tmp_path / "manifest.jsonl").write_text("".join(l + "\n" for l in lines if '"u1"' not in l))
    s = run_stage("t", cfg, _units(tmp_path), write_random, tmp_path)
    assert (s.ok, s.done_before, s.redone) == (1, 3, 1)
    assert s.counts == {"numbers": 16}, "the summary must describe every output"
    assert [r["status"] for r in _rows(tmp_path, "u1")] == ["redo", "ok"]
    assert "no manifest line" in _rows(tmp_path, "u1")[0]["error"]
    assert (tmp_path / "u1.json").read_bytes() == before      # same seed, same bytes


# ----------------------------------------------------------------------------- resume checks
@pytest.mark.parametrize("damage", ["truncate", "flip"])
def test_resume_redoes_a_damaged_output_and_says_why(damage, tmp_path):
    cfg = _cfg()
    run_stage("t", cfg, _units(tmp_path, suffix="h5"), unit_fns.write_h5, tmp_path)
    target = tmp_path / "u2.h5"
    good = target.read_bytes()
    assert _rows(tmp_path, "u2")[0]["sha256"]
    if damage == "truncate":
        target.write_bytes(good[:1000])
    else:
        bad = bytearray(good)
        bad[len(bad) // 2] ^= 0xFF
        target.write_bytes(bytes(bad))
    s = run_stage("t", cfg, _units(tmp_path, suffix="h5"), unit_fns.write_h5, tmp_path)
    assert (s.ok, s.done_before, s.redone, s.failed) == (1, 3, 1, 0)
    assert s.counts == {"numbers": 4 * 256}
    redo = [r for r in _rows(tmp_path, "u2") if r["status"] == "redo"]
    assert len(redo) == 1 and str(target) in redo[0]["error"]
    assert ("checksum" if damage == "flip" else "does not open") in redo[0]["error"]
    assert target.read_bytes() == good
    assert (tmp_path / ".u2.h5.rejected").is_file(), "the damaged output is set aside, not deleted"


def test_every_failed_attempt_has_its_manifest_line(tmp_path):
    cfg = _cfg()
    cfg.executor.retries = 2
    units = _units(tmp_path, 2) + [Unit(id="doomed", output=str(tmp_path / "d.json"), payload={"always_fail": True})]
    s = run_stage("t", cfg, units, write_random, tmp_path)
    assert s.failed == 1
    assert [(r["attempt"], r["status"]) for r in _rows(tmp_path, "doomed")] == [(1, "retried"), (2, "retried"),
                                                                                 (3, "failed")]


# ----------------------------------------------------------------------------- one writer
def test_a_second_run_into_the_same_folder_fails_naming_the_holder(tmp_path):
    proc = _start_driver(tmp_path, sleep=3)
    try:
        t = time.monotonic()
        while not (tmp_path / ".lock").is_file() and time.monotonic() - t < 60:
            time.sleep(0.1)
        _wait_for_workers(proc)
        temporaries = sorted(p.name for p in tmp_path.glob(".*.tmp-*"))
        with pytest.raises(units.OutputLocked, match=rf"pid {proc.pid} on this host"):
            run_stage("t", _cfg(), _units(tmp_path), write_random, tmp_path)
        # the refused run swept nothing of the live run's
        assert all((tmp_path / n).exists() or (tmp_path / n.split(".tmp-")[0][1:]).exists() for n in temporaries)
        assert proc.wait(timeout=60) == 0
    finally:
        proc.kill()
    assert not (tmp_path / ".lock").exists()
    assert all(r["status"] == "ok" for r in _rows(tmp_path))


def test_a_stale_lock_is_taken_over_and_only_dead_writers_temporaries_are_swept(tmp_path):
    (tmp_path / ".lock").write_text(json.dumps({"pid": 999999999, "host": units.HOST, "stage": "t"}))
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        mine = tmp_path / f".u0.json.tmp-{live.pid}-abcd"
        dead = tmp_path / ".u1.json.tmp-999999999-abcd"
        mine.write_text("being written")
        dead.write_text("half")
        s = run_stage("t", _cfg(), _units(tmp_path), write_random, tmp_path)
        assert s.ok == 4
        assert mine.exists() and not dead.exists()
        assert not (tmp_path / ".lock").exists()
    finally:
        live.kill()


def test_a_lock_of_another_host_is_never_taken_over(tmp_path):
    (tmp_path / ".lock").write_text(json.dumps({"pid": 1, "host": "elsewhere", "stage": "t", "started": "x"}))
    with pytest.raises(units.OutputLocked, match=r"host 'elsewhere'.*delete"):
        units.OutputLock(tmp_path, "t").acquire()


# ----------------------------------------------------------------------------- values
@pytest.mark.parametrize("overrides, key", [
    (["objects.max_size_m=nan"], "objects.max_size_m"),
    (["gripper.finger_base_z_m=nan"], "gripper.finger_base_z_m"),
    (["scenes.drop_offset_m=[nan,0]"], "scenes.drop_offset_m[0]"),
    (["camera.target_z_m=inf"], "camera.target_z_m"),
    (["eval.camera_offset_m=[0.05,0,nan]"], "eval.camera_offset_m[2]"),
    (["objects.count=99999999999999999999"], "objects.count"),
    (["executor.workers=100000"], "executor.workers"),
    (["volume.voxel_size_m=0.0001"], "volume.voxel_size_m"),
    (["camera.width=100000", "camera.height=100000"], "camera.width"),
    (["stage=scenes", "camera=small"], "volume.keep_after"),
    (["objects.name=../outside"], "objects.name"),
    (["eval.name=/abs/path"], "eval.name"),
    (["train.name=a/b"], "train.name"),
])
def test_values_that_would_break_the_run_are_refused_naming_the_key(overrides, key):
    with pytest.raises(UsageError, match="^" + re.escape(key) + ": "):
        compose(overrides)


def test_memory_refusal_gives_the_figure():
    with pytest.raises(UsageError, match=r"needs about [\d,]+ MB, above executor.max_unit_memory_mb=8192"):
        compose(["volume.voxel_size_m=0.0001"])


def test_every_float_field_of_every_section_is_checked_finite():
    """Generic: a float field added to any section later is covered too."""
    from dataclasses import fields, is_dataclass

    checked = 0
    for sec in fields(Config):
        sub = getattr(Config(), sec.name)
        if not is_dataclass(sub):
            continue
        for f in fields(sub):
            if isinstance(getattr(sub, f.name), float):
                cfg = Config()
                setattr(getattr(cfg, sec.name), f.name, float("nan"))
                with pytest.raises(ConfigError, match=rf"^{sec.name}.{f.name}: must be a finite number"):
                    validate(cfg)
                checked += 1
    assert checked > 50


def test_local_workers_are_capped_by_units_and_cores():
    cfg = _cfg("process")
    cfg.executor.workers = 4000
    ex = executors.make_executor(cfg.executor, 3)
    assert ex.workers == 3
    ex = executors.make_executor(cfg.executor, 10**6)
    assert ex.workers <= 2 * (os.cpu_count() or 1)
