"""Logging through the standard module: levels from -v/-q/hydra.verbose, one log file per run
beside its manifest, and the trainer's scalars in TensorBoard exactly as in metrics.jsonl."""

from __future__ import annotations

import json

import pytest

from datagen.__main__ import main

MESHES = ["stage=meshes", "objects=primitive", "objects.count=2", "executor=serial", "progress=false"]


def test_levels_and_one_log_file_per_run(tmp_path, capsys):
    out = tmp_path / "o"
    assert main([*MESHES, f"out={out}"]) == 0
    first = capsys.readouterr().out
    assert "[meshes] 2 ok" in first and "meshes run: python -m datagen" not in first  # debug: not on the console
    folder = out / "meshes" / "primitive"
    (log1,) = folder.glob("run-*.log")
    text = log1.read_text()
    assert " DEBUG datagen.runinfo: meshes run: python -m datagen" in text
    assert " INFO datagen.cli: [meshes] 2 ok" in text
    assert json.loads((folder / "run.json").read_text())["log"] == log1.name

    assert main([*MESHES, f"out={out}", "-q"]) == 0  # quiet: no info lines
    assert capsys.readouterr().out == ""
    assert main([*MESHES, f"out={out}", "-v"]) == 0  # verbose: the debug lines too
    assert "meshes run: python -m datagen" in capsys.readouterr().out
    assert main([*MESHES, f"out={out}", "hydra.verbose=runinfo"]) == 0  # one logger's debug lines
    assert "meshes run:" in capsys.readouterr().out
    logs = sorted(folder.glob("run-*.log"))
    assert len(logs) == 4 and all("[meshes] 0 ok, 2 already done" in p.read_text() for p in logs[1:])
    from datagen import logs as dlogs

    dlogs.configure()  # back to the default for later tests


@pytest.mark.slow
def test_training_scalars_in_tensorboard_are_those_of_metrics_jsonl(tiny_dataset, tmp_path):
    pytest.importorskip("tensorboard", reason="the tensorboard extra: pip install '.[tensorboard]'")
    from training.tensorboard import read_scalars

    args = [
        "stage=train",
        f"data={tiny_dataset / 'scenes' / 'demo'}",
        f"out={tmp_path}",
        "train.epochs=2",
        "train.channels=[4,8,16]",
        "train.feature_scales=2",
        "train.pairs_per_volume=32",
        "train.head_hidden=[16]",
        "train.num_workers=0",
        "progress=false",
        "train.val_fraction=0.5",
    ]
    assert main(args) == 0
    run = tmp_path / "train" / "cpn"
    rows = [json.loads(l) for l in (run / "metrics.jsonl").read_text().splitlines()]
    got = read_scalars(run)
    assert len(rows) == 2
    for key in ("train_loss", "val_loss", "val_ap", "lr", "seconds"):
        assert [s for s, _ in got[key]] == [1, 2]
        assert [v for _, v in got[key]] == pytest.approx([r[key] for r in rows], rel=1e-6)
    numeric = {k for r in rows for k, v in r.items() if isinstance(v, (int, float)) and k != "epoch"}
    assert numeric <= set(got)
    # a resumed run rewrites the events from the whole history: still one point per epoch
    assert main([a if a != "train.epochs=2" else "train.epochs=3" for a in args]) == 0
    got = read_scalars(run)
    assert [s for s, _ in got["train_loss"]] == [1, 2, 3]
