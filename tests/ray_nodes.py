"""A real multi-node Ray cluster on the loopback interface, for fault tests and the chaos benchmark.

A head and worker nodes, each started by ``ray start`` with token authentication (the token
made with ``ray get-auth-token --generate`` in the caller's HOME), each with its own CPUs,
custom resource (``node_<name>``), ``--temp-dir`` and ports reserved at run time. Every process
of a node carries an environment marker of its own, so one node can be killed (SIGKILL of its
raylet, object store, agents and workers: what a preempted machine looks like to the rest) and
the whole cluster torn down without touching any other Ray on the machine (``ray stop`` would).
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

RAY = str(Path(sys.executable).with_name("ray"))
NODE_PORTS = [
    "node-manager-port",
    "object-manager-port",
    "metrics-export-port",
    "runtime-env-agent-port",
    "dashboard-agent-grpc-port",
    "dashboard-agent-listen-port",
]
HEAD_PORTS = ["port", "dashboard-port", "ray-client-server-port"]
MARKER = "DATAGEN_TEST_RAY_NODE"


def free_ports(n: int) -> list[int]:
    """n distinct ports free on loopback now (all held open until every one is chosen)."""
    socks = []
    try:
        for _ in range(n):
            s = socket.socket()
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def pids_with_env(entry: str) -> list[int]:
    """Processes (other than this one) whose environment holds ``entry`` (``NAME=value``)."""
    want = entry.encode()
    pids = []
    for env in Path("/proc").glob("[0-9]*/environ"):
        try:
            if want in env.read_bytes().split(b"\0"):
                pids.append(int(env.parent.name))
        except OSError:
            pass
    return [p for p in pids if p != os.getpid()]


def marked_pids(value: str) -> list[int]:
    """Processes whose environment has ``MARKER=value`` (a node's every process)."""
    return pids_with_env(f"{MARKER}={value}")


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


def cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="ignore")
    except OSError:
        return ""


def kill_marked(value: str, sig: int = signal.SIGKILL, wait_s: float = 10.0) -> list[int]:
    """Send ``sig`` to every process of one node and wait until they are gone."""
    pids = marked_pids(value)
    for pid in pids:
        with contextlib.suppress(OSError):
            os.kill(pid, sig)
    deadline = time.time() + wait_s
    left = pids
    while left and time.time() < deadline:
        left = [p for p in left if _alive(p)]
        time.sleep(0.1)
    return pids


class Cluster:
    """``Cluster(workers={"a": 1, "b": 1})``: a head with ``head_cpus`` CPUs and one worker node per
    entry with that many CPUs. :meth:`start` brings it up, :meth:`kill_node` kills one node,
    :meth:`stop` tears everything down (call it in a ``finally``)."""

    def __init__(self, workers: dict, head_cpus: int = 0, object_store_mb: int = 80, root: str | None = None):
        self.workers = dict(workers)
        self.head_cpus = head_cpus
        self.object_store = object_store_mb * 1024 * 1024
        self.id = f"{os.getpid()}-{uuid.uuid4().hex[:6]}"
        self.root = Path(tempfile.mkdtemp(prefix="dgc", dir=root or os.environ.get("RAY_TMPDIR")))  # short paths
        self.address = ""
        self.jobs = ""
        self.token = ""
        self.env = dict(os.environ)
        self.nodes: list[str] = []

    def marker(self, node: str) -> str:
        return f"{self.id}-{node}"

    def node_env(self, node: str) -> dict:
        return dict(self.env, **{MARKER: self.marker(node)})

    def _start(self, node: str, args: list[str]) -> None:
        ports = dict(zip(NODE_PORTS, free_ports(len(NODE_PORTS)), strict=False))
        temp = self.root / node
        temp.mkdir()
        cmd = [
            RAY,
            "start",
            "--node-ip-address=127.0.0.1",
            "--disable-usage-stats",
            f"--temp-dir={temp}",
            f"--object-store-memory={self.object_store}",
            *(f"--{k}={v}" for k, v in ports.items()),
            *args,
        ]
        proc = subprocess.run(cmd, capture_output=True, text=True, env=self.node_env(node), timeout=240)
        if proc.returncode != 0:
            raise RuntimeError(f"ray start of node {node} failed: {(proc.stdout + proc.stderr)[-2000:]}")
        self.nodes.append(node)

    def start(self) -> Cluster:
        home = Path(os.environ["HOME"])
        # a loaded 2-core machine can take longer than Ray's default wait for a raylet; a lost
        # node is noticed within seconds, not the default half minute
        self.env.update(
            RAY_AUTH_MODE="token",
            RAY_raylet_start_wait_time_s="120",
            RAY_health_check_period_ms="1000",
            RAY_health_check_failure_threshold="4",
            RAY_health_check_initial_delay_ms="1000",
            PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}",
        )
        token = subprocess.run([RAY, "get-auth-token", "--generate"], capture_output=True, text=True, env=self.env, timeout=60)
        if token.returncode != 0 or len(token.stdout.strip()) < 32:
            raise RuntimeError(f"no auth token: {token.stderr[-2000:]}")
        self.token = token.stdout.strip()
        assert (home / ".ray" / "auth_token").read_text().strip() == self.token
        head = dict(zip(HEAD_PORTS, free_ports(len(HEAD_PORTS)), strict=False))
        self._start(
            "head",
            ["--head", f"--num-cpus={self.head_cpus}", "--dashboard-host=127.0.0.1", *(f"--{k}={v}" for k, v in head.items())],
        )
        self.address = f"127.0.0.1:{head['port']}"
        self.jobs = f"http://127.0.0.1:{head['dashboard-port']}"
        for name, cpus in self.workers.items():
            self._start(name, [f"--address={self.address}", f"--num-cpus={cpus}", f'--resources={{"node_{name}": 1}}'])
        self.wait_for_nodes(len(self.nodes))
        return self

    def add_node(self, name: str, cpus: int) -> None:
        """Start another worker node (a replacement for a lost one) and wait until it is up."""
        self.workers[name] = cpus
        self._start(name, [f"--address={self.address}", f"--num-cpus={cpus}", f'--resources={{"node_{name}": 1}}'])
        self.wait_for_nodes(len(self.nodes))

    def alive_nodes(self) -> int:
        probe = (
            "import ray, sys; ray.init(address=sys.argv[1], logging_level='ERROR', log_to_driver=False); "
            "print(sum(1 for n in ray.nodes() if n['Alive']))"
        )
        proc = subprocess.run(
            [sys.executable, "-c", probe, self.address], capture_output=True, text=True, env=self.env, timeout=120
        )
        counts = [line for line in proc.stdout.splitlines() if line.strip().isdigit()]
        return int(counts[-1]) if proc.returncode == 0 and counts else -1

    def wait_for_nodes(self, n: int, timeout: float = 120.0) -> None:
        deadline = time.time() + timeout
        while time.time() < deadline:
            if self.alive_nodes() == n:
                return
            time.sleep(1.0)
        raise RuntimeError(f"the cluster did not reach {n} live nodes in {timeout} s")

    def running_units(self, node: str) -> list[int]:
        """Pids of the node's worker processes running a unit now."""
        return [p for p in marked_pids(self.marker(node)) if "execute_unit" in cmdline(p)]

    def kill_node(self, node: str) -> list[int]:
        """SIGKILL every process of a worker node (a preempted machine)."""
        if node in self.nodes:
            self.nodes.remove(node)
        return kill_marked(self.marker(node))

    def stop(self) -> None:
        for node in list(reversed(self.nodes)) + [n for n in ("head", *self.workers) if n not in self.nodes]:
            kill_marked(self.marker(node), signal.SIGTERM, 5.0)
            kill_marked(self.marker(node), signal.SIGKILL, 5.0)
        self.nodes.clear()
        import shutil

        shutil.rmtree(self.root, ignore_errors=True)
