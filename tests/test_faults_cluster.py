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
from tests.train_fixtures import indexed_shards, tiny_train_args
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
    assert tmp_writer(".x.h5.tmp-4242-abcd1234") == (None, 4242)  # the older host-less form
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
        for name, _kept in files.values():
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
    with h5py.File(files[1], "r+") as f:  # another config's output cannot be adopted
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
    raw = bytearray(shards[1].read_bytes())  # a flipped byte the index's sha256 catches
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
    cfg.executor.unit_timeout_s = 4.0 if executor == "process" else 15.0  # a Ray worker starts slower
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
    code = main(
        [
            "stage=meshes",
            "objects=folder",
            f"objects.path={src}",
            "objects.name=mine",
            f"out={out}",
            "objects.coacd_threshold=0.01",
            "objects.coacd_max_hulls=64",
            "objects.coacd_mcts_iterations=400",
            "objects.coacd_resolution=20000",
            "objects.coacd_preprocess_resolution=100",
            "objects.coacd_cache=false",
            "executor=process",
            "executor.workers=2",
            "executor.unit_timeout_s=25",
            "progress=false",
        ]
    )
    assert time.monotonic() - t < 90
    assert code == 1
    rows = {r["unit"]: r for r in Manifest(out / "meshes" / "mine" / "manifest.jsonl").read()}
    torus = [r for u, r in rows.items() if "torus" in u]
    box = [r for u, r in rows.items() if "box" in u]
    assert torus[0]["status"] == "failed" and torus[0]["error"].startswith("UnitTimeout"), torus
    assert box[0]["status"] == "ok"
    assert "FAILED" in capsys.readouterr().out


# ----------------------------------------------------------------------------- killed workers
@pytest.mark.parametrize("executor", ["process"])  # on Ray: the node-loss tests below, tests/test_cluster.py
def test_a_worker_killed_as_by_the_oom_killer_is_recorded_retried_then_failed_by_name(executor, tmp_path):
    from tests import fault_fns

    cfg = runner_cfg(executor)
    cfg.executor.retries = 2
    counts = tmp_path / "kills"
    units = _units(tmp_path, 4)
    units[0] = Unit(id="u0", output=str(tmp_path / "u0.json"), payload={"kills": 1, "count_dir": str(counts), "mid_write": True})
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
    assert not list(tmp_path.glob(".*.tmp-*")), "the killed worker's temporary is swept when the stage ends"
    # the others ran once each, on workers the killed ones did not take down
    for u in ("u1", "u2"):
        assert [r["status"] for r in _rows(tmp_path, u)] == ["ok"]


# ----------------------------------------------------------------------------- a full disk
def _digest(folder: Path) -> str:
    proc = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "dataset_digest.py"), str(folder)], capture_output=True, text=True, timeout=120
    )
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


def test_a_disk_filling_during_scenes_fails_naming_the_path_and_resumes_to_the_same_data(
    tiny_dataset, small_disk, tmp_path, capsys
):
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
    resize(8 * 1024 * 1024)  # space freed
    assert main(_stage_args(out, "scenes")) == 0
    rows = Manifest(folder / "manifest.jsonl").read()
    assert [r["status"] for r in rows if r["unit"] == "shard-00000"][-1] == "done"
    assert [r["status"] for r in rows if r["unit"] == "shard-00001"][-1] == "ok"
    assert (folder / "shard-00000.h5").stat().st_mtime_ns == mtime, "the finished shard was not redone"
    assert _digest(folder) == _digest(ref), "the resumed data differ from an undisturbed run's"
    shutil.rmtree(folder)  # the mount is removed by the fixture


# ----------------------------------------------------------------------------- hostile inputs
# Runs the measured command inside a fresh interpreter and writes that process's own peak RSS
# (VmHWM of its memory map, which exec starts anew) when it exits. The kernel's rusage of a child
# would also count the pages of the parent it was forked from, i.e. the test runner's own size.
_MEASURE = """
import atexit, runpy, sys
report, args = sys.argv[1], sys.argv[2:]
def _report():
    hwm = [l for l in open("/proc/self/status") if l.startswith("VmHWM:")][0].split()[1]
    open(report, "w").write(hwm)
atexit.register(_report)
if args[0] == "-m":
    sys.argv = [args[1], *args[2:]]
    runpy.run_module(args[1], run_name="__main__", alter_sys=True)
else:
    sys.argv = ["-c", *args[2:]]
    exec(compile(args[1], "<probe>", "exec"), {"__name__": "__main__"})
"""


def _run_measured(args: list[str], tmp_path: Path, timeout: float = 180.0) -> tuple[int, str, str, float]:
    """Run ``python args...`` (``-m module ...`` or ``-c code ...``) and return (exit code, stdout,
    stderr, peak RSS in MB of that process alone: its VmHWM at exit)."""
    out, err, hwm = tmp_path / "stdout.txt", tmp_path / "stderr.txt", tmp_path / "vmhwm.txt"
    hwm.unlink(missing_ok=True)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    with open(out, "w") as o, open(err, "w") as e:
        proc = subprocess.Popen([sys.executable, "-c", _MEASURE, str(hwm), *args], cwd=ROOT, env=env, stdout=o, stderr=e)
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            raise AssertionError(f"{args} ran past {timeout} s") from None
    assert hwm.is_file(), f"{args}: the process wrote no peak RSS (it did not exit through Python)"
    return proc.returncode, out.read_text(), err.read_text(), int(hwm.read_text()) / 1024.0


def _hostile_shard(path: Path, how: str) -> Path:
    """A scenes shard with this project's root attributes whose one TSDF dataset declares an
    absurd shape with no data behind it, or is a compression bomb (1 GB of zeros in 100 chunks of
    10 MB, each stored as a few kB of deflate)."""
    import zlib

    import h5py
    import numpy as np

    from datagen.schema import write_root_attrs

    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as f:
        write_root_attrs(f, "scenes", "0" * 16)
        f.attrs.update(num_scenes=1, num_volumes=1, pairs_by_kind=json.dumps({}))
        g = f.create_group("scene-000000")
        if how == "shape":
            g.create_dataset("volume/tsdf", shape=(1, 10**5, 10**5, 10**5), dtype=np.float32, chunks=(1, 64, 64, 64))
        else:
            ds = g.create_dataset(
                "volume/tsdf", shape=(1, 1000, 500, 500), dtype=np.float32, chunks=(1, 10, 500, 500), compression="gzip"
            )
            chunk = zlib.compress(np.zeros((1, 10, 500, 500), np.float32).tobytes(), 9)
            for i in range(100):
                ds.id.write_direct_chunk((0, 10 * i, 0, 0), chunk)
    return path


RSS_BOUND_MB = 700  # an interpreter with torch and h5py loaded; reading either dataset takes > 1000 MB


@pytest.mark.parametrize("how", ["shape", "bomb"])
def test_verify_refuses_absurd_shapes_and_compression_bombs_in_bounded_memory(how, tmp_path):
    data = tmp_path / "scenes"
    _hostile_shard(data / "shard-00000.h5", how)
    code, out, err, rss = _run_measured(
        ["-m", "datagen", "stage=verify", f"data={data}", f"out={tmp_path / 'v'}", "executor=serial", "progress=false"], tmp_path
    )
    assert code == 1, out + err
    assert "shard-00000.h5" in out and "volume/tsdf" in out, out
    assert ("compression bomb" if how == "bomb" else "declares shape") in out, out
    assert "Traceback" not in err
    assert rss < RSS_BOUND_MB, f"peak RSS {rss:.0f} MB"


@pytest.mark.parametrize("how", ["shape", "bomb"])
def test_train_refuses_a_hostile_shard_with_one_line_in_bounded_memory(how, tmp_path):
    from datagen import shards as sh

    data = tmp_path / "scenes"
    _hostile_shard(data / "shard-00000.h5", how)
    # a consistent folder (an index with the file's true checksum): only the sizes give it away
    (data / "index.json").write_text(
        json.dumps(
            {
                "index_version": 1,
                "kind": "scenes",
                "object_set": "x",
                "config_hash": "0" * 16,
                "shards": [
                    {
                        "path": "shard-00000.h5",
                        "sha256": sh.sha256_file(data / "shard-00000.h5"),
                        "scenes": 1,
                        "volumes": 1,
                        "pairs_by_kind": {},
                    }
                ],
            }
        )
    )
    code, out, err, rss = _run_measured(
        [
            "-m",
            "datagen",
            "stage=train",
            f"data={data}",
            f"out={tmp_path / 'run'}",
            "train.epochs=1",
            "train.num_workers=0",
            "executor=serial",
            "progress=false",
        ],
        tmp_path,
    )
    assert code == 1, out + err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "shard-00000.h5" in lines[0] and "volume/tsdf" in lines[0], err
    assert rss < RSS_BOUND_MB, f"peak RSS {rss:.0f} MB"


def test_mesh_files_with_lying_headers_are_skipped_in_bounded_memory(tmp_path):
    import trimesh

    src = tmp_path / "objects"
    src.mkdir()
    trimesh.creation.box([0.04, 0.05, 0.06]).export(src / "box.obj")
    header = (
        "ply\nformat binary_little_endian 1.0\nelement vertex 1000000000\nproperty float x\nproperty float y\n"
        "property float z\nelement face 1000000000\nproperty list uchar int vertex_indices\nend_header\n"
    )
    (src / "liar_bin.ply").write_bytes(header.encode() + os.urandom(240))
    (src / "liar_ascii.ply").write_text(header.replace("binary_little_endian", "ascii") + "0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    # an OBJ has no counts in its header: a face that points a billion vertices past the three it has
    (src / "liar.obj").write_text("# vertices 1000000000\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 1000000000\n")
    out = tmp_path / "out"
    code, said, err, rss = _run_measured(
        [
            "-m",
            "datagen",
            "stage=meshes",
            "objects=folder",
            f"objects.path={src}",
            "objects.name=mine",
            f"out={out}",
            "executor=serial",
            "progress=false",
        ],
        tmp_path,
    )
    assert code == 0, said + err
    rows = {r["unit"]: r for r in Manifest(out / "meshes" / "mine" / "manifest.jsonl").read()}
    by = {u.split("-")[1]: r for u, r in rows.items()}
    assert by["box"]["status"] == "ok"
    for name in ("liar_bin", "liar_ascii"):
        r = next(r for u, r in rows.items() if u.startswith(f"file-{name}-"))
        assert r["status"] == "skipped" and "header declares element vertex 1000000000" in r["error"], r
    r = next(r for u, r in rows.items() if u.startswith("file-liar-"))
    assert r["status"] == "skipped" and "out of bounds" in r["error"], r
    assert rss < RSS_BOUND_MB, f"peak RSS {rss:.0f} MB"


def test_a_non_checkpoint_and_a_code_executing_pickle_are_refused_with_one_line(tmp_path):
    import pickle

    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    ckpts = tmp_path / "run" / "train" / "cpn" / "checkpoints"
    ckpts.mkdir(parents=True)
    import torch

    torch.save({"format": "cpn-checkpoint", "x": Evil()}, ckpts / "last.pt")  # a torch zip holding the pickle
    (tmp_path / "plain.pt").write_bytes(pickle.dumps(Evil()))  # a bare pickle
    (tmp_path / "noise.pt").write_bytes(os.urandom(4096))
    probe = (
        "import sys\nfrom training.checkpoint import load_checkpoint\n"
        "for p in sys.argv[1:]:\n    try:\n        load_checkpoint(p)\n    except ValueError as e:\n"
        "        print(str(e).splitlines()[0][:300])\n"
    )
    code, out, err, rss = _run_measured(
        ["-c", probe, str(ckpts / "last.pt"), str(tmp_path / "plain.pt"), str(tmp_path / "noise.pt")], tmp_path
    )
    assert code == 0, err
    lines = out.strip().splitlines()
    assert len(lines) == 3 and all("cannot be read as a weights-only torch file" in line for line in lines), out
    assert not marker.exists(), "loading a checkpoint ran code from it"
    assert rss < RSS_BOUND_MB
    # through the CLI: stage=train resuming from a hostile last.pt stops with one line naming it
    data = indexed_shards(tmp_path / "scenes", shards=1)
    code, out, err, _ = _run_measured(
        ["-m", "datagen", *tiny_train_args(data, tmp_path / "run")],
        tmp_path,
    )
    assert code == 1, out + err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "last.pt" in lines[0], err
    assert not marker.exists()


# ----------------------------------------------------------------------------- a real multi-node cluster
def _cluster_args() -> list[str]:
    """The tiny pipeline's config (tests/conftest.py) with six scenes, one per shard."""
    from tests.conftest import TINY_PIPELINE

    return [a for a in TINY_PIPELINE if not a.startswith(("executor=", "scenes.num_scenes="))] + ["scenes.num_scenes=6"]


@pytest.fixture(scope="module")
def cluster():
    """A head (no CPUs: it runs only drivers) and two worker nodes of one CPU each, on loopback,
    with token authentication, their own temp dirs and ports picked now; torn down whatever
    happens."""
    from tests.ray_nodes import Cluster

    c = Cluster({"a": 1, "b": 1}, head_cpus=0)
    try:
        c.start()
        yield c
    finally:
        c.stop()


@pytest.fixture()
def labelled(tiny_dataset, tmp_path):
    """A copy of the tiny dataset's meshes, analysis and labels (the cluster tests' inputs)."""
    import shutil

    out = _copy_dataset(tiny_dataset, tmp_path / "run")
    shutil.rmtree(out / "scenes")
    return out


def _driver(c, out: Path, stage: str) -> subprocess.Popen:
    env = dict(c.env, PYTHONPATH=str(ROOT))
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "datagen",
            f"stage={stage}",
            f"out={out}",
            *_cluster_args(),
            "executor=ray",
            f"executor.address={c.address}",
        ],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def _wait_for_unit_on(c, node: str, proc: subprocess.Popen, timeout: float = 180.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if c.running_units(node):
            return
        if proc.poll() is not None:
            raise AssertionError(f"the stage ended before a unit ran on node {node}: {proc.stdout.read()[-3000:]}")
        time.sleep(0.1)
    raise AssertionError(f"no unit ran on node {node} in {timeout} s")


def _exactly_once(folder: Path, n: int) -> list[dict]:
    rows = Manifest(folder / "manifest.jsonl").read()
    ok = [r["unit"] for r in rows if r["status"] in ("ok", "done")]
    assert len(ok) == n and len(set(ok)) == n, f"units recorded {sorted(ok)}"
    return rows


def _node_loss(c, out: Path, stage: str, folder: Path, n_units: int, victim: str) -> list[dict]:
    """Run a stage on the cluster, kill node ``victim`` while it runs a unit, check the stage
    finished with every unit exactly once, then start a replacement node."""
    proc = _driver(c, out, stage)
    try:
        _wait_for_unit_on(c, victim, proc)
        killed = c.kill_node(victim)
        assert killed, f"node {victim} had no processes"
        log, _ = proc.communicate(timeout=400)
    finally:
        proc.kill()
    assert proc.returncode == 0, log[-4000:]
    rows = _exactly_once(folder, n_units)
    lost = [r for r in rows if r["status"] == "retried"]
    assert lost, "the unit running on the lost node was not retried"
    assert not list(folder.glob(".*.tmp-*")) and not list(folder.glob(".*.unit-result"))
    c.add_node(f"{victim}2", 1)  # back to two worker nodes for the next test
    return rows


@pytest.mark.cluster
@pytest.mark.slow
def test_a_worker_node_lost_mid_label_the_stage_finishes_on_the_other_exactly_once(cluster, labelled, tmp_path):
    import shutil

    from datagen.__main__ import main
    from datagen.runner import check_output

    out = labelled
    shutil.rmtree(out / "labels")
    folder = out / "labels" / "demo"
    _node_loss(cluster, out, "label", folder, 2, "a")
    for p in folder.glob("*.h5"):
        assert check_output(p) is None
    assert main(["stage=verify", f"data={folder}", f"out={tmp_path / 'v'}", "executor=serial", "progress=false"]) == 0


@pytest.mark.cluster
@pytest.mark.slow
def test_a_worker_node_lost_mid_scenes_the_stage_finishes_on_the_other_exactly_once(cluster, labelled, tmp_path):
    from datagen.__main__ import main

    out = labelled
    folder = out / "scenes" / "demo"
    _node_loss(cluster, out, "scenes", folder, 6, "b")
    index = json.loads((folder / "index.json").read_text())
    assert index["totals"]["scenes"] == 6 and len(index["shards"]) == 6
    assert main(["stage=verify", f"data={folder}", f"out={tmp_path / 'v'}", "executor=serial", "progress=false"]) == 0


def _job_driver_pids(c, out: Path) -> list[int]:
    """The driver process of a submitted job (started by the head's job supervisor)."""
    from tests.ray_nodes import cmdline, marked_pids

    return [
        p
        for p in marked_pids(c.marker("head"))
        if "datagen" in cmdline(p) and f"out={out}" in cmdline(p) and "ray job" not in cmdline(p)
    ]


@pytest.mark.cluster
@pytest.mark.slow
def test_a_killed_job_driver_resubmitted_runs_only_the_unfinished_units(cluster, labelled, tmp_path):
    import signal

    from tests.ray_nodes import RAY

    out = labelled
    folder = out / "scenes" / "demo"
    cmd = [
        RAY,
        "job",
        "submit",
        "--address",
        cluster.jobs,
        "--working-dir",
        ".",
        "--runtime-env-json",
        json.dumps({"excludes": [".venv", ".git", "outputs", "*.h5", "*.pt"]}),
    ]
    entry = ["--", "python", "-m", "datagen", "stage=scenes", f"out={out}", *_cluster_args(), "executor=ray"]
    first = subprocess.run([*cmd, "--no-wait", *entry], capture_output=True, text=True, env=cluster.env, cwd=ROOT, timeout=300)
    assert first.returncode == 0, (first.stdout + first.stderr)[-3000:]
    deadline = time.monotonic() + 300
    finished: list = []
    while time.monotonic() < deadline:
        rows = Manifest(folder / "manifest.jsonl").read() if (folder / "manifest.jsonl").is_file() else []
        finished = [r["unit"] for r in rows if r["status"] == "ok"]
        if finished:
            break
        time.sleep(0.2)
    assert finished, "the job recorded no unit"
    drivers = _job_driver_pids(cluster, out)
    assert drivers, "the job's driver process was not found"
    for pid in drivers:
        os.kill(pid, signal.SIGKILL)  # the driver lost mid-stage (its machine, its session)
    time.sleep(1.0)
    before = [r for r in Manifest(folder / "manifest.jsonl").read()]
    ok_before = {r["unit"] for r in before if r["status"] == "ok"}
    assert len(ok_before) < 6, "the driver should die mid-stage"
    mtimes = {u: (folder / f"{u}.h5").stat().st_mtime_ns for u in ok_before}
    again = subprocess.run([*cmd, *entry], capture_output=True, text=True, env=cluster.env, cwd=ROOT, timeout=600)
    assert again.returncode == 0, (again.stdout + again.stderr)[-4000:]
    after = Manifest(folder / "manifest.jsonl").read()[len(before) :]
    ran = {r["unit"] for r in after if r["status"] == "ok"}
    assert not ran & ok_before, f"units {sorted(ran & ok_before)} finished before the kill were run again"
    done = {r["unit"] for r in after if r["status"] == "done"}
    assert ok_before <= done and len(ran | done) == 6 and not ran & done
    for u, m in mtimes.items():
        assert (folder / f"{u}.h5").stat().st_mtime_ns == m
    assert json.loads((folder / "index.json").read_text())["totals"]["scenes"] == 6
