"""Dataset cards (README.md) of scene sets and exports: mesh sources and licences, counts per
kind equal to the index's, the config hash, the commands, intended use, the label card linked."""

from __future__ import annotations

import json
import os
import re
import shutil

import yaml

from datagen.__main__ import main


def _front_matter(text: str) -> dict:
    m = re.match(r"---\n(.*?)\n---\n", text, re.S)
    assert m, "a card starts with YAML front matter"
    return yaml.safe_load(m.group(1))


def _linked_label_card(card, text: str) -> None:
    (link,) = re.findall(r"\[labels\.md\]\(([^)]+)\)", text)
    assert (card.parent / link).resolve().is_file()


def test_the_scene_set_card(tiny_dataset):
    folder = tiny_dataset / "scenes" / "demo"
    card = folder / "README.md"
    text = card.read_text()
    meta = _front_matter(text)
    assert meta["license"] == "apache-2.0" and "robotics" in meta["task_categories"]
    index = json.loads((folder / "index.json").read_text())
    for kind, n in index["totals"]["pairs_by_kind"].items():
        assert re.search(rf"\| pairs `{kind}` \(.*\) \| {n} \|", text), kind
    assert f"| scenes | {index['totals']['scenes']} |" in text
    assert f"`{index['config_hash']}`" in text
    run = json.loads((folder / "run.json").read_text())
    assert f"`{run['command']}`" in text  # the command that made it
    for stage in ("meshes", "analyze", "label", "scenes"):
        assert f"* `{stage}` (" in text
    catalog = json.loads((tiny_dataset / "meshes" / "demo" / "catalog.json").read_text())
    for o in catalog["objects"]:
        assert f"| `{o['id']}` |" in text  # every mesh with its source
    assert "## Intended use" in text and "not of success on a real robot" in text
    _linked_label_card(card, text)


def test_the_export_card_and_the_licences_of_imported_meshes(tiny_dataset, tmp_path):
    out = tmp_path / "o"
    src = tmp_path / "mine"
    shutil.copytree(tiny_dataset / "meshes" / "demo" / "primitive-0000-box", tmp_path / "box")
    src.mkdir()
    shutil.copy(tmp_path / "box" / "visual.obj", src / "box.obj")
    (src / "LICENSE").write_text("CC-BY-4.0, the box's author\n")
    common = [
        "objects=folder",
        f"objects.path={src}",
        "objects.name=mine",
        f"out={out}",
        "executor=serial",
        "progress=false",
        "analyze.contacts=400",
        "label.pairs_per_object=8",
        "label.angles_per_pair=2",
        "label.trials=2",
    ]
    for stage in ("meshes", "analyze", "label"):
        assert main([f"stage={stage}", *common]) == 0, stage
    assert main(["stage=export", "format=acronym", *common]) == 0
    folder = out / "export" / "acronym" / "mine"
    card = folder / "README.md"
    text = card.read_text()
    assert _front_matter(text)["license"] == "other"
    assert "imported from the folder" in text and "* `LICENSE`" in text
    summary_line = json.loads((folder / "run.json").read_text())
    assert f"`{summary_line['command']}`" in text
    grasp_files = list((folder / "grasps").glob("*.h5"))
    assert f"| files | {len(grasp_files)} |" in text
    _linked_label_card(card, text)
    assert os.path.relpath(out / "labels" / "mine" / "labels.md", folder) in text
    # a folder without any licence file says so
    (src / "LICENSE").unlink()
    assert main(["stage=export", "format=acronym", *common]) == 0
    assert "no licence file was found beside the meshes" in card.read_text()
