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


# ----------------------------------------------------------------------------- time limits
def _gone(pid: int, wait_s: float = 5.0) -> bool:
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline:
        try:
            state = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[0]
        except OSError:
            return True
        if state == "Z":
            return True
        time.sleep(0.05)
    return False


@pytest.mark.parametrize("executor", ["process", pytest.param("ray", marks=pytest.mark.slow)])
def test_a_unit_over_its_time_limit_is_stopped_recorded_and_the_stage_goes_on(executor, tmp_path):
    from tests import fault_fns

    cfg = runner_cfg(executor)
    cfg.executor.unit_timeout_s = 4.0 if executor == "process" else 15.0   # a Ray worker starts slower
    cfg.executor.retries = 2
    units = _units(tmp_path, 5)
    units[1] = Unit(id="u1", output=str(tmp_path / "u1.json"), payload={"hang": str(tmp_path / "stuck.pid")})
    t = time.monotonic()
    s = run_stage("t", cfg, units, fault_fns.hang_or_write, tmp_path)
    assert time.monotonic() - t < 60, "the stuck unit held the stage"
    assert (s.ok, s.failed) == (4, 1)
    assert s.failures[0][0] == "u1" and "UnitTimeout" in s.failures[0][1] and "unit_timeout_s=" in s.failures[0][1]
    rows = _rows(tmp_path, "u1")
    assert [(r["attempt"], r["status"]) for r in rows] == [(1, "failed")], "a timed-out unit is not retried"
    assert _gone(int((tmp_path / "stuck.pid").read_text())), "the stuck worker was killed"
    assert sorted(p.name for p in tmp_path.glob("u*.json")) == ["u0.json", "u2.json", "u3.json", "u4.json"]


@pytest.mark.slow
def test_coacd_on_a_pathological_mesh_is_stopped_by_the_time_limit(tmp_path, capsys):
    """A real CoACD run (native code, minutes with these settings) is stopped at the limit; the
    convex object of the same set is converted."""
    import trimesh

    from datagen.__main__ import main

    src = tmp_path / "objects"
    src.mkdir()
    trimesh.creation.box([0.04, 0.05, 0.06]).export(src / "box.obj")
    trimesh.creation.torus(0.04, 0.012, major_sections=64, minor_sections=32).export(src / "torus.obj")
    out = tmp_path / "out"
    t = time.monotonic()
    code = main(["stage=meshes", "objects=folder", f"objects.path={src}", "objects.name=mine", f"out={out}",
                 "objects.coacd_threshold=0.01", "objects.coacd_max_hulls=64", "objects.coacd_mcts_iterations=400",
                 "objects.coacd_resolution=20000", "objects.coacd_preprocess_resolution=100", "objects.coacd_cache=false",
                 "executor=process", "executor.workers=2", "executor.unit_timeout_s=25", "progress=false"])
    assert time.monotonic() - t < 90
    assert code == 1
    rows = {r["unit"]: r for r in Manifest(out / "meshes" / "mine" / "manifest.jsonl").read()}
    torus = [r for u, r in rows.items() if "torus" in u]
    box = [r for u, r in rows.items() if "box" in u]
    assert torus[0]["status"] == "failed" and torus[0]["error"].startswith("UnitTimeout"), torus
    assert box[0]["status"] == "ok"
    assert "FAILED" in capsys.readouterr().out


# ----------------------------------------------------------------------------- killed workers
@pytest.mark.parametrize("executor", ["process", pytest.param("ray", marks=pytest.mark.slow)])
def test_a_worker_killed_as_by_the_oom_killer_is_recorded_retried_then_failed_by_name(executor, tmp_path):
    from tests import fault_fns

    cfg = runner_cfg(executor)
    cfg.executor.retries = 2
    counts = tmp_path / "kills"
    units = _units(tmp_path, 4)
    units[0] = Unit(id="u0", output=str(tmp_path / "u0.json"), payload={"kills": 1, "count_dir": str(counts)})
    units[3] = Unit(id="u3", output=str(tmp_path / "u3.json"), payload={"kills": -1, "count_dir": str(counts)})
    s = run_stage("t", cfg, units, fault_fns.sigkilled, tmp_path)
    assert (s.ok, s.failed) == (3, 1) and not s.success
    assert s.failures[0][0] == "u3"
    rows = _rows(tmp_path, "u3")
    assert [(r["attempt"], r["status"]) for r in rows] == [(1, "retried"), (2, "retried"), (3, "failed")]
    if executor == "process":
        assert all("SIGKILL" in r["error"] and "u3" in r["error"] for r in rows), rows
    assert len(list(counts.glob("u3.*"))) == 3, "run exactly 1 + executor.retries times"
    assert [r["status"] for r in _rows(tmp_path, "u0")] == ["retried", "ok"]
    # the others ran once each, on workers the killed ones did not take down
    for u in ("u1", "u2"):
        assert [r["status"] for r in _rows(tmp_path, u)] == ["ok"]


# ----------------------------------------------------------------------------- a full disk
def _digest(folder: Path) -> str:
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "dataset_digest.py"), str(folder)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout.strip().splitlines()[-1].split()[0]


@pytest.fixture()
def small_disk(tmp_path):
    """A size-limited tmpfs mounted in the test (needs the right to mount: root, or a user
    namespace that grants it), unmounted afterwards whatever happens. Yields (dir, resize)."""
    import shutil

    if not shutil.which("mount") or not sys.platform.startswith("linux"):
        pytest.skip("no mount(8) on this platform: a size-limited file system cannot be made")
    d = tmp_path / "disk"
    d.mkdir()
    probe = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(d)], capture_output=True, text=True)
    if probe.returncode != 0:
        pytest.skip(f"this platform forbids mounting a tmpfs here ({probe.stderr.strip()[:200]})")

    def resize(size_bytes: int) -> None:
        r = subprocess.run(["mount", "-o", f"remount,size={size_bytes}", str(d)], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr

    try:
        yield d, resize
    finally:
        subprocess.run(["umount", "-l", str(d)], capture_output=True)


def test_a_disk_filling_during_scenes_fails_naming_the_path_and_resumes_to_the_same_data(tiny_dataset, small_disk,
                                                                                          tmp_path, capsys):
    import shutil

    from datagen.__main__ import main

    disk, resize = small_disk
    out = tmp_path / "run"
    out.mkdir()
    for part in ("meshes", "analysis", "labels"):
        _copy_dataset(tiny_dataset / part, out / part)
    (out / "scenes").symlink_to(disk)
    ref = tiny_dataset / "scenes" / "demo"
    first = (ref / "shard-00000.h5").stat().st_size
    # room for the first shard and the folder's small files, not for the second shard
    resize(first + 48 * 1024)
    capsys.readouterr()
    assert main(_stage_args(out, "scenes")) == 1
    said = capsys.readouterr()
    folder = out / "scenes" / "demo"
    target = folder / "shard-00001.h5"
    assert "no space left" in said.out and str(target) in said.out, said.out
    assert "Traceback" not in said.err
    assert (folder / "shard-00000.h5").is_file()
    assert not target.exists(), "no partial shard under its final name"
    assert not list(folder.glob(".*.tmp-*")), "nothing half-written left behind"
    failed = [r for r in Manifest(folder / "manifest.jsonl").read() if r["status"] == "failed"]
    assert [r["unit"] for r in failed] == ["shard-00001"] and str(target) in failed[0]["error"]
    mtime = (folder / "shard-00000.h5").stat().st_mtime_ns
    resize(8 * 1024 * 1024)          # space freed
    assert main(_stage_args(out, "scenes")) == 0
    rows = Manifest(folder / "manifest.jsonl").read()
    assert [r["status"] for r in rows if r["unit"] == "shard-00000"][-1] == "done"
    assert [r["status"] for r in rows if r["unit"] == "shard-00001"][-1] == "ok"
    assert (folder / "shard-00000.h5").stat().st_mtime_ns == mtime, "the finished shard was not redone"
    assert _digest(folder) == _digest(ref), "the resumed data differ from an undisturbed run's"
    shutil.rmtree(folder)            # the mount is removed by the fixture
