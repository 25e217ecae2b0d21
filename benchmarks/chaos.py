"""Soak test: the label and scenes stages under random kills, against the same stages undisturbed.

On a real Ray cluster on this machine's loopback interface (a head and ``--nodes`` worker nodes
started by ``ray start`` with token authentication, as in tests/ray_nodes.py), runs
``stage=label`` then ``stage=scenes`` twice from the same meshes and analysis: once undisturbed,
once while a random unit's worker process is SIGKILLed every ``--worker-kill-every`` seconds (on
average) and one whole worker node is killed every ``--node-kill-every`` seconds (and replaced,
as an autoscaler would). A stage that still has failed units at the end (retries spent) is run
once more, as a user would re-run the command. Then it counts, from the manifests and the
outputs: units done, redone (attempts beyond the first), lost (a unit without a verified output:
must be 0), duplicated (a unit recorded done twice, or an output no unit owns: must be 0), and
whether the disturbed run's data equal the undisturbed run's (scripts/dataset_digest.py). The
limit is the undisturbed run's wall time, measured in the same run: ``overhead`` is the ratio.
Prints one JSON line.

    .venv/bin/python benchmarks/chaos.py [--scenes 300] [--objects 4] [--nodes 2] [--cpus-per-node 1]
    .venv/bin/python benchmarks/chaos.py --smoke    # seconds: local worker processes, no cluster

``--smoke`` runs a handful of units on the local process executor with worker kills only (no
Ray cluster, no node kills), so that the suite can run it; ``--executor process`` does the same
at any size. Everything runs in a temporary folder (``--tmp``) with a HOME of its own, so no
``~/.ray`` of the user is read or written; all of it is removed at the end.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
import contextlib

ROOT = Path(__file__).resolve().parents[1]
# the repository first: this folder's meshes.py and scenes.py would shadow the packages
sys.path[:] = [str(ROOT)] + [x for x in sys.path if Path(x or ".").resolve() not in (ROOT, ROOT / "benchmarks")]

STAGES = ("label", "scenes")


def stage_args(a) -> list[str]:
    return [
        f"objects.count={a.objects}",
        "analyze.contacts=400",
        "label.pairs_per_object=8",
        "label.angles_per_pair=2",
        "label.trials=2",
        f"scenes.num_scenes={a.scenes}",
        f"scenes.scenes_per_shard={a.scenes_per_shard}",
        "scenes.object_counts=[3]",
        "camera=small",
        "volume.keep_after=[6]",
        "progress=false",
    ]


def _children(pid: int) -> list[int]:
    out, todo = [], [pid]
    parents: dict = {}
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            with contextlib.suppress(OSError, IndexError, ValueError):
                parents.setdefault(int((p / "stat").read_text().rpartition(")")[2].split()[1]), []).append(int(p.name))
    while todo:
        for c in parents.get(todo.pop(), ()):
            out.append(c)
            todo.append(c)
    return out


class Chaos(threading.Thread):
    """Kills while ``stop`` is not set: a random unit's worker every ``worker_every`` s on average,
    one worker node every ``node_every`` s (Ray; replaced at once)."""

    def __init__(self, a, cluster, driver: subprocess.Popen, rng: random.Random, counts: dict):
        super().__init__(daemon=True)
        self.a, self.cluster, self.driver, self.rng, self.counts = a, cluster, driver, rng, counts
        self.stop = threading.Event()
        self.errors: list[str] = []

    def _unit_workers(self) -> list[int]:
        from tests.ray_nodes import cmdline

        if self.cluster is None:
            return [p for p in _children(self.driver.pid) if "spawn_main" in cmdline(p)]
        return [p for n in self.cluster.nodes if n != "head" for p in self.cluster.running_units(n)]

    def run(self) -> None:
        next_node = time.monotonic() + self.a.node_kill_every
        while not self.stop.wait(self.rng.expovariate(1.0 / self.a.worker_kill_every)):
            try:
                workers = self._unit_workers()
                if workers:
                    try:
                        os.kill(self.rng.choice(workers), signal.SIGKILL)
                        self.counts["worker_kills"] += 1
                    except ProcessLookupError:
                        pass
                if self.cluster is not None and time.monotonic() >= next_node:
                    nodes = [n for n in self.cluster.nodes if n != "head"]
                    if nodes:
                        victim = self.rng.choice(nodes)
                        self.cluster.kill_node(victim)
                        self.counts["node_kills"] += 1
                        self.counts["replacements"] += 1
                        self.cluster.add_node(f"r{self.counts['replacements']}", self.a.cpus_per_node)
                    next_node = time.monotonic() + self.a.node_kill_every
            except Exception as e:  # noqa: BLE001 - reported in the JSON line, the run goes on
                self.errors.append(f"{type(e).__name__}: {e}")


def run_stage_cmd(a, cluster, out: Path, stage: str, env: dict, chaos: dict | None, rng: random.Random) -> int:
    executor = (
        ["executor=ray", f"executor.address={cluster.address}"]
        if cluster is not None
        else ["executor=process", f"executor.workers={a.nodes * a.cpus_per_node}"]
    )
    cmd = [
        sys.executable,
        "-m",
        "datagen",
        f"stage={stage}",
        f"out={out}",
        *stage_args(a),
        *executor,
        f"executor.retries={a.retries}",
    ]
    with open(out.parent / f"{out.name}-{stage}.log", "a") as log:
        proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
        thread = None
        if chaos is not None:
            thread = Chaos(a, cluster, proc, rng, chaos)
            thread.start()
        code = proc.wait()
        if thread is not None:
            thread.stop.set()
            thread.join(timeout=300)
            chaos["errors"] += thread.errors
    return code


def account(out: Path, stage_dirs: dict) -> dict:
    """Units done, redone, lost and duplicated, from the manifests and the outputs."""
    from datagen.fileio import Manifest
    from datagen.runner import check_output

    done = redone = lost = duplicated = units = 0
    for _stage, folder in stage_dirs.items():
        rows = Manifest(folder / "manifest.jsonl").read()
        outputs = {p.stem: p for p in folder.glob("*.h5")}
        final: dict = {}
        for r in rows:
            if r["status"] in ("ok", "done"):
                final.setdefault(r["unit"], []).append(r["status"])
        redone += sum(1 for r in rows if r["status"] == "retried")
        recorded = {r["unit"] for r in rows}
        for u in recorded | set(outputs):
            units += 1
            oks = final.get(u, [])
            verified = u in outputs and check_output(outputs[u]) is None
            if not oks or not verified:
                lost += 1
            else:
                done += 1
            # one `ok` per unit; a later run's `done` lines re-state it, they do not add one
            if oks.count("ok") > 1 or u not in recorded:  # done twice, or an output no unit owns
                duplicated += 1
    return {"units": units, "done": done, "redone": redone, "lost": lost, "duplicated": duplicated}


def digest(folder: Path) -> str:
    proc = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "dataset_digest.py"), str(folder)], capture_output=True, text=True, timeout=1800
    )
    return proc.stdout.strip().splitlines()[-1].split()[0] if proc.returncode == 0 and proc.stdout.strip() else ""


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", type=int, default=300)
    p.add_argument("--scenes-per-shard", type=int, default=2)
    p.add_argument("--objects", type=int, default=4)
    p.add_argument("--nodes", type=int, default=2, help="worker nodes (Ray) or 'nodes x cpus' local workers")
    p.add_argument("--cpus-per-node", type=int, default=1)
    p.add_argument("--worker-kill-every", type=float, default=15.0, help="mean seconds between worker kills")
    p.add_argument("--node-kill-every", type=float, default=60.0, help="seconds between node kills (Ray)")
    p.add_argument("--retries", type=int, default=4)
    p.add_argument("--executor", choices=["ray", "process"], default="ray")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--tmp", default=None, help="parent of the temporary folder (default: the system's)")
    p.add_argument("--smoke", action="store_true", help="a few units on local processes (seconds)")
    a = p.parse_args()
    if a.smoke:
        a.scenes, a.scenes_per_shard, a.objects, a.executor, a.worker_kill_every = 2, 1, 2, "process", 5.0
    rng = random.Random(a.seed)
    root = Path(tempfile.mkdtemp(prefix="chaos-", dir=a.tmp))
    home = root / "home"
    home.mkdir()
    ray_tmp = Path(tempfile.mkdtemp(prefix="dgch"))  # short: Ray's socket paths
    # a HOME of its own: the cluster's token and Ray's files never touch the user's ~/.ray
    os.environ.update(
        HOME=str(home),
        RAY_TMPDIR=str(ray_tmp),
        RAY_USAGE_STATS_ENABLED="0",
        PYTHONPATH=os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])]),
    )
    for v in ("RAY_ADDRESS", "RAY_AUTH_TOKEN", "RAY_AUTH_TOKEN_PATH"):
        os.environ.pop(v, None)
    cluster = None
    result: dict = {
        "benchmark": "chaos",
        "executor": a.executor,
        "scenes": a.scenes,
        "objects": a.objects,
        "nodes": a.nodes,
        "cpus_per_node": a.cpus_per_node,
        "smoke": a.smoke,
    }
    try:
        base = root / "base"
        env = dict(os.environ)
        for stage in ("meshes", "analyze"):  # the inputs, made once, locally
            subprocess.run(
                [sys.executable, "-m", "datagen", f"stage={stage}", f"out={base}", *stage_args(a), "executor=process"],
                cwd=ROOT,
                env=env,
                check=True,
                capture_output=True,
                timeout=3600,
            )
        if a.executor == "ray":
            from tests.ray_nodes import Cluster

            cluster = Cluster({f"n{i}": a.cpus_per_node for i in range(a.nodes)}, head_cpus=0, root=str(ray_tmp)).start()
            env = dict(cluster.env, PYTHONPATH=os.environ["PYTHONPATH"])
        walls = {}
        chaos = {"worker_kills": 0, "node_kills": 0, "replacements": 0, "errors": []}
        resumed = 0
        for name in ("undisturbed", "chaos"):
            out = root / name
            shutil.copytree(base, out, symlinks=True)
            t0 = time.perf_counter()
            for stage in STAGES:
                code = run_stage_cmd(a, cluster, out, stage, env, chaos if name == "chaos" else None, rng)
                if code != 0 and name == "chaos":
                    resumed += 1  # units failed past their retries: the command run again
                    code = run_stage_cmd(a, cluster, out, stage, env, None, rng)
                if code != 0:
                    raise RuntimeError(f"{name} {stage} exited {code}: see {out.parent / f'{out.name}-{stage}.log'}")
            walls[name] = time.perf_counter() - t0
        dirs = {s: root / "chaos" / ("labels" if s == "label" else "scenes") / "demo" for s in STAGES}
        result.update(account(root / "chaos", dirs))
        same = all(digest(root / "chaos" / sub) == digest(root / "undisturbed" / sub) != "" for sub in ("labels", "scenes"))
        result.update(
            {
                "worker_kills": chaos["worker_kills"],
                "node_kills": chaos["node_kills"],
                "reruns_after_spent_retries": resumed,
                "digest_equal": same,
                "wall_s_undisturbed": round(walls["undisturbed"], 1),
                "wall_s_chaos": round(walls["chaos"], 1),
                "overhead": round(walls["chaos"] / walls["undisturbed"], 3),
                "chaos_errors": chaos["errors"][:3],
                "cpus": os.cpu_count(),
                "machine": platform.machine(),
            }
        )
        result["ok"] = result["lost"] == 0 and result["duplicated"] == 0 and same
    except Exception as e:  # noqa: BLE001 - one JSON line whatever happens
        result.update(ok=False, error=f"{type(e).__name__}: {str(e)[:500]}")
    finally:
        if cluster is not None:
            cluster.stop()
        shutil.rmtree(root, ignore_errors=True)
        shutil.rmtree(ray_tmp, ignore_errors=True)
    print(json.dumps(result))
    sys.exit(0 if result.get("ok") else 1)


if __name__ == "__main__":
    main()
