"""The command line as Hydra's users know it: -m sweeps through launcher plugins (the basic one
and submitit's local executor), hydra.* keys honoured or refused in one line, +key checked
against the schema, Hydra's --cfg/--resolve/--info/--shell-completion output, and the run
record (run.json) beside every config.json."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from datagen.hydra_cli import expand_sweep

ROOT = Path(__file__).resolve().parents[1]
TINY_MESHES = ["stage=meshes", "objects=primitive", "objects.count=2", "executor=serial", "progress=false"]


def cli(*args: str, cwd: Path = ROOT, timeout: int = 240) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "datagen", *args], cwd=cwd, capture_output=True, text=True, timeout=timeout)


def one_error_line(proc: subprocess.CompletedProcess) -> str:
    lines = [l for l in proc.stderr.splitlines() if l.strip()]
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("error: "), lines[0]
    return lines[0]


def _jobs(sweep_root: Path) -> dict[int, Path]:
    """job number -> the job's meshes folder, from the one sweep under ``sweep_root``."""
    sweeps = sorted(sweep_root.glob("multirun/*/*"))
    assert len(sweeps) == 1, sweeps
    assert (sweeps[0] / "multirun.yaml").is_file()  # Hydra's own record of the sweep
    return {int(p.parent.parent.name): p for p in sweeps[0].glob("*/meshes/primitive")}


def _check_job(folder: Path, seed: int) -> None:
    cfg = json.loads((folder / "config.json").read_text())
    assert cfg["config"]["seed"] == seed
    run = json.loads((folder / "run.json").read_text())
    assert f"seed={seed}" in run["argv"] and run["sweep_job"] is not None
    assert run["config_hash"] == cfg["config_hash"]
    assert json.loads((folder / "catalog.json").read_text())
    assert (folder / run["log"]).is_file()


@pytest.mark.slow
def test_a_two_seed_sweep_runs_through_the_basic_launcher(tmp_path):
    proc = cli("-m", *TINY_MESHES, "seed=0,1", f"out={tmp_path}")
    assert proc.returncode == 0, proc.stderr[-3000:]
    jobs = _jobs(tmp_path)
    assert sorted(jobs) == [0, 1]
    for num, folder in jobs.items():
        _check_job(folder, seed=num)
        assert (folder.parents[1] / ".hydra" / "overrides.yaml").is_file()
    # each job's meshes differ: the seeds reached the stage
    a, b = (json.loads((jobs[i] / "catalog.json").read_text()) for i in (0, 1))
    assert a != b


@pytest.mark.slow
def test_a_two_seed_sweep_runs_through_submitit_local(tmp_path):
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher", reason="the 'slurm' extra: pip install '.[slurm]'")
    proc = cli(
        "--multirun",
        *TINY_MESHES,
        "seed=range(0,2)",
        f"out={tmp_path}",
        "hydra/launcher=submitit_local",
        "hydra.launcher.timeout_min=5",
        timeout=400,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    jobs = _jobs(tmp_path)
    assert sorted(jobs) == [0, 1]
    for num, folder in jobs.items():
        _check_job(folder, seed=num)
    # the jobs ran in submitit's own processes: its folder of job records is beside them
    assert list(tmp_path.glob("multirun/*/*/.submitit/*"))
    runs = [json.loads((f / "run.json").read_text()) for f in jobs.values()]
    assert len({r["pid"] for r in runs}) == 2


def test_sweep_syntax_expands_as_the_basic_sweeper_does():
    jobs = expand_sweep(["stage=meshes", "seed=range(0,3)", "objects=glob(pr*)"])
    assert len(jobs) == 6
    assert {tuple(j) for j in jobs} >= {
        ("stage=meshes", "seed=0", "objects=primitive"),
        ("stage=meshes", "seed=2", "objects=procedural"),
    }
    assert expand_sweep(["seed=0,1"]) == [["seed=0"], ["seed=1"]]


@pytest.mark.parametrize(
    "args, starts",
    [
        (["-m", "seed=0,1", "camera.frames=abc"], "error: camera.frames"),  # every job checked first
        (["seed=0,1"], "error: Ambiguous value for argument 'seed=0,1'"),  # a sweep needs -m
        (["+foo=1"], "error: foo: Key 'foo' not in 'Config'"),  # + outside the schema
        (["+label.trails=9"], "error: label.trails: Key 'trails' not in 'LabelConfig'"),
        (["label.trails=9"], "error: label.trails"),  # the typo without +, the same line
        (["hydra.sweep.dir=/nowhere"], "error: hydra.sweep.dir: applies to -m/--multirun"),
        (["hydra/launcher=submitit_local"], "error: hydra/launcher: applies to -m/--multirun"),
        (["hydra.job.name=x"], "error: hydra.job.name: not used by datagen"),
        (["-m", "seed=0,1", "hydra/launcher=nosuch"], "error: hydra/launcher: unknown option 'nosuch'"),
        (["-m", "seed=0,1", "hydra/launcher=submitit_local", "hydra.launcher.nosuch=1"], "error: hydra.launcher.nosuch: "),
        (["hydra.job.chdir=maybe"], "error: hydra.job.chdir: must be true or false"),
        (["--cfg", "nosuch"], "error: argument --cfg/-c: invalid choice: 'nosuch'"),
        (["--resolve"], "error: --resolve: can only be used with --cfg"),
        (["--shell-completion"], "error: --shell-completion: give install="),
        (["-cp", "elsewhere"], "error: --config-path/-cp: not supported"),
        (["--nosuch"], "error: unknown flag '--nosuch'"),
    ],
)
def test_refusals_are_one_line_and_write_nothing(args, starts, tmp_path):
    proc = cli(*args, f"out={tmp_path / 'o'}", timeout=120)
    assert proc.returncode == 2, (proc.stdout[-2000:], proc.stderr[-2000:])
    assert one_error_line(proc).startswith(starts)
    assert not (tmp_path / "o").exists()


def test_plus_key_in_the_schema_is_hydras_append_error_and_plus_group_is_left_to_hydra(tmp_path):
    from datagen.__main__ import UsageError, compose

    with pytest.raises(UsageError, match="An item is already at 'label.trials'"):
        compose(["+label.trials=9"])
    with pytest.raises(UsageError, match="label.trials.x: Key 'x' not in a value"):
        compose(["+label.trials.x=9"])
    # a group choice with + is Hydra's business (recipe is already in the defaults list)
    with pytest.raises(UsageError, match="Multiple values for recipe"):
        compose(["+recipe=paper"])


def test_cfg_prints_yaml_as_hydra_does():
    job = cli("stage=meshes", "seed=5", "--cfg", "job", timeout=120)
    assert job.returncode == 0, job.stderr
    d = yaml.safe_load(job.stdout)
    assert d["stage"]["name"] == "meshes" and d["seed"] == 5 and "hydra" not in d
    hyd = yaml.safe_load(cli("--cfg", "hydra", timeout=120).stdout)
    assert hyd["hydra"]["run"]["dir"] == "${out}" and hyd["hydra"]["sweep"]["subdir"] == "${hydra.job.num}"
    both = yaml.safe_load(cli("--cfg", "all", timeout=120).stdout)
    assert "hydra" in both and "stage" in both
    resolved = yaml.safe_load(cli("--cfg", "hydra", "--resolve", "out=/some/root", timeout=120).stdout)
    assert resolved["hydra"]["run"]["dir"] == "/some/root"
    one = cli("--cfg", "job", "--package", "objects", "objects=primitive", timeout=120)
    assert one.stdout.startswith("# @package objects") and yaml.safe_load(one.stdout)["kind"] == "primitive"
    # a bare --cfg is --cfg job
    assert yaml.safe_load(cli("--cfg", "stage=label", timeout=120).stdout)["stage"]["name"] == "label"


def test_info_shell_completion_and_help():
    info = cli("--info", "searchpath", timeout=120)
    assert info.returncode == 0 and "pkg://hydra.conf" in info.stdout and "conf" in info.stdout
    plugins = cli("--info", "plugins", timeout=120)
    assert plugins.returncode == 0 and "BasicLauncher" in plugins.stdout
    comp = cli("--shell-completion", "install=bash", timeout=120)
    assert comp.returncode == 0 and "complete" in comp.stdout and "hydra_bash_completion" in comp.stdout
    # the installed `datagen` command is what the completion script registers for
    query = subprocess.run(
        [sys.executable, "-m", "datagen", "--shell-completion", "query=bash"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        env={**__import__("os").environ, "COMP_LINE": "datagen objects=pr"},
    )
    assert query.returncode == 0 and "objects=primitive" in query.stdout and "objects=procedural" in query.stdout
    helped = cli("--help", timeout=60)
    assert helped.returncode == 0 and "-m, --multirun" in helped.stdout and "hydra/launcher=" in helped.stdout


def test_hydra_run_dir_is_the_output_root_and_chdir_runs_there(tmp_path):
    run_dir = tmp_path / "here"
    proc = cli(*TINY_MESHES, f"hydra.run.dir={run_dir}", timeout=240)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (run_dir / "meshes" / "primitive" / "catalog.json").is_file()
    clash = cli(*TINY_MESHES, f"hydra.run.dir={run_dir}", f"out={tmp_path / 'other'}", timeout=60)
    assert clash.returncode == 2 and "two output roots" in one_error_line(clash)

    moved = tmp_path / "moved"
    proc = cli(*TINY_MESHES, f"out={moved}", "hydra.job.chdir=true", "seed=1", cwd=tmp_path, timeout=240)
    assert proc.returncode == 0, proc.stderr[-2000:]
    run = json.loads((moved / "meshes" / "primitive" / "run.json").read_text())
    assert Path(run["cwd"]) == moved.resolve()
    # not chdir: the caller's folder
    assert json.loads((run_dir / "meshes" / "primitive" / "run.json").read_text())["cwd"] == str(ROOT)


def test_every_run_records_its_command_code_and_dependency_versions(tmp_path):
    from datagen.__main__ import main

    args = [*TINY_MESHES, f"out={tmp_path}", "seed=3"]
    assert main(args) == 0
    folder = tmp_path / "meshes" / "primitive"
    run = json.loads((folder / "run.json").read_text())
    assert run["command"].startswith("python -m datagen ") and "seed=3" in run["command"]
    assert run["argv"] == args and run["overrides"] == args and run["sweep_job"] is None
    assert run["config_hash"] == json.loads((folder / "config.json").read_text())["config_hash"]
    assert run["code"]["package"] == __import__("datagen").__version__
    if (ROOT / ".git").exists():
        assert len(run["code"]["commit"] or "") == 40
    deps = run["dependencies"]
    for name in ("numpy", "mujoco", "h5py", "hydra-core", "omegaconf"):
        assert name in deps and deps[name][0].isdigit()
    assert run["cpu"] and run["python"] == sys.version.split()[0]
    log = (folder / run["log"]).read_text()
    assert "meshes run: python -m datagen" in log


@pytest.mark.slow
@pytest.mark.cluster
def test_a_two_seed_sweep_runs_through_the_ray_launcher(tmp_path):
    """hydra-ray-launcher (the `ray` extra) with this project's Ray: each job a Ray task on a local
    instance the launcher starts (in the suite's own HOME and Ray temp folder)."""
    pytest.importorskip("hydra_plugins.hydra_ray_launcher", reason="the 'ray' extra: pip install '.[ray]'")
    proc = cli(
        "-m",
        *TINY_MESHES,
        "seed=0,1",
        f"out={tmp_path}",
        "hydra/launcher=ray",
        "+hydra.launcher.ray.init.num_cpus=2",
        "+hydra.launcher.ray.init.include_dashboard=false",
        timeout=400,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    jobs = _jobs(tmp_path)
    assert sorted(jobs) == [0, 1]
    for num, folder in jobs.items():
        _check_job(folder, seed=num)
