"""Scale-out against a real Ray head started on 127.0.0.1 (`ray start --head` with token
authentication, on ports reserved at run time, in the suite's own HOME), a whole pipeline
submitted with `ray job submit` and verified, and faults: a worker killed mid-unit, a driver
interrupted with Ctrl-C and restarted."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import pytest

from datagen.config import Config
from datagen.units import Manifest, Unit, run_stage
from tests.ray_nodes import free_ports, pids_with_env
from tests.unit_fns import write_random

ROOT = Path(__file__).resolve().parents[1]
RAY = str(Path(sys.executable).with_name("ray"))

pytestmark = pytest.mark.cluster


def _stop_head(marker: str) -> None:
    """Stop exactly this test's Ray processes (``ray stop`` would stop every Ray on the machine)."""
    for sig, wait_s in ((signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
        pids = pids_with_env(marker)
        for pid in pids:
            with contextlib.suppress(OSError):
                os.kill(pid, sig)
        deadline = time.time() + wait_s
        while pids and time.time() < deadline:
            pids = [p for p in pids if Path(f"/proc/{p}").exists() and "Z" not in _state(p)]
            time.sleep(0.2)


def _state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return "Z"


@pytest.fixture(scope="module")
def ray_cluster():
    """One real head on loopback for the module, as docs/cluster.md starts one: token
    authentication on, the token made with `ray get-auth-token --generate` in the session's own
    HOME (tests/conftest.py), every port reserved here. Yields the GCS address, the job server
    address and the environment (venv first on PATH, the token's HOME) for `ray` commands."""
    home = Path(os.environ["HOME"])
    assert str(home) == os.environ.get("DATAGEN_TEST_HOME"), "the suite must run in its own HOME (tests/conftest.py)"
    names = [
        "port",
        "dashboard-port",
        "ray-client-server-port",
        "dashboard-agent-listen-port",
        "dashboard-agent-grpc-port",
        "runtime-env-agent-port",
        "metrics-export-port",
        "node-manager-port",
        "object-manager-port",
    ]
    ports = dict(zip(names, free_ports(len(names)), strict=False))
    head_id = f"{os.getpid()}-{ports['port']}"
    # a loaded 2-core machine can take longer than Ray's default wait for the raylet to register
    env = dict(
        os.environ,
        RAY_AUTH_MODE="token",
        DATAGEN_TEST_RAY_HEAD=head_id,
        RAY_raylet_start_wait_time_s="120",
        PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}",
    )
    token = subprocess.run([RAY, "get-auth-token", "--generate"], capture_output=True, text=True, env=env, timeout=60)
    assert token.returncode == 0 and len(token.stdout.strip()) >= 32, token.stderr[-2000:]
    assert (home / ".ray" / "auth_token").read_text().strip() == token.stdout.strip()
    temp = Path(tempfile.mkdtemp(prefix="dgh", dir=os.environ["RAY_TMPDIR"]))  # short: Ray's socket paths
    cmd = [
        RAY,
        "start",
        "--head",
        "--node-ip-address=127.0.0.1",
        "--num-cpus=2",
        "--dashboard-host=127.0.0.1",
        *(f"--{k}={v}" for k, v in ports.items()),
        "--disable-usage-stats",
        f"--temp-dir={temp}",
    ]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT, timeout=180)
        assert proc.returncode == 0, (proc.stdout + proc.stderr)[-2000:]
        yield {
            "address": f"127.0.0.1:{ports['port']}",
            "jobs": f"http://127.0.0.1:{ports['dashboard-port']}",
            "env": env,
            "token": token.stdout.strip(),
        }
    finally:
        _stop_head(f"DATAGEN_TEST_RAY_HEAD={head_id}")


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
    import signal
    import sys
    from pathlib import Path
    from datagen.config import Config
    from datagen.units import Unit, run_stage
    from tests.unit_fns import slow_write
    if __name__ == "__main__":
        # Ctrl-C raises KeyboardInterrupt, as in a terminal, even when the suite runs as a
        # background job of a non-interactive shell (which starts it with SIGINT ignored).
        signal.signal(signal.SIGINT, signal.default_int_handler)
        out = Path(sys.argv[1]); executor = sys.argv[2]; gate = sys.argv[3] if len(sys.argv) > 3 else None
        cfg = Config(); cfg.executor.name = executor; cfg.executor.workers = 2; cfg.progress = False
        # With a gate, units after the first three wait for it: the interrupt lands mid-run.
        units = [Unit(id=f"u{i:02d}", output=str(out / f"u{i:02d}.json"),
                      payload={"sleep": 0.4, "gate": gate if i >= 3 else None}) for i in range(12)]
        s = run_stage("t", cfg, units, slow_write, out)
        print("SUMMARY", s.ok, s.done_before, s.failed)
    """
)


@pytest.mark.parametrize("executor", ["process", "serial"])
def test_interrupted_driver_resumes_without_redoing_units(executor, tmp_path):
    script = tmp_path / "driver.py"
    script.write_text(DRIVER)
    out = tmp_path / "out"
    gate = tmp_path / "gate"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen(
        [sys.executable, str(script), str(out), executor, str(gate)],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.time() + 60
    while time.time() < deadline and len(list(out.glob("u*.json"))) < 3:
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)  # Ctrl-C
    time.sleep(0.5)
    gate.write_text("open")  # the units the interrupted driver still waits for may finish now
    proc.communicate(timeout=60)
    finished = {p.name for p in out.glob("u*.json")}
    assert 3 <= len(finished) < 12, "the interrupt should land mid-run"
    for p in out.glob("u*.json"):
        json.loads(p.read_text())  # every output present is complete
    before = {p.name: p.stat().st_mtime_ns for p in out.glob("u*.json")}
    again = subprocess.run(
        [sys.executable, str(script), str(out), executor], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120
    )
    assert again.returncode == 0, again.stderr[-2000:]
    ok, done_before, failed = map(int, again.stdout.split("SUMMARY")[1].split())
    assert failed == 0 and done_before >= len(finished) and ok + done_before == 12
    for name, mtime in before.items():
        assert (out / name).stat().st_mtime_ns == mtime, f"{name} was redone"
    assert len(list(out.glob("u*.json"))) == 12


def test_the_head_refuses_a_client_without_its_token(ray_cluster, tmp_path):
    """Token authentication is really on: the job API answers the token's holders only (the
    token file in HOME, or the token in RAY_AUTH_TOKEN), not a client with another token."""
    env, jobs = ray_cluster["env"], ray_cluster["jobs"]
    ok = subprocess.run([RAY, "job", "list", "--address", jobs], capture_output=True, text=True, env=env, timeout=120)
    assert ok.returncode == 0, (ok.stdout + ok.stderr)[-2000:]
    holder = dict(env, HOME=str(tmp_path), RAY_AUTH_TOKEN=ray_cluster["token"])
    ok = subprocess.run([RAY, "job", "list", "--address", jobs], capture_output=True, text=True, env=holder, timeout=120)
    assert ok.returncode == 0, (ok.stdout + ok.stderr)[-2000:]
    stranger = dict(env, HOME=str(tmp_path), RAY_AUTH_TOKEN="0" * 64)
    bad = subprocess.run([RAY, "job", "list", "--address", jobs], capture_output=True, text=True, env=stranger, timeout=120)
    assert bad.returncode != 0
    assert "token" in (bad.stdout + bad.stderr).lower()


@pytest.mark.slow
def test_ray_job_submit_runs_the_pipeline_then_verify_checks_it(ray_cluster, tmp_path):
    """docs/cluster.md's submission: `ray job submit --working-dir . -- python -m datagen
    stage=pipeline executor=ray out=SHARED` with the token, then `stage=verify` on the scenes."""
    from tests.conftest import TINY_PIPELINE

    address, env = ray_cluster["jobs"], ray_cluster["env"]
    out = tmp_path / "shared"
    tiny = [a for a in TINY_PIPELINE if not a.startswith("executor=")]
    cmd = [
        RAY,
        "job",
        "submit",
        "--address",
        address,
        "--working-dir",
        ".",
        "--runtime-env-json",
        json.dumps({"excludes": [".venv", ".git", "outputs", "*.h5"]}),
        "--",
        "python",
        "-m",
        "datagen",
        "stage=pipeline",
        *tiny,
        "executor=ray",
        f"out={out}",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)
    log = (proc.stdout + proc.stderr)[-4000:]
    assert proc.returncode == 0, log
    assert "succeeded" in proc.stdout.lower(), log
    index = json.loads((out / "scenes" / "demo" / "index.json").read_text())
    shards = index["shards"]
    assert len(shards) == 2, log
    verify = subprocess.run(
        [
            sys.executable,
            "-m",
            "datagen",
            "stage=verify",
            f"data={out / 'scenes' / 'demo'}",
            f"out={tmp_path / 'checks'}",
            "executor=serial",
            "progress=false",
        ],
        capture_output=True,
        text=True,
        env=env,
        cwd=ROOT,
        timeout=300,
    )
    assert verify.returncode == 0, (verify.stdout + verify.stderr)[-3000:]
    report = json.loads((tmp_path / "checks" / "verify" / "scenes-demo" / "report.json").read_text())
    assert (report["total"], report["ok"], report["failed"]) == (len(shards), len(shards), 0)
    assert report["counts"]["problems"] == 0 and report["files_with_problems"] == []


def test_a_python_without_the_dependencies_fails_with_one_line(tmp_path):
    """A job whose `python` is not the project's environment (here: the same interpreter without
    its site-packages) stops with one line naming the missing module and the interpreter."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    proc = subprocess.run(
        [sys.executable, "-S", "-m", "datagen", "stage=meshes", f"out={tmp_path}"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 1, proc.stderr[-2000:]
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr[-2000:]
    assert "no module named" in lines[0] and sys.executable in lines[0] and ".venv" in lines[0]
    assert not list(tmp_path.iterdir()), "nothing written"


def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        with contextlib.suppress(OSError):
            out += [int(c) for c in (task / "children").read_text().split()]
    return out


def test_worker_killed_from_outside_during_a_run(tmp_path):
    """SIGKILL one worker of a running stage: the stage completes, every unit exactly once."""
    script = tmp_path / "driver.py"
    script.write_text(DRIVER)
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen(
        [sys.executable, str(script), str(out), "process"],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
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
