"""The skeleton every stage stands on: CLI, config validation, seeds, atomic outputs, manifests,
resume, and the executors (serial, process, ray) giving the same results."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from datagen.__main__ import UsageError, compose, main
from datagen.config import OUTPUT_SECTIONS, Config, ConfigError, validate
from datagen.units import Manifest, Unit, atomic_output, run_stage, unit_rng, unit_seed
from tests.unit_fns import runner_cfg, write_random

ROOT = Path(__file__).resolve().parents[1]


_cfg = runner_cfg


# ----------------------------------------------------------------------------- CLI and config
def test_help_lists_stages_and_groups():
    out = subprocess.run([sys.executable, "-m", "datagen", "--help"], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0
    for stage in ("meshes", "analyze", "label", "scenes", "train", "eval"):
        assert f"  {stage} " in out.stdout
    for group in ("objects", "gripper", "volume", "camera", "executor"):
        assert f"  {group} " in out.stdout
    assert "primitive" in out.stdout and "paper" in out.stdout


@pytest.mark.parametrize(
    "override, key",
    [
        ("stage=nosuchstage", "stage"),
        ("objects.count=-3", "objects.count"),
        ("volume.voxel_size_m=0", "volume.voxel_size_m"),
        ("gripper.max_opening_m=0", "gripper.max_opening_m"),
        ("camera.frames=abc", "camera.frames"),
        ("executor=nosuch", "executor"),
        ("not_a_key=1", "not_a_key"),
        ("volume.keep_after=[6,3]", "volume.keep_after"),
    ],
)
def test_bad_values_fail_with_one_line_naming_the_key(override, key, tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "datagen", override, f"out={tmp_path}"], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 2
    lines = [l for l in proc.stderr.splitlines() if l.strip()]
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith(f"error: {key}")
    assert not any(tmp_path.iterdir()), "nothing may be written before the config is valid"


def test_compose_defaults_and_overrides():
    cfg = compose([])
    assert cfg.stage.name == "pipeline" and cfg.objects.name == "demo" and cfg.executor.name == "process"
    cfg = compose(["stage=label", "objects=primitive", "executor=ray", "volume=paper", "out=/x/y", "seed=7"])
    assert (cfg.stage.name, cfg.objects.kind, cfg.objects.count) == ("label", "primitive", 200)
    assert cfg.volume.shape == (128, 128, 96)
    assert cfg.executor.name == "ray" and cfg.out == "/x/y" and cfg.seed == 7
    assert compose(["volume=default"]).volume.shape == (64, 64, 48)


def test_validate_collects_problems_and_names_first():
    cfg = Config()
    cfg.objects.count = 0
    cfg.analyze.approach_angles = 0
    with pytest.raises(ConfigError, match=r"^objects.count: .* \(and 1 more problem"):
        validate(cfg)


def test_every_bounded_field_is_checked_with_a_one_line_error_naming_it():
    """Each value range declared on a field (``bounded``) is enforced by the one generic check."""
    from dataclasses import fields, is_dataclass

    seen = 0
    for sec in fields(Config):
        if not is_dataclass(getattr(Config(), sec.name)):
            continue
        for f in fields(getattr(Config(), sec.name)):
            b = f.metadata.get("bounds")
            if not b:
                continue
            bad = [b["gt"]] if "gt" in b else []
            bad += ([b["ge"] - 1] if "ge" in b else []) + ([b["le"] + 1] if "le" in b else [])
            for v in bad:
                cfg = Config()
                setattr(getattr(cfg, sec.name), f.name, type(getattr(cfg, sec.name).__dict__[f.name])(v))
                with pytest.raises(ConfigError, match=rf"^{sec.name}\.{f.name}: must be .+, got "):
                    validate(cfg)
                seen += 1
    assert seen > 60


def test_folder_objects_need_a_path():
    with pytest.raises(UsageError, match="objects.path"):
        compose(["objects=folder"])


def test_config_round_trip_and_hash_stable():
    cfg = compose(["objects=primitive", "seed=3"])
    again = Config.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert again == cfg and again.hash("analyze") == cfg.hash("analyze")
    other = compose(["objects=primitive", "seed=4"])
    assert other.hash("analyze") != cfg.hash("analyze")
    # where and how it runs is not part of what it makes
    elsewhere = compose(["objects=primitive", "seed=3", "out=/elsewhere", "executor=ray", "progress=false"])
    assert all(elsewhere.hash(s) == cfg.hash(s) for s in OUTPUT_SECTIONS)


def test_stage_hash_and_resume_check_agree(tmp_path):
    """One table decides both: a later stage's keys leave the analysis hash alone and resume
    accepts them; a key of the stage's own section changes the hash and resume refuses."""
    base = compose(["objects=primitive", "seed=3"])
    later = compose(["objects=primitive", "seed=3", "eval.approach_m=0.07", "train.epochs=3"])
    own = compose(["objects=primitive", "seed=3", "analyze.approach_angles=7"])
    assert later.hash("analyze") == base.hash("analyze") and later.hash("eval") != base.hash("eval")
    assert own.hash("analyze") != base.hash("analyze")
    units = _units(tmp_path, 2)
    for c in (base, later, own):
        c.executor.name = "serial"
    run_stage("analyze", base, units, write_random, tmp_path)
    assert json.loads((tmp_path / "config.json").read_text())["config_hash"] == base.hash("analyze")
    assert run_stage("analyze", later, units, write_random, tmp_path).done_before == 2
    with pytest.raises(ValueError, match=r"another config \(analyze.approach_angles: 64 -> 7\)"):
        run_stage("analyze", own, units, write_random, tmp_path)


def test_output_root_is_made_absolute(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert compose(["out=rel/run"]).out == str(tmp_path / "rel" / "run")


# ----------------------------------------------------------------------------- seeds
def test_unit_seeds_depend_only_on_seed_stage_and_id():
    a = unit_seed(0, "label", "obj-1")
    assert a == unit_seed(0, "label", "obj-1")
    assert len({a, unit_seed(1, "label", "obj-1"), unit_seed(0, "scenes", "obj-1"), unit_seed(0, "label", "obj-2")}) == 4
    x = unit_rng(5, "s", "u").random(8)
    np.testing.assert_array_equal(x, unit_rng(5, "s", "u").random(8))
    # the stored seed alone recreates the stream
    np.testing.assert_array_equal(x, np.random.default_rng(unit_seed(5, "s", "u")).random(8))


# ----------------------------------------------------------------------------- atomic outputs
def test_atomic_output_leaves_nothing_on_failure(tmp_path):
    final = tmp_path / "out.txt"
    final.write_text("old and complete")
    with pytest.raises(RuntimeError), atomic_output(final) as tmp:
        Path(tmp).write_text("half")
        raise RuntimeError("crash mid-write")
    assert final.read_text() == "old and complete"
    assert [p.name for p in tmp_path.iterdir()] == ["out.txt"]


def test_atomic_output_folder(tmp_path):
    final = tmp_path / "obj"
    with atomic_output(final) as tmp:
        Path(tmp).mkdir()
        (Path(tmp) / "a.json").write_text("{}")
        assert not final.exists()
    assert (final / "a.json").is_file()


# ----------------------------------------------------------------------------- run_stage
def _units(d: Path, n=5, **payload):
    return [Unit(id=f"u{i}", output=str(d / f"u{i}.json"), payload=dict(payload)) for i in range(n)]


def _values(d: Path, n=5):
    return [json.loads((d / f"u{i}.json").read_text())["values"] for i in range(n)]


def test_resume_after_a_unit_raises(tmp_path):
    marker = tmp_path / "allow"
    units = _units(tmp_path, 4)
    units[2] = Unit(id="u2", output=str(tmp_path / "u2.json"), payload={"fail_marker": str(marker)})
    cfg = _cfg("serial")
    cfg.executor.retries = 1
    s = run_stage("t", cfg, units, write_random, tmp_path)
    assert (s.ok, s.failed) == (3, 1) and not s.success
    assert "planned failure" in s.failures[0][1]
    assert not (tmp_path / "u2.json").exists()
    rows = Manifest(tmp_path / "manifest.jsonl").read()
    # a line per attempt: the first failed and was run again, the second is final
    assert [(r["attempt"], r["status"]) for r in rows if r["unit"] == "u2"] == [(1, "retried"), (2, "failed")]
    marker.write_text("ok now")
    s2 = run_stage("t", cfg, units, write_random, tmp_path)
    assert (s2.ok, s2.done_before, s2.failed) == (1, 3, 0)
    # The resumed unit gets the same seed as it would have in the first run.
    ref = tmp_path / "ref"
    run_stage("t", cfg, _units(ref, 4), write_random, ref)
    assert _values(tmp_path, 4) == _values(ref, 4)
    assert json.loads((tmp_path / "config.json").read_text())["config_hash"] == cfg.hash("t")


def test_skip_unit_is_recorded_not_failed(tmp_path):
    units = _units(tmp_path, 2) + [Unit(id="bad", output=str(tmp_path / "bad.json"), payload={"bad_input": True})]
    s = run_stage("t", _cfg("serial"), units, write_random, tmp_path)
    assert (s.ok, s.skipped, s.failed) == (2, 1, 0) and s.success
    rows = {r["unit"]: r for r in Manifest(tmp_path / "manifest.jsonl").read()}
    assert rows["bad"]["status"] == "skipped" and "bad input in bad" in rows["bad"]["error"]
    assert rows["u0"]["status"] == "ok" and rows["u0"]["seed"] == unit_seed(0, "t", "u0")


def test_unit_that_keeps_failing_is_recorded_after_bounded_retries(tmp_path):
    units = _units(tmp_path, 2) + [Unit(id="doomed", output=str(tmp_path / "d.json"), payload={"always_fail": True})]
    cfg = _cfg("process")
    cfg.executor.retries = 2
    s = run_stage("t", cfg, units, write_random, tmp_path)
    assert (s.ok, s.failed) == (2, 1)
    rows = [r for r in Manifest(tmp_path / "manifest.jsonl").read() if r["unit"] == "doomed"]
    assert [(r["attempt"], r["status"]) for r in rows] == [(1, "retried"), (2, "retried"), (3, "failed")]
    assert all("always fails" in r["error"] for r in rows)


def test_process_worker_killed_mid_unit_is_retried(tmp_path):
    units = _units(tmp_path, 4)
    units[1] = Unit(id="u1", output=str(tmp_path / "u1.json"), payload={"kill_marker": str(tmp_path / "killed")})
    s = run_stage("t", _cfg("process"), units, write_random, tmp_path)
    assert (tmp_path / "killed").exists(), "the worker should have died once"
    assert (s.ok, s.failed) == (4, 0)
    assert _values(tmp_path, 4) == _values_ref(tmp_path / "ref", 4)


def _values_ref(d, n):
    run_stage("t", _cfg("serial"), _units(d, n), write_random, d)
    return _values(d, n)


@pytest.mark.parametrize("executor", ["process", "ray"])
def test_executors_give_the_serial_results(executor, tmp_path):
    ref = _values_ref(tmp_path / "serial", 6)
    d = tmp_path / executor
    s = run_stage("t", _cfg(executor), _units(d, 6), write_random, d)
    assert (s.ok, s.failed) == (6, 0) and s.counts == {"numbers": 24}
    assert _values(d, 6) == ref


def test_main_runs_a_stage_and_reports_missing_inputs(tmp_path, capsys):
    # stage=analyze without an object set: one clear error line, exit 1, no traceback.
    rc = main(["stage=analyze", f"out={tmp_path}", "executor=serial", "progress=false"])
    err = capsys.readouterr().err
    assert rc == 1
    assert "stage=meshes" in err and "Traceback" not in err


def test_schema_defaults_are_the_command_line_defaults():
    """Config() in code and `python -m datagen` with no arguments mean the same run."""
    expected = Config().to_dict()
    expected["out"] = str(Path(expected["out"]).resolve())  # the CLI makes the root absolute
    assert compose([]).to_dict() == expected


def test_a_rerun_sweeps_temporaries_of_a_killed_run(tmp_path):
    from datagen.fileio import HOST, host_tag

    stale = tmp_path / f".u0.json.tmp-{host_tag(HOST)}-999999999-abcd"  # a pid no process can have
    stale.write_text("half")
    (tmp_path / f".u1.json.tmp-{host_tag(HOST)}-999999998-ffff").mkdir()
    s = run_stage("t", _cfg("serial"), _units(tmp_path, 2), write_random, tmp_path)
    assert s.ok == 2 and not list(tmp_path.glob(".*.tmp-*"))


def test_unreadable_input_is_one_line_not_a_traceback(tmp_path, capsys):
    bad = tmp_path / "scenes" / "demo"
    bad.mkdir(parents=True)
    (bad / "shard-00000.h5").write_bytes(b"not an hdf5 file")
    rc = main(["stage=preview", f"out={tmp_path}", "progress=false"])
    err = capsys.readouterr().err
    assert rc == 1 and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_rerun_with_another_config_is_refused_not_silently_mixed(tmp_path):
    cfg = _cfg("serial")
    assert run_stage("analyze", cfg, _units(tmp_path, 2), write_random, tmp_path).ok == 2
    # executor settings and a larger set are no change to the outputs: resume
    cfg.executor.workers = 1
    cfg.objects.count = 10
    assert run_stage("analyze", cfg, _units(tmp_path, 3), write_random, tmp_path).done_before == 2
    cfg.analyze.approach_angles = 32
    with pytest.raises(ValueError, match=r"analyze.approach_angles: 64 -> 32"):
        run_stage("analyze", cfg, _units(tmp_path, 3), write_random, tmp_path)
    # a later stage's section does not concern this stage
    cfg.analyze.approach_angles = 64
    cfg.train.epochs = 99
    assert run_stage("analyze", cfg, _units(tmp_path, 3), write_random, tmp_path).done_before == 3
