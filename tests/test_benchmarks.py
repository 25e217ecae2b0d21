"""Every benchmark, and every script the README tells users to run, run as a user runs it: a
fresh process (this interpreter, the checkout on PYTHONPATH) in an empty folder, at smoke size.

Each must exit 0 and print exactly one JSON line holding the keys its figures are quoted with
in the README and docs/, with finite values of the right type. No speed is checked: a smoke run
is not a measurement. A benchmark added to ``benchmarks/`` without an entry in ``SMOKE`` fails
``test_every_benchmark_has_a_smoke_run``."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
BENCHMARKS = sorted(p.stem for p in (ROOT / "benchmarks").glob("*.py") if p.name != "_common.py")


def run_script(
    script: str, args: list[str], cwd: Path, env_path: list[Path] = (), timeout: int = 900, check: bool = True
) -> subprocess.CompletedProcess:
    """``python SCRIPT ARGS`` in ``cwd`` with the checkout (and ``env_path``) on PYTHONPATH."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), *map(str, env_path)])}
    proc = subprocess.run(
        [sys.executable, str(ROOT / script), *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout
    )
    if check:
        assert proc.returncode == 0, f"{script} {' '.join(args)} exited {proc.returncode}:\n{proc.stderr[-4000:]}"
    return proc


def one_json_line(proc: subprocess.CompletedProcess) -> dict:
    lines = [ln for ln in proc.stdout.splitlines() if ln.strip()]
    assert len(lines) == 1, f"expected one JSON line on stdout, got {len(lines)}:\n{proc.stdout[-2000:]}"
    out = json.loads(lines[0])
    assert isinstance(out, dict)
    return out


def number(x, lo: float = -math.inf, integer: bool = False):
    """A finite int or float (not a bool), at least ``lo``."""
    assert isinstance(x, int if integer else (int, float)) and not isinstance(x, bool), f"not a number: {x!r}"
    assert math.isfinite(x) and x >= lo, x
    return x


def positive(x):
    number(x)
    assert x > 0, x
    return x


def rate(r: dict, nonempty: bool = True) -> dict:
    """A rate as ``labeling.report.rate`` writes it: k of n, the rate and its Wilson interval."""
    assert set(r) == {"k", "n", "rate", "ci95"}, r
    number(r["k"], 0, True)
    number(r["n"], r["k"], True)
    if nonempty:
        assert r["n"] > 0, r
    if r["n"]:
        assert r["rate"] == pytest.approx(r["k"] / r["n"])
        lo, hi = r["ci95"]
        assert 0 <= lo <= r["rate"] <= hi <= 1, r
    return r


# ----------------------------------------------------------------------------- the benchmarks
def check_label(o):
    # docs/dataset-format.md quotes the trial rate, its limit and ratio, labels per core-second,
    # the agreement with the fine reference per class, the protocols and the contact models
    assert o["benchmark"] == "label" and o["smoke"] is True and o["objects"] == 2
    assert set(o["per_object"]) == {"primitive-0000-box", "primitive-0001-cylinder"}
    for k in ("trials_per_core_s", "limit_trials_per_core_s", "ratio_to_limit", "labels_per_core_s"):
        positive(o[k])
    number(o["trials"], 1, True)
    number(o["limit_trials_timed"], 1, True)
    number(o["pairs_labelled"], 1, True)
    number(o["steps_per_trial"], 1)  # the mean over the simulated trials (early stops end sooner)
    assert o["candidates"] == rate(o["candidate_fail_share"])["n"]
    assert isinstance(o["objects_below_min_class_share"], list)
    ref = o["reference"]
    assert (ref["timestep_s"], ref["iterations"], ref["ls_iterations"]) == (0.001, 100, 50)
    assert ref["reference_positives"] + ref["reference_negatives"] == ref["candidates"] > 0
    by_class = ref["agreement_by_class"]
    assert rate(by_class["positive"])["n"] == ref["reference_positives"]
    assert rate(by_class["negative"])["n"] == ref["reference_negatives"]
    rate(ref["agreement_by_fast_label"]["positive"])
    rate(ref["agreement_by_fast_label"]["negative"])
    number(ref["cpu_seconds"], 0)
    p = o["protocols"]
    assert rate(p["labels_differ"])["n"] == ref["candidates"]
    number(p["positive_touch"], 0, True)
    number(p["positive_lift"], 0, True)
    # the flip rate is measured on the audit sample (at the smoke size every pair)
    assert 0 < rate(o["contact_models"]["pair_labels_flip"])["n"] <= o["pairs_labelled"]
    assert o["contact_models"]["compared"] == "patch vs point"
    assert set(o["targets"]) >= {"candidate_fail_share", "agreement_per_class", "ratio_to_limit"}
    positive(o["wall_s"])


def test_label_compare_smoke(tmp_path):
    """``benchmarks/label.py --compare``: the rule before and the defaults side by side in one
    line (cost, agreement with the fine reference, reproducibility under a second seed, the flip
    rate, the new rule against the full budget)."""
    o = one_json_line(run_script("benchmarks/label.py", ["--smoke", "--compare"], tmp_path))
    assert o["benchmark"] == "label" and o["mode"] == "compare" and o["smoke"] is True and o["objects"] == 2
    ref = o["reference"]
    assert (ref["timestep_s"], ref["iterations"]) == (0.001, 100)
    assert ref["reference_positives"] + ref["reference_negatives"] == ref["pairs"] > 0
    for key in ("before", "new"):
        r = o[key]
        for k in ("labels_per_core_s", "trials_per_core_s", "steps_per_trial", "cpu_s"):
            positive(r[k])
        number(r["trials"], 1, True)
        assert rate(r["agreement_by_class"]["positive"])["n"] == ref["reference_positives"]
        assert rate(r["agreement_by_class"]["negative"])["n"] == ref["reference_negatives"]
        for cls in ("positive", "negative"):
            rate(r["reproducibility_by_class"][cls])
        assert rate(r["flip_rate"])["n"] == r["pairs_audited"] <= r["pairs_labelled"]
    assert o["before"]["steps_per_trial"] == 825.0 and o["new"]["steps_per_trial"] <= 825.0
    assert o["new"]["trials"] < o["before"]["trials"]
    for k in ("labels_per_core_s", "trials_per_core_s", "steps_per_trial"):
        assert o["ratio_new_to_before"][k] == pytest.approx(o["new"][k] / o["before"][k], abs=2e-3)
    for k in ("pair_label_same_positive", "pair_label_same_negative", "candidate_label_same", "trial_outcome_same"):
        rate(o["new_vs_full_budget"][k])
    assert len(o["load_average"]) == 3


def check_analyze(o):
    assert o["benchmark"] == "analyze" and o["smoke"] is True and len(o["objects"]) == 1
    for k in ("stage_poses_per_s", "raw_fcl_collide_per_s", "ratio", "seconds_per_object"):
        positive(o[k])
    assert o["agree"] is True  # the stage's answers equal plain FCL on every pose
    for row in o["objects"].values():
        for k in ("stage_poses_per_s", "raw_fcl_collide_per_s", "plain_fcl_poses_per_s", "seconds_per_object"):
            positive(row[k])
        assert 0 <= row["collision_free_fraction"] <= 1 and row["agree"] is True
        assert set(row["seconds"]) >= {"collision"}


def check_detect(o):
    # README: total ms per method and volume with its main step (score, network, approach, ray
    # march) and total_over_1s
    assert o["benchmark"] == "detect" and o["smoke"] is True and set(o["volumes"]) == {"smoke"}
    v = o["volumes"]["smoke"]
    assert v["shape"] == [48, 48, 36] and v["voxel_size_m"] == 0.008
    positive(v["fusion_640x480_ms"])
    # every method gets as far as a grasp (each step of its detector ran)
    steps = {
        "antipodal": ("ray_march", "score", "approach", "cluster"),
        "normal": ("approach", "cluster"),
        "cpn": ("ray_march", "score", "approach", "cluster"),
        "cpn_antipodal": ("score", "approach", "cluster"),
        "vgn": ("resample", "network", "approach"),
        "vpn": ("score", "approach", "nms"),
        "cgn": ("cloud", "network", "approach", "cluster"),
    }
    if o["weights"]["cgn"] == "skipped (the cgn extra is not installed)":
        from training.cgn import available

        assert not available()
        del steps["cgn"]
    assert set(v["methods"]) == set(steps), "every method runs (the shipped CPN, VGN and VPN checkpoints, cgn with its extra)"
    for m, row in v["methods"].items():
        for k in ("total", *steps[m]):
            positive(row["steps_ms"][k])
        assert row["total_over_1s"] == pytest.approx(row["steps_ms"]["total"] / 1e3, abs=1e-3)
        positive(row["total_min_ms"])
        positive(row["total_over_fusion"])
        number(row["grasps"], 1, True)
        assert isinstance(row["stats"], dict)
    assert o["cpn_weights"] == o["weights"]["cpn"] == "cpn-default.pt"


def check_meshes(o):
    assert o["benchmark"] == "meshes" and o["smoke"] is True and o["primitive_objects"] == 2
    for k in (
        "primitive_objects_per_s",
        "coacd_s_per_object_mean",
        "cache_hit_s_per_object",
        "cache_hit_over_miss",
        "speedup_vs_library_defaults",
    ):
        positive(o[k])
    assert set(o["coacd_s_per_object"]) == set(o["library_defaults_s"]) == {"primitive-0004-l_shape"}
    number(o["coacd_hulls"]["primitive-0004-l_shape"], 1, True)
    check_watertight(o["watertight"], {"fixture:open_bottle", "fixture:sliver_box"})
    d = o["dense"]  # README: a dense scan imports in bounded time and memory
    assert d["faces"] >= 5000 and d["max_faces"] == 2000 and 0 < d["decimated_to"] <= 2000
    for k in ("import_s", "import_s_over_read_s", "peak_rss_mb", "volume_rel_error"):
        number(d[k], 0)
    number(d["visual_faces"], 1, True)


def check_watertight(w, names):
    # README: per object what was done, the seconds and the distances; made solids, converted,
    # none past the bound
    assert set(w["objects"]) == names and w["count"] == len(names)
    assert w["skipped"] == sum("skipped" in r for r in w["objects"].values())
    assert w["converted"] == sum(r.get("method") == "convert" for r in w["objects"].values()) >= 1
    for row in w["objects"].values():
        if "skipped" in row:
            continue
        number(row["s"], 0)
        assert row["method"] in ("none", "repair", "union", "convert"), row
        if row["method"] == "convert":
            for k in ("hausdorff_mm", "mean_mm", "hausdorff_share"):
                number(row[k], 0)
            number(row["library_default"]["hausdorff_mm"], 0)
    positive(w["convert_s_over_library_default"])
    positive(w["hausdorff_over_library_default"])


def check_resume(o):
    assert o["benchmark"] == "resume" and o["smoke"] is True and o["units"] == 2
    for k in ("write_s", "resume_s", "resume_ms_per_unit", "resume_mb_per_s", "ratio_resume_to_sha256_only"):
        positive(o[k])
    number(o["sha256_only_s"], 0)


def check_scaling(o):
    assert o["benchmark"] == "scaling" and o["smoke"] is True and (o["objects"], o["scenes"]) == (2, 2)
    for stage, unit in (("label", "trials_run"), ("scenes", "scenes")):
        number(o[f"{stage}_{unit}"], 1, True)
        for k in ("wall_s_1w", "wall_s_2w", "per_s_1w", "per_s_2w", "efficiency_2w"):
            positive(o[f"{stage}_{k}"])
    assert o["scenes_scenes"] == 2
    positive(o["worker_peak_rss_mb"])


def check_scenes(o):
    assert o["benchmark"] == "scenes" and o["smoke"] is True
    assert o["setting"]["scenes"] == 1 and o["setting"]["objects"] == 3
    assert set(o["split_s_per_scene"]) == {"drop", "render", "fuse", "transfer_collision", "write"}
    for v in o["split_s_per_scene"].values():
        number(v, 0)
    # each step against its own limit measured in the same run
    assert set(o["limits"]) == {"render", "fuse", "transfer_collision"}
    for step, lim in o["limits"].items():
        assert lim["s"] == o["split_s_per_scene"][step]
        positive(lim["limit_s"]), positive(lim["ratio"])
    positive(o["poses_checked_per_scene"]), positive(o["fcl_poses_per_s"]), positive(o["checker_poses_per_s"])
    assert 0 < o["collision_checkers_s_per_scene"] <= o["split_s_per_scene"]["transfer_collision"]
    for k in (
        "s_per_scene",
        "cpu_s_per_scene",
        "target_s_per_scene",
        "cpu_vs_target",
        "render_fps",
        "bare_render_fps",
        "render_vs_bare",
        "fuse_ms_per_frame",
        "drop_mj_steps_per_s",
        "raw_read_s_per_volume",
        "dataset_volumes_per_s",
    ):
        positive(o[k])
    number(o["pairs_per_scene"], 1)
    number(o["pairs_positive_per_scene"], 0)


def check_train(o):
    # README and docs: training volumes/s, the loader's share, minutes per 1000 volume samples,
    # the crop speed-up; scripts/project_cost.py reads train_volumes_per_s and torch_threads
    assert o["benchmark"] == "train" and o["smoke"] is True and o["volume_shape"] == [64, 64, 48]
    for k in (
        "train_step_s",
        "train_volumes_per_s",
        "train_pairs_per_s",
        "minutes_per_1000_volume_samples",
        "infer_unet_s",
        "infer_pairs_per_s",
        "conv_gmac_per_volume",
        "train_conv_gflops_per_s",
        "matmul_gflops_per_s",
        "crop_train_step_s",
        "crop_train_volumes_per_s",
        "crop_speedup",
    ):
        positive(o[k])
    assert 0 <= o["loader_share_of_step"] <= 1
    number(o["torch_threads"], 1, True)
    assert o["crop_voxels"] == [16, 16, 16] and o["parameters"] > 1_000_000


def check_chaos(o):
    # docs/cluster.md: units done, redone, lost and duplicated (both 0), the kills, the digest, the overhead
    assert o["benchmark"] == "chaos" and o["smoke"] is True and o["executor"] == "process"
    number(o["units"], 1, True)
    assert o["done"] == o["units"], o
    assert o["lost"] == 0 and o["duplicated"] == 0, o
    number(o["redone"], 0, True)
    number(o["worker_kills"], 0, True)
    assert o["node_kills"] == 0  # no cluster at smoke size
    assert o["digest_equal"] is True and o["ok"] is True and o["chaos_errors"] == []
    for k in ("wall_s_undisturbed", "wall_s_chaos", "overhead"):
        positive(o[k])


# benchmark: (smoke arguments, check of its JSON line, slow)
def check_gpu(o):
    # the projection always; the measured lines only where torch sees CUDA (never on CI)
    import torch

    from training.cpn import conv_macs

    assert o["benchmark"] == "gpu" and o["smoke"] is True and o["cuda"] == torch.cuda.is_available()
    p = o["projection"]["default"]
    assert p["shape"] == [64, 64, 48]
    positive(p["cpu_unet_ms"])
    assert p["cpu_gflops_per_s"] == pytest.approx(p["unet_gflop"] / (p["cpu_unet_ms"] / 1e3), rel=0.02)
    assert p["projected_gpu_unet_ms"] == pytest.approx(p["unet_gflop"] / o["assumed_gpu_tflops"], rel=0.02)
    from training.cpn import CPNParams
    from training.methods import default_checkpoint

    shipped = default_checkpoint()
    params = (
        CPNParams.from_dict(torch.load(shipped, map_location="cpu", weights_only=False)["model_params"])
        if shipped
        else CPNParams()
    )
    assert p["unet_gflop"] == pytest.approx(2 * conv_macs(params, (64, 64, 48)) / 1e9, abs=1e-3)  # the detector's U-Net
    if o["cuda"]:
        m = o["measured"]
        positive(m["fusion_cpu_over_cuda"])
        positive(m["train_cpu_over_cuda"])
        assert m["detect"]["device"] == "cuda"
    else:
        assert o["measured"] is None and "no CUDA" in o["measured_skipped"]
        # the same lines on CUDA are refused with a clear error where there is none
        bad = run_script("benchmarks/detect.py", ["--smoke", "--device", "cuda"], ROOT, check=False)
        assert bad.returncode == 1 and "no CUDA device" in bad.stderr


SMOKE = {
    "analyze": (["--smoke"], check_analyze, False),
    "chaos": (["--smoke"], check_chaos, True),
    "detect": (["--smoke"], check_detect, False),
    "gpu": (["--smoke"], check_gpu, False),
    "label": (["--smoke"], check_label, False),
    "meshes": (["--smoke"], check_meshes, False),
    "resume": (["--smoke"], check_resume, False),
    "scaling": (["--smoke"], check_scaling, True),
    "scenes": (["--smoke"], check_scenes, False),
    "train": (["--smoke"], check_train, False),
}
_outputs: dict = {}


def smoke_output(name: str, tmp: Path) -> dict:
    """The JSON line of ``benchmarks/<name>.py --smoke`` run in the empty folder ``tmp`` (once per session)."""
    if name not in _outputs:
        args, _, _ = SMOKE[name]
        tmp.mkdir(parents=True, exist_ok=True)
        assert not any(tmp.iterdir())
        proc = run_script(f"benchmarks/{name}.py", args, tmp)
        _outputs[name] = one_json_line(proc)
    return _outputs[name]


def test_every_benchmark_has_a_smoke_run():
    assert BENCHMARKS and set(SMOKE) == set(BENCHMARKS), (
        f"benchmarks without a smoke run here: {sorted(set(BENCHMARKS) - set(SMOKE))}; gone: {sorted(set(SMOKE) - set(BENCHMARKS))}"
    )
    for name in BENCHMARKS:
        assert "--smoke" in (ROOT / "benchmarks" / f"{name}.py").read_text(), name


@pytest.mark.parametrize(
    "name", [pytest.param(b, marks=[pytest.mark.slow] if SMOKE.get(b, (0, 0, False))[2] else []) for b in BENCHMARKS]
)
def test_benchmark_smoke(name, tmp_path):
    assert name in SMOKE, f"benchmarks/{name}.py has no smoke run in tests/test_benchmarks.py"
    SMOKE[name][1](smoke_output(name, tmp_path / "run"))


def keys(o, prefix=""):
    """Every key path of a JSON object (``per_object``'s object ids left out)."""
    out = set()
    for k, v in o.items():
        out.add(prefix + k)
        if isinstance(v, dict) and k != "per_object":
            out |= keys(v, prefix + k + ".")
    return out


def test_readme_label_line_is_the_benchmarks(tmp_path):
    """The label benchmark's full JSON line quoted in the README has every key the benchmark
    prints now, and the prose beside it quotes that line's figures."""
    readme = (ROOT / "README.md").read_text()
    quoted = [ln for ln in readme.splitlines() if ln.startswith('{"benchmark": "label"')]
    assert len(quoted) == 1, "the README quotes one label benchmark line"
    line = json.loads(quoted[0])
    assert line["smoke"] is False and line["objects"] == 24
    assert keys(line) == keys(smoke_output("label", tmp_path / "run"))
    for k in ("trials_per_core_s", "limit_trials_per_core_s", "ratio_to_limit", "labels_per_core_s"):
        assert f"{line[k]:g}" in readme.replace(quoted[0], ""), k
    agree = line["reference"]["agreement_by_class"]
    for cls in ("positive", "negative"):
        assert f"({agree[cls]['k']}/{agree[cls]['n']};" in readme


def test_meshes_watertight_on_a_folder(tmp_path):
    """The README's ``benchmarks/meshes.py --only watertight --folder DEST``: the folder's files too."""
    import trimesh

    folder = tmp_path / "household" / "box"
    folder.mkdir(parents=True)
    box = trimesh.creation.box([0.04, 0.05, 0.06])
    trimesh.Trimesh(box.vertices, box.faces[1:], process=False).export(folder / "open_box.obj")  # one hole
    (tmp_path / "household" / "unreadable.obj").write_text("not a mesh\n")
    run = tmp_path / "run"
    run.mkdir()
    o = one_json_line(
        run_script("benchmarks/meshes.py", ["--smoke", "--only", "watertight", "--folder", str(tmp_path / "household")], run)
    )
    assert o["benchmark"] == "meshes.watertight" and "coacd_s_per_object" not in o
    names = {"fixture:open_bottle", "fixture:sliver_box", "file:box/open_box.obj", "file:unreadable.obj"}
    check_watertight(o["watertight"], names)
    assert "skipped" not in o["watertight"]["objects"]["file:box/open_box.obj"]
    assert "skipped" in o["watertight"]["objects"]["file:unreadable.obj"]
    assert o["dense"]["decimated_to"] <= 2000


# ----------------------------------------------------------------------------- the scripts
def test_project_cost_script(tiny_dataset, tmp_path):
    """``scripts/project_cost.py OUT --train-json BENCH.json`` on a measured tiny run, with the
    train benchmark's own JSON line."""
    train = smoke_output("train", tmp_path / "train-run")
    (tmp_path / "train.json").write_text(json.dumps(train) + "\n")
    o = one_json_line(
        run_script(
            "scripts/project_cost.py",
            [
                str(tiny_dataset),
                "--set",
                "demo",
                "--objects",
                "191",
                "--scenes",
                "8000",
                "--train-json",
                "train.json",
                "--epochs",
                "20",
            ],
            tmp_path,
        )
    )
    assert o["recipe"] == {"objects": 191, "scenes": 8000, "epochs": 20, "voxel_size_m": 0.006, "camera": [320, 240, 8]}
    assert set(o["measured"]) == {"meshes", "analyze", "label", "scenes"}
    assert o["measured"]["label"]["measured"] == 2 and o["measured"]["scenes"]["measured"] == 2
    h = o["core_hours"]
    assert set(h) == {"meshes", "analyze", "label", "scenes", "train", "total"}
    for stage in ("meshes", "analyze", "label", "scenes"):
        number(h[stage], 0)
    # training: 4 volumes per scene x epochs at the benchmark's rate, on the threads it ran with
    want = 4 * 8000 * 20 / train["train_volumes_per_s"] / 3600 * train["torch_threads"]
    assert h["train"] == pytest.approx(round(want, 2))
    assert h["total"] == pytest.approx(sum(v for k, v in h.items() if k != "total"), abs=0.02)
    positive(o["machine"]["cpus"])
    bad = run_script("scripts/project_cost.py", [str(tmp_path / "nothing")], tmp_path, check=False)
    assert bad.returncode == 1 and bad.stdout == "" and "no manifest" in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1
    # the scenes' units from a time: every one of the tiny run's is later than 2000
    later = one_json_line(
        run_script("scripts/project_cost.py", [str(tiny_dataset), "--set", "demo", "--since", "scenes=2000-01-01"], tmp_path)
    )
    assert (
        later["measured"]["scenes"]["measured"] == o["measured"]["scenes"]["measured"]
        and later["measured"]["scenes"]["clock"] == "cpu"
    )
    bad = run_script(
        "scripts/project_cost.py", [str(tiny_dataset), "--set", "demo", "--since", "train=2000-01-01"], tmp_path, check=False
    )
    assert bad.returncode == 2 and "the stage must be one of" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1


def tiny_cpn(path: Path, voxel_size_m: float = 0.006) -> Path:
    """A randomly initialised small CPN (the script's path; its scores mean nothing)."""
    import torch

    from training.checkpoint import save_checkpoint
    from training.cpn import CPNParams, build_cpn

    torch.manual_seed(0)
    params = CPNParams(channels=[4, 8, 16], feature_scales=2, head_hidden=[16], voxel_size_m=voxel_size_m)
    return save_checkpoint(
        path,
        {
            "epoch": 0,
            "model_params": params.to_dict(),
            "model_state": build_cpn(params).state_dict(),
            "volume": {"shape": [64, 64, 48], "voxel_size_m": voxel_size_m, "truncation_m": 3 * voxel_size_m},
        },
    )


def test_classification_report_script(tiny_dataset, tmp_path):
    """``scripts/classification_report.py CHECKPOINT SHARD_DIR``: the README's AP, accuracy with
    its Wilson interval, per kind, and the balanced figure beside them."""
    import h5py

    ckpt = tiny_cpn(tmp_path / "tiny.pt")
    data = Path(tiny_dataset) / "scenes" / "demo"
    o = one_json_line(run_script("scripts/classification_report.py", [str(ckpt), str(data), "--out", "report.json"], tmp_path))
    assert json.loads((tmp_path / "report.json").read_text()) == o
    observed = 0
    for p in sorted(data.glob("shard-*.h5")):
        with h5py.File(p, "r") as f:
            observed += sum(
                int(g["pairs/observed"][()].sum()) for g in f.values() if isinstance(g, h5py.Group) and "pairs/observed" in g
            )
    n = o["natural"]
    assert n["pairs"] == observed > 0 and o["volumes"] >= 1 and o["scenes"] == 2
    assert 0 <= n["ap"] <= 1 and 0 <= n["prevalence"] <= 1
    rate(n["accuracy"])
    assert n["accuracy"]["n"] == observed
    assert sum(k["pairs"] for k in n["by_kind"].values()) == observed
    for kind, row in n["by_kind"].items():
        assert kind in ("positive", "physically failed", "scene-colliding", "re-paired"), kind
        rate(row["accuracy"])
    b = o["balanced"]
    assert "balanced" in b["label"] and b["pairs"] == 512 * o["volumes"] and 0 <= b["ap"] <= 1
    assert o["held_out"]["status"] == "unknown"  # a checkpoint without a card
    # the wrong volume: one line naming both voxel sizes, exit 1
    other = tiny_cpn(tmp_path / "fine.pt", 0.004)
    bad = run_script("scripts/classification_report.py", [str(other), str(data)], tmp_path, check=False)
    assert bad.returncode == 1 and bad.stdout == "" and len(bad.stderr.strip().splitlines()) == 1
    assert "6.0 mm" in bad.stderr and "4.0 mm" in bad.stderr


@pytest.mark.slow
def test_collision_causes_script(tmp_path):
    """``scripts/collision_causes.py OUT/eval/NAME`` on a real tiny eval, plus colliding poses of
    known cause (through the floor, closing on the target) put into a copy of its results."""
    from datagen.__main__ import main

    out = tmp_path / "out"
    assert (
        main(
            [
                "stage=eval",
                "objects=demo",
                "objects.count=2",
                f"out={out}",
                "executor=serial",
                "progress=false",
                "camera=small",
                "camera.width=160",
                "camera.height=120",
                "eval.frames=2",
                "eval.scenes=1",
                "eval.object_counts=[2]",
                "eval.protocols=[single_grasp]",
                "eval.methods=[normal]",
                "eval.name=smoke",
            ]
        )
        == 0
    )
    res = json.loads((out / "eval" / "smoke" / "results.json").read_text())
    o = one_json_line(run_script("scripts/collision_causes.py", [str(out / "eval" / "smoke")], tmp_path))
    assert o["eval"] == "smoke" and o["object_set"] == "demo" and set(o["methods"]) == {"normal"}
    (rnd,) = res["rounds"]
    a = rnd["single_grasp"]["normal"]["attempt"]
    row = o["methods"]["normal"]
    assert row["attempts"] == (a is not None) and row["colliding"] == (a is not None and not a["collision_free"])
    assert row["floor"] + row["target"] + row["other"] == row["colliding"]
    # known causes: straight down onto the target's centre closed to 0 (the target), and 5 cm
    # under the floor (the floor)
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = np.asarray(rnd["T_world_object"][0])[:3, 3]
    floor = T.copy()
    floor[2, 3] = -0.05
    forced = {
        m: {"attempt": {"collision_free": False, "T_world_grasp": t.tolist(), "width_m": 0.0, "target_object": 0}}
        for m, t in (("on_target", T), ("under_floor", floor))
    }
    (out / "eval" / "forced").mkdir()
    (out / "eval" / "forced" / "results.json").write_text(json.dumps({**res, "rounds": [{**rnd, "single_grasp": forced}]}))
    o = one_json_line(
        run_script(
            "scripts/collision_causes.py", [str(out / "eval" / "forced"), "--objects", str(out / "meshes" / "demo")], tmp_path
        )
    )
    got = o["methods"]
    assert (got["on_target"]["target"], got["under_floor"]["floor"]) == (1, 1)
    assert got["on_target"]["colliding_share"] == got["under_floor"]["colliding_share"] == 1.0
    assert got["on_target"]["scenes"] == {rnd["round"]: "target"}
    bad = run_script("scripts/collision_causes.py", [str(out / "eval" / "none")], tmp_path, check=False)
    assert bad.returncode != 0 and "no results.json" in bad.stderr and bad.stdout == ""


def fake_distribution(site: Path, name: str, version: str, files: dict[str, bytes]) -> None:
    """An installed distribution as importlib.metadata finds it: ``<name>-<version>.dist-info``
    with METADATA and a RECORD listing ``files`` (written under ``site``)."""
    info = site / f"{name.replace('-', '_')}-{version}.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: {version}\n")
    (info / "LICENSE.txt").write_text(f"{name} licence text\n")
    for rel, data in files.items():
        (site / rel).parent.mkdir(parents=True, exist_ok=True)
        (site / rel).write_bytes(data)
    rows = [*files, f"{info.name}/METADATA", f"{info.name}/LICENSE.txt", f"{info.name}/RECORD"]
    (info / "RECORD").write_text("".join(f"{r},,\n" for r in rows))


def test_household_meshes_script(tmp_path):
    """``scripts/household_meshes.py DEST``: the packages it reads from (pybullet's data files
    here) are built locally as installed distributions, so no download is needed; the copy, its
    URDF scales and licences, and the folder importer on the result. A package that is not
    installed is one line with the install command."""
    import trimesh

    from meshes import folder

    box = trimesh.creation.box([1.0, 0.6, 0.4])
    obj = trimesh.exchange.obj.export_obj(box).encode()
    site = tmp_path / "site"
    fake_distribution(site, "pybullet", "3.2.7", {"pybullet_data/duck.obj": obj, "pybullet_data/objects/mug.obj": obj})
    dest = tmp_path / "household"
    proc = run_script("scripts/household_meshes.py", [str(dest), "--only", "duck", "mug"], tmp_path, [site])
    assert proc.stdout.strip() == f"2 objects in {dest}"
    assert sorted(p.name for p in dest.iterdir()) == ["LICENSES", "duck", "mug"]
    assert (dest / "duck" / "duck.obj").read_bytes() == obj
    assert (dest / "LICENSES" / "pybullet-LICENSE.txt").read_text() == "pybullet licence text\n"
    (duck,) = folder.load(dest / "duck" / "duck.urdf")  # pybullet's duck URDF scale, 0.05
    np.testing.assert_allclose(duck.extents, [0.05, 0.03, 0.02], rtol=1e-6)
    (mug,) = folder.load(dest / "mug" / "mug.urdf")
    np.testing.assert_allclose(mug.extents, [1.0, 0.6, 0.4], rtol=1e-6)
    # a package without the file (a fake robosuite ahead of any installed one): one line naming both
    fake_distribution(site, "robosuite", "1.5.2", {"robosuite/__init__.py": b""})
    bad = run_script("scripts/household_meshes.py", [str(tmp_path / "more"), "--only", "bottle"], tmp_path, [site], check=False)
    assert bad.returncode == 2 and bad.stdout == "" and len(bad.stderr.strip().splitlines()) == 1
    assert "robosuite 1.5.2 has no robosuite/models/assets/objects/meshes/bottle.stl" in bad.stderr
    # a package that is not installed: the error names it and how to install it
    import importlib.util

    spec = importlib.util.spec_from_file_location("household_meshes", ROOT / "scripts" / "household_meshes.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    with pytest.raises(
        FileNotFoundError, match=r"package no-such-package-here is not installed: pip install --no-deps robosuite==1.5.2"
    ):
        mod.locate("no-such-package-here", "x.obj")


def test_random_meshes_script_on_a_built_distribution(tmp_path):
    """``scripts/random_meshes.py DEST``: pybullet's random objects (here a locally built
    distribution holding three of them): the evenly spread pick, the URDF scale times --size
    carried into the folder importer, the package's own licence only; an unknown id or a
    missing package is one line naming it."""
    import trimesh

    from meshes import folder

    box = trimesh.creation.box([1.0, 0.6, 0.4])
    obj = trimesh.exchange.obj.export_obj(box).encode()

    def urdf(i):
        return f'<robot name="blob{i}"><link name="l"><collision><geometry><mesh filename="{i}.obj" scale="0.015 0.015 0.015"/></geometry></collision></link></robot>'.encode()

    files = {}
    for i in ("000", "001", "002"):
        files[f"pybullet_data/random_urdfs/{i}/{i}.obj"] = obj
        files[f"pybullet_data/random_urdfs/{i}/{i}.urdf"] = urdf(i)
    files["pybullet_data/franka_panda/LICENSE.txt"] = b"another model's licence\n"
    site = tmp_path / "site"
    fake_distribution(site, "pybullet", "3.2.7", files)
    dest = tmp_path / "random"
    proc = run_script("scripts/random_meshes.py", [str(dest), "--count", "2", "--size", "0.5"], tmp_path, [site])
    assert proc.stdout.strip() == f"2 objects in {dest}"
    assert sorted(p.name for p in dest.iterdir()) == ["LICENSES", "random_000", "random_002"]  # the ends of the range
    assert (dest / "random_000" / "000.obj").read_bytes() == obj
    assert [p.name for p in (dest / "LICENSES").iterdir()] == ["pybullet-LICENSE.txt"]
    assert (dest / "LICENSES" / "pybullet-LICENSE.txt").read_text() == "pybullet licence text\n"
    (mesh,) = folder.load(dest / "random_002" / "random_002.urdf")
    np.testing.assert_allclose(mesh.extents, 0.0075 * np.array([1.0, 0.6, 0.4]), rtol=1e-6)
    bad = run_script("scripts/random_meshes.py", [str(tmp_path / "more"), "--only", "007"], tmp_path, [site], check=False)
    assert bad.returncode == 2 and bad.stdout == "" and len(bad.stderr.strip().splitlines()) == 1 and "007" in bad.stderr
    assert not (tmp_path / "more").exists()


@pytest.mark.slow
def test_random_meshes_script_on_the_installed_package_makes_solids(tmp_path):
    """The script on the pybullet that is installed (the meshsets extra), two of its objects
    imported by ``stage=meshes objects=folder``: each comes out a closed solid (its overlapping
    parts joined), of a size the hand can reach. Skipped where pybullet is not installed."""
    from importlib import metadata

    try:
        metadata.distribution("pybullet")
    except metadata.PackageNotFoundError:
        pytest.skip("pybullet is not installed (the meshsets extra, in scripts/setup.sh's default)")
    from datagen.__main__ import main
    from datagen.catalog import load_catalog
    from meshes.repair import is_solid

    dest = tmp_path / "random"
    run_script("scripts/random_meshes.py", [str(dest), "--only", "000", "350"], tmp_path)
    out = tmp_path / "out"
    args = ["stage=meshes", "objects=folder", f"objects.path={dest}", "objects.name=random", f"out={out}"]
    assert main([*args, "executor=serial", "progress=false"]) == 0
    recs = load_catalog(out / "meshes" / "random")
    assert len(recs) == 2
    for r in recs:
        # closed (a rigid object may keep pieces the union leaves apart: pybullet's are one body)
        assert is_solid(r.load_mesh()) and r.watertight["method"] == "union", (r.id, r.watertight)
        assert 0.005 < min(r.extents_m) and max(r.extents_m) < 0.15, r.extents_m


def test_readme_figure_script(tiny_dataset, tmp_path):
    """``scripts/readme_figure.py SCENES`` draws the README's picture from a scene set: a depth
    view, the surface with its labelled pairs, and detected grasps with the hand's meshes. The
    tiny set's 6 mm volume is not the shipped CPN's, so the analytic method runs, and says so."""
    from PIL import Image

    data = Path(tiny_dataset) / "scenes" / "demo"
    out = tmp_path / "overview.png"
    o = one_json_line(run_script("scripts/readme_figure.py", [str(data), "--out", str(out), "--grasps", "2"], tmp_path))
    assert o["method"] == "antipodal" and o["out"] == str(out)
    assert o["grasps_drawn"] == min(2, o["grasps_detected"])
    number(o["pairs_drawn"]["positive"], 0, True), number(o["pairs_drawn"]["negative"], 0, True)
    with Image.open(out) as im:
        assert im.size[0] > 1000 and im.size[1] > 400
        # not a blank canvas: the panels hold many colours
        assert len(set(im.convert("RGB").resize((200, 70)).getdata())) > 50
    bad = run_script("scripts/readme_figure.py", [str(tmp_path / "nothing")], tmp_path, check=False)
    assert bad.returncode == 1 and "Traceback" not in bad.stderr and len(bad.stderr.strip().splitlines()) == 1, bad.stderr


def test_faithfulness_script_sets_published_figures_beside_ours(tmp_path):
    """``scripts/faithfulness.py OUT/eval/NAME``: our single-grasp figures (from the eval's own
    aggregation) beside the published ones, and whether each published value is inside our
    95 % interval."""
    from training.evalmetrics import aggregate_single

    def attempt(success, free, AS):
        return {"success": success, "collision_free": free, "AS": AS, "wrong_object": False}

    rounds = []
    for k in range(20):  # VGN: 13 of 20 lifted (65 %), CPN: 20 of 20, 18 of them collision free
        rounds.append(
            {
                "objects_dropped": 20,
                "single_grasp": {
                    "vgn": {"attempt": attempt(k < 13, k % 2 == 0, 0.5), "no_grasp": None},
                    "cpn": {"attempt": attempt(True, k < 18, 0.95), "no_grasp": None},
                    "cgn": {"attempt": None if k == 0 else attempt(True, True, 0.8), "no_grasp": {} if k == 0 else None},
                },
            }
        )
    d = tmp_path / "eval" / "fx"
    d.mkdir(parents=True)
    results = {"object_set": "procedural", "methods": ["cpn", "vgn", "cgn"], "single_grasp": aggregate_single(rounds)}
    (d / "results.json").write_text(json.dumps(results))
    proc = run_script("scripts/faithfulness.py", [str(d), "--markdown"], tmp_path)
    o = one_json_line(proc)
    by = {r["method"]: r for r in o["rows"]}
    assert list(by) == ["cpn", "vgn", "cgn"] and o["level"] == 20
    assert by["vgn"]["GSR"]["k"] == 13 and by["vgn"]["GSR"]["published"] == 0.659
    assert by["vgn"]["GSR"]["published_inside_ci95"]  # 65.9 % inside the interval of 13/20
    assert by["vgn"]["AS"]["published_inside_ci95"] is False  # 0.47 against a constant 0.5
    assert by["cpn"]["CFR"]["k"] == 18 and by["cpn"]["CFR"]["published_inside_ci95"]  # 90.3 % vs 18/20
    assert by["cgn"]["published_source"] is None and "published" not in by["cgn"]["GSR"] and by["cgn"]["no_grasp"] == 1
    assert "| vgn | 0.500" in proc.stderr and "(outside)" in proc.stderr
    bad = run_script("scripts/faithfulness.py", [str(tmp_path / "nowhere")], tmp_path, check=False)
    assert bad.returncode == 1 and "does not exist" in bad.stderr


def test_headline_script_reports_every_level_with_the_ceiling_and_the_targets(tmp_path):
    """``scripts/headline.py OUT/eval/NAME ...``: per set, method and level the single-grasp and
    clutter-removal figures with counts (from the eval's own aggregation), the clearing ceiling,
    the targets met or not, and a learned method's AS against the analytic score's."""
    from training.evalmetrics import aggregate, aggregate_single, ceiling_totals

    def attempt(success, free, AS):
        return {"success": success, "collision_free": free, "AS": AS, "wrong_object": False}

    rounds = []
    for k in range(10):  # single grasp at 5 objects: cpn 10/10 lifted (AS 0.95), antipodal 8/10 (AS 0.97)
        rounds.append(
            {
                "objects_dropped": 5,
                "protocols": ["single_grasp"],
                "single_grasp": {
                    "cpn": {"attempt": attempt(True, True, 0.95), "no_grasp": None},
                    "antipodal": {"attempt": attempt(k < 8, k < 9, 0.97), "no_grasp": None},
                },
            }
        )
    for _ in range(4):  # clutter removal: cpn clears 4 of 5 and stops where 1 more was clearable
        stop = {"objects_left": 1, "graspable": 1, "clearable": 1}
        rounds.append(
            {
                "objects_dropped": 5,
                "protocols": ["clutter_removal"],
                "variants": {
                    "cpn": {
                        "attempts": [attempt(True, True, 0.9)] * 4,
                        "objects": 5,
                        "cleared": 4,
                        "end": "no_grasp",
                        "ceiling": stop,
                    },
                    "antipodal": {"attempts": [attempt(True, True, 0.9)] * 5, "objects": 5, "cleared": 5, "end": "cleared"},
                },
            }
        )
    d = tmp_path / "eval" / "ext"
    d.mkdir(parents=True)
    results = {
        "object_set": "household",
        "methods": ["cpn", "antipodal"],
        "object_counts": [5],
        "single_grasp": aggregate_single([r for r in rounds if "single_grasp" in r]),
        "aggregates": aggregate([r for r in rounds if "variants" in r]),
        "ceiling": ceiling_totals(rounds),
    }
    (d / "results.json").write_text(json.dumps(results))
    proc = run_script("scripts/headline.py", [str(d), "--markdown"], tmp_path)
    o = one_json_line(proc)
    (s,) = o["sets"]
    by = {r["method"]: r for r in s["rows"]}
    cpn, ant = by["cpn"], by["antipodal"]
    assert cpn["objects"] == 5 and cpn["single_grasp"]["GSR"]["k"] == 10 and cpn["single_grasp"]["scenes"] == 10
    assert cpn["clutter_removal"]["GCR"]["k"] == 16 and cpn["clutter_removal"]["GCR"]["n"] == 20
    assert cpn["clutter_removal"]["GCR_ceiling"]["k"] == 20  # 16 cleared + 4 clearable at the stops
    # GCR 80 %: below 90 % but within 5 points of its ceiling? no (100 %): not met; AS 0.95 behind 0.97
    assert cpn["targets_met"] == {"AS": True, "CFR": True, "GSR": True, "AS_not_behind_analytic": False, "GCR": False}
    assert ant["targets_met"]["GSR"] is False and ant["targets_met"]["GCR"] is True  # 8/10 lifted; 20/20 cleared
    assert "AS_not_behind_analytic" not in ant["targets_met"]  # the analytic score is the reference
    assert s["stops_with_feasible_grasp"]["cpn"]["k"] == 4 and s["stops_with_feasible_grasp"]["cpn"]["n"] == 4
    assert "| cpn | 5 | 0.950" in proc.stderr and "80.0 (16/20" in proc.stderr and "100.0 (20/20" in proc.stderr
    bad = run_script("scripts/headline.py", [str(tmp_path / "nowhere")], tmp_path, check=False)
    assert bad.returncode == 1 and "does not exist" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1


@pytest.mark.slow
def test_tune_detection_runs_each_grid_point_on_validation_scenes_and_keeps_the_default_on_a_tie(tmp_path):
    """``scripts/tune_detection.py OUT``: one eval folder per (threshold, candidates) point on the
    same seeded scenes, every point's figures with counts, the choice by the stated rule; bad
    grids stop with one line."""
    from tests.test_eval import SMALL_CAMERA

    out = tmp_path / "out"
    overrides = ["--", "executor=serial", *SMALL_CAMERA, "eval.frames=2", "eval.allow_seen_objects=true", "objects.count=2"]
    args = [str(out), "--objects", "demo", "--scenes", "1", "--level", "2", "--scores", "0.5,1.0", "--candidates", "64"]
    o = one_json_line(run_script("scripts/tune_detection.py", [*args, "--markdown", *overrides], tmp_path))
    assert o["method"] == "cpn" and [(p["cpn_min_score"], p["min_candidates"]) for p in o["points"]] == [(0.5, 64), (1.0, 64)]
    by = {p["cpn_min_score"]: p for p in o["points"]}
    # at a threshold of 1 no pair is ever kept: no grasp, nothing lifted; the default point wins or ties
    assert by[1.0]["no_grasp"] == 1 and by[1.0]["lifted"] == 0 and by[1.0]["GSR"]["n"] == 0
    assert o["chosen"] == {"eval.cpn_min_score": 0.5, "eval.min_candidates": 64}
    for p in o["points"]:
        res = json.loads((out / "eval" / p["eval"] / "results.json").read_text())
        assert res["single_grasp"]["cpn"]["2"]["scenes"] == p["scenes"] == 1
    assert json.loads((out / "tune" / "cpn.json").read_text())["chosen"] == o["chosen"]
    bad = run_script("scripts/tune_detection.py", [str(out), "--scores", "1.5"], tmp_path, check=False)
    assert bad.returncode == 2 and "not a probability" in bad.stderr and "Traceback" not in bad.stderr


def test_data_scaling_takes_every_scene_made_as_the_whole_set(tmp_path):
    """A set of 8,000 scenes made, one of them without an observed pair (the trainer indexes
    7,999): a size of 8,000 is the whole set (every training scene), not refused."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "data_scaling", Path(__file__).resolve().parents[1] / "scripts" / "data_scaling.py"
    )
    ds = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ds)
    (tmp_path / "index.json").write_text(json.dumps({"shards": [{"scenes": 8}] * 1000}))
    assert ds.scenes_made(tmp_path, 7999) == 8000
    assert ds.scenes_made(tmp_path / "elsewhere", 7999) == 7999  # no index: the trainable scenes
    assert ds.training_scenes(8000, 7999, 6999) == 0  # 0: every training scene
    assert ds.training_scenes(4000, 7999, 6999) == round(4000 * 6999 / 7999)


@pytest.mark.slow
def test_data_scaling_trains_nested_subsets_and_judges_each_on_the_same_test_scenes_and_eval(tmp_path):
    """``scripts/data_scaling.py DATA OUT``: one training per size on nested subsets of the set's
    training scenes with the same validation and test scenes, each judged on the set's test
    scenes and the same seeded eval scenes; a rerun reuses the runs; a size larger than the set
    stops with one line."""
    from tests.test_eval import SMALL_CAMERA
    from tests.train_fixtures import make_shards, tiny_train_args

    data = make_shards(tmp_path / "scenes" / "fixture", shards=3, scenes_per_shard=3, seed=2)  # 9 scenes
    out = tmp_path / "out"
    tiny = [a for a in tiny_train_args(data, out)[3:] if not a.startswith(("train.val_fraction", "progress"))]
    train = [f"--train={a}" for a in [*tiny, "train.val_fraction=0.12", "train.test_fraction=0.23", "train.crop_voxels=[]"]]
    ev = [f"--eval={a}" for a in ["objects=demo", "objects.count=2", "executor=serial", *SMALL_CAMERA, "eval.frames=2", "eval.scenes=1",
                                   "eval.object_counts=[2]", "eval.allow_seen_objects=true", "eval.volume=config"]]  # fmt: skip
    args = [str(data), str(out), "--sizes", "4,9", *train, *ev, "--markdown"]
    o = one_json_line(run_script("scripts/data_scaling.py", args, tmp_path))
    assert o["scenes_in_set"] == 9 and [r["scenes"] for r in o["sizes"]] == [4, 9]
    small, full = o["sizes"]
    runs = {r["scenes"]: json.loads((out / "train" / r["run"] / "data.json").read_text()) for r in o["sizes"]}
    # nested training scenes, the same validation and test scenes for both sizes
    assert set(runs[4]["train_scenes"]) < set(runs[9]["train_scenes"]) and small["train_scenes"] < full["train_scenes"]
    assert runs[4]["val_scenes"] == runs[9]["val_scenes"] and runs[4]["test_scenes"] == runs[9]["test_scenes"]
    assert full["train_scenes"] + full["val_scenes"] + full["test_scenes"] == 9
    for r in o["sizes"]:
        assert 0 <= r["test"]["ap"] <= 1 and r["test"]["pairs"] > 0 and 0 < r["test"]["prevalence"] < 1
        assert r["eval"]["scenes"] == 1 and r["eval"]["GSR_scenes"]["n"] == 1
        res = json.loads((out / "eval" / r["run"] / "results.json").read_text())
        assert res["single_grasp"]["cpn"]["2"]["scenes"] == 1
    assert (out / "scaling" / "scale.png").stat().st_size > 1000
    assert json.loads((out / "scaling" / "scale.json").read_text())["sizes"] == o["sizes"]
    # a rerun reuses what is there: the same figures
    again = one_json_line(run_script("scripts/data_scaling.py", args, tmp_path))
    assert again["sizes"] == o["sizes"]
    bad = run_script("scripts/data_scaling.py", [str(data), str(out), "--sizes", "12"], tmp_path, check=False)
    assert bad.returncode == 2 and "holds 9" in bad.stderr and "Traceback" not in bad.stderr
