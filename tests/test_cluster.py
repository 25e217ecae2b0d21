"""Scale-out against a real Ray head started on 127.0.0.1 (`ray start --head`), and faults:
a worker killed mid-unit, a driver interrupted with Ctrl-C and restarted."""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from datagen.config import Config
from datagen.units import Manifest, Unit, run_stage
from tests.unit_fns import write_random

ROOT = Path(__file__).resolve().parents[1]
RAY = str(Path(sys.executable).with_name("ray"))

pytestmark = pytest.mark.cluster


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def ray_cluster(tmp_path_factory):
    """One real head on loopback for the module: GCS address, job server address, environment."""
    port, dash = _free_port(), _free_port()
    env = dict(os.environ, RAY_USAGE_STATS_ENABLED="0",
               PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}")
    temp = tmp_path_factory.mktemp("ray")
    cmd = [RAY, "start", "--head", f"--port={port}", "--node-ip-address=127.0.0.1", "--num-cpus=2",
           "--dashboard-host=127.0.0.1", f"--dashboard-port={dash}", "--disable-usage-stats", f"--temp-dir={temp}"]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT, timeout=180)
    assert proc.returncode == 0, proc.stderr[-2000:]
    try:
        yield {"address": f"127.0.0.1:{port}", "jobs": f"http://127.0.0.1:{dash}", "env": env}
    finally:
        subprocess.run([RAY, "stop", "--force"], capture_output=True, timeout=120)


@pytest.fixture()
def ray_head(ray_cluster):
    return ray_cluster["address"]


def _cfg(address: str | None = None, executor: str = "ray") -> Config:
    cfg = Config()
    cfg.executor.name = executor
    cfg.executor.address = address
    cfg.progress = False
    return cfg


def _units(d: Path, n: int, **payload):
    return [Unit(id=f"u{i}", output=str(d / f"u{i}.json"), payload=dict(payload)) for i in range(n)]


def _values(d: Path, n: int):
    return [json.loads((d / f"u{i}.json").read_text())["values"] for i in range(n)]


def test_units_on_a_running_cluster_match_serial(ray_head, tmp_path, monkeypatch):
    monkeypatch.chdir(ROOT)
    ref = tmp_path / "serial"
    run_stage("t", _cfg(executor="serial"), _units(ref, 6), write_random, ref)
    d = tmp_path / "ray"
    s = run_stage("t", _cfg(ray_head), _units(d, 6), write_random, d)
    assert (s.ok, s.failed) == (6, 0)
    assert _values(d, 6) == _values(ref, 6)


def test_ray_address_from_environment(ray_head, tmp_path, monkeypatch):
    monkeypatch.chdir(ROOT)
    monkeypatch.setenv("RAY_ADDRESS", ray_head)
    s = run_stage("t", _cfg(None), _units(tmp_path, 3), write_random, tmp_path)
    assert (s.ok, s.failed) == (3, 0)


def test_worker_killed_mid_unit_is_retried_exactly_once(ray_head, tmp_path, monkeypatch):
    monkeypatch.chdir(ROOT)
    units = _units(tmp_path, 5)
    units[2] = Unit(id="u2", output=str(tmp_path / "u2.json"), payload={"kill_marker": str(tmp_path / "died")})
    s = run_stage("t", _cfg(ray_head), units, write_random, tmp_path)
    assert (tmp_path / "died").exists(), "the worker should have been killed once"
    assert (s.ok, s.failed) == (5, 0)
    rows = Manifest(tmp_path / "manifest.jsonl").read()
    assert sorted(r["unit"] for r in rows if r["status"] == "ok") == [f"u{i}" for i in range(5)]
    assert sorted(p.name for p in tmp_path.glob("u*.json")) == [f"u{i}.json" for i in range(5)]
    assert not list(tmp_path.glob(".*tmp-*")), "no temporary leftovers"
    ref = tmp_path / "ref"
    run_stage("t", _cfg(executor="serial"), _units(ref, 5), write_random, ref)
    assert _values(tmp_path, 5) == _values(ref, 5)


DRIVER = textwrap.dedent(
    """
    import sys
    from pathlib import Path
    from datagen.config import Config
    from datagen.units import Unit, run_stage
    from tests.unit_fns import slow_write
    if __name__ == "__main__":
        out = Path(sys.argv[1]); executor = sys.argv[2]
        cfg = Config(); cfg.executor.name = executor; cfg.executor.workers = 2; cfg.progress = False
        units = [Unit(id=f"u{i:02d}", output=str(out / f"u{i:02d}.json"), payload={"sleep": 0.4})
                 for i in range(12)]
        s = run_stage("t", cfg, units, slow_write, out)
        print("SUMMARY", s.ok, s.done_before, s.failed)
    """
)


@pytest.mark.parametrize("executor", ["process", "serial"])
def test_interrupted_driver_resumes_without_redoing_units(executor, tmp_path):
    script = tmp_path / "driver.py"
    script.write_text(DRIVER)
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, str(script), str(out), executor], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while time.time() < deadline and len(list(out.glob("u*.json"))) < 3:
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)  # Ctrl-C
    proc.communicate(timeout=60)
    finished = {p.name for p in out.glob("u*.json")}
    assert 3 <= len(finished) < 12, "the interrupt should land mid-run"
    for p in out.glob("u*.json"):
        json.loads(p.read_text())  # every output present is complete
    before = {p.name: p.stat().st_mtime_ns for p in out.glob("u*.json")}
    again = subprocess.run([sys.executable, str(script), str(out), executor], cwd=ROOT, env=env,
                           capture_output=True, text=True, timeout=120)
    assert again.returncode == 0, again.stderr[-2000:]
    ok, done_before, failed = map(int, again.stdout.split("SUMMARY")[1].split())
    assert failed == 0 and done_before >= len(finished) and ok + done_before == 12
    for name, mtime in before.items():
        assert (out / name).stat().st_mtime_ns == mtime, f"{name} was redone"
    assert len(list(out.glob("u*.json"))) == 12


@pytest.mark.slow
def test_ray_job_submit_runs_a_stage_on_the_cluster(ray_cluster, tmp_path):
    """`ray job submit --working-dir . -- python -m datagen stage=meshes executor=ray` as in docs/cluster.md."""
    address, env = ray_cluster["jobs"], ray_cluster["env"]
    out = tmp_path / "shared"
    cmd = [RAY, "job", "submit", "--address", address, "--working-dir", ".",
           "--runtime-env-json", json.dumps({"excludes": [".venv", ".git", "outputs", "*.h5"]}), "--",
           "python", "-m", "datagen", "stage=meshes", "objects.count=3", "executor=ray", f"out={out}", "progress=false"]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT, timeout=300)
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-3000:]
    assert "3 ok" in proc.stdout
    catalog = json.loads((out / "meshes" / "demo" / "catalog.json").read_text())
    assert catalog["count"] == 3


def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


def test_worker_killed_from_outside_during_a_run(tmp_path):
    """SIGKILL one worker of a running stage: the stage completes, every unit exactly once."""
    script = tmp_path / "driver.py"
    script.write_text(DRIVER)
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, str(script), str(out), "process"], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while time.time() < deadline and len(list(out.glob("u*.json"))) < 2:
        time.sleep(0.05)
    workers = [c for c in _children(proc.pid) if "spawn" in Path(f"/proc/{c}/cmdline").read_text(errors="ignore")]
    assert workers, "no worker process found"
    os.kill(workers[0], signal.SIGKILL)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 0, stderr[-2000:]
    ok, done_before, failed = map(int, stdout.split("SUMMARY")[1].split())
    assert (ok, failed) == (12, 0)
    rows = Manifest(out / "manifest.jsonl").read()
    oks = [r["unit"] for r in rows if r["status"] == "ok"]
    assert sorted(oks) == sorted(set(oks)) and len(oks) == 12
    for p in out.glob("u*.json"):
        json.loads(p.read_text())
    assert not list(out.glob(".*tmp-*"))
