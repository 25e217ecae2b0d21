"""A run that had work and made nothing exits non-zero with one line; a run that failed before
making anything leaves no folder; preview writes config.json like every stage."""

from __future__ import annotations

import json

from datagen.__main__ import main


def _error_lines(err: str) -> list[str]:
    return [l for l in err.splitlines() if l.startswith("error:")]


def test_a_folder_of_only_bad_files_is_an_error_and_so_is_the_empty_stage_after_it(tmp_path, capsys):
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "x.obj").write_text("not a mesh\n")
    common = ["objects=folder", f"objects.path={bad}", f"out={tmp_path / 'o'}", "executor=serial", "progress=false"]
    assert main(["stage=meshes", *common]) == 1
    cap = capsys.readouterr()
    (line,) = _error_lines(cap.err)
    assert "[meshes] no unit made an output (1 of 1 skipped as bad input" in line and "no triangles" in line
    assert "0 ok, 0 already done, 1 skipped" in cap.out  # the summary is still printed
    assert main(["stage=analyze", *common]) == 1
    (line,) = _error_lines(capsys.readouterr().err)
    assert line.startswith("error: [analyze] nothing to do: its inputs list no unit")


def test_a_failed_run_leaves_no_empty_folders_and_keeps_what_was_there(tmp_path, capsys):
    out = tmp_path / "o"
    assert main(["stage=train", f"out={out}", f"data={tmp_path / 'nowhere'}", "progress=false"]) == 1
    assert "is not a folder of scene shards" in _error_lines(capsys.readouterr().err)[0]
    assert not out.exists()
    assert main(["stage=preview", f"out={out}", "progress=false"]) == 1
    assert not out.exists()
    # what existed before the failed run is never removed
    keep = out / "train" / "cpn"
    keep.mkdir(parents=True)
    (keep / "notes.txt").write_text("mine")
    assert main(["stage=train", f"out={out}", f"data={tmp_path / 'nowhere'}", "progress=false"]) == 1
    assert (keep / "notes.txt").read_text() == "mine"


def test_preview_writes_config_json_and_run_json(tiny_dataset, tmp_path):
    import shutil

    out = tmp_path / "o"
    for part in ("meshes", "scenes"):
        shutil.copytree(tiny_dataset / part, out / part)
    assert main(["stage=preview", f"out={out}", "progress=false"]) == 0
    folder = out / "preview" / "demo"
    assert list(folder.glob("*.png"))
    cfg = json.loads((folder / "config.json").read_text())
    assert cfg["config"]["stage"]["name"] == "preview" and len(cfg["config_hash"]) == 16
    assert json.loads((folder / "run.json").read_text())["stage"] == "preview"
