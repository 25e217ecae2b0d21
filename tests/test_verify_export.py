"""stage=verify finds corrupted datasets and exports; stage=export writes ACRONYM files plain h5py can read."""

from __future__ import annotations

import shutil

import h5py
import numpy as np
import pytest

from datagen.__main__ import main
from datagen.gripper import Gripper

Q = ["executor=serial", "progress=false"]


@pytest.mark.parametrize("folder", ["analysis", "labels", "scenes"])
def test_verify_accepts_a_fresh_dataset(tiny_dataset, folder, capsys):
    assert main(["stage=verify", f"data={tiny_dataset / folder / 'demo'}", f"out={tiny_dataset}", *Q]) == 0
    assert "problems=0" in capsys.readouterr().out


def _copy(tiny_dataset, tmp_path, folder):
    dst = tmp_path / folder / "demo"
    shutil.copytree(tiny_dataset / folder / "demo", dst)
    return dst


def test_verify_reports_checksum_mismatch_and_nonfinite(tiny_dataset, tmp_path, capsys):
    scenes = _copy(tiny_dataset, tmp_path, "scenes")
    shard = sorted(scenes.glob("shard-*.h5"))[0]
    with h5py.File(shard, "r+") as f:
        scene = next(iter(f.values()))
        p1 = scene["pairs/p1"]
        p1[0, 0] = np.nan
    assert main(["stage=verify", f"data={scenes}", f"out={tmp_path}", *Q]) == 1
    out = capsys.readouterr().out
    assert "checksum mismatch" in out and "non-finite" in out
    import json

    report = json.loads((tmp_path / "verify" / "scenes-demo" / "report.json").read_text())
    assert report["counts"]["problems"] >= 2 and report["files_with_problems"] == [shard.name]


def test_verify_refuses_unknown_schema_version(tiny_dataset, tmp_path, capsys):
    labels = _copy(tiny_dataset, tmp_path, "labels")
    path = sorted(labels.glob("*.h5"))[0]
    with h5py.File(path, "r+") as f:
        f.attrs["schema_version"] = 99
    assert main(["stage=verify", f"data={labels}", f"out={tmp_path}", *Q]) == 1
    assert "schema_version 99 is not supported" in capsys.readouterr().out


def test_verify_catches_inconsistent_physics(tiny_dataset, tmp_path, capsys):
    labels = _copy(tiny_dataset, tmp_path, "labels")
    path = sorted(labels.glob("*.h5"))[0]
    with h5py.File(path, "r+") as f:
        s = f["physics/success"][()]
        f["physics/success"][...] = np.maximum(s, f["physics/trials"][()] + 1)
    assert main(["stage=verify", f"data={labels}", f"out={tmp_path}", *Q]) == 1
    assert "exceeds physics/trials" in capsys.readouterr().out


def test_export_acronym_reads_back_with_plain_h5py(tiny_dataset, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(tiny_dataset, out)
    assert main(["stage=export", "format=acronym", f"out={out}", *Q]) == 0
    root = out / "export" / "acronym" / "demo"
    files = sorted((root / "grasps").glob("*.h5"))
    assert len(files) == 2
    gripper = Gripper()
    for path in files:
        with h5py.File(path, "r") as f:
            T = np.array(f["grasps/transforms"])
            success = np.array(f["grasps/qualities/flex/object_in_gripper"])
            mesh_file = f["object/file"][()].decode()
            scale = float(f["object/scale"][()])
            contacts = np.array(f["grasps/contacts"])
            between = f["grasps/qualities/datagen/label_source"][()] != 3  # pushed negatives are not
            assert f["gripper/type"][()].decode() == "panda"
            assert float(f["gripper/configuration"][()]) == gripper.finger_travel_m
        assert T.shape[1:] == (4, 4) and len(T) == len(success) == len(contacts) > 0
        assert set(np.unique(success)) == {0, 1} and scale == 1.0
        assert (root / mesh_file).is_file() and path.name.endswith("_1.0.h5")
        R = T[:, :3, :3]
        np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
        # The fingertip centre lies at the contacts' midpoint, and the panda finger axis (x) is the grasp axis.
        tip = T[:, :3, 3] + gripper.fingertip_depth_m * T[:, :3, 2]
        np.testing.assert_allclose(tip[between], contacts[between].mean(axis=1), atol=1e-5)
        axis = contacts[:, 1] - contacts[:, 0]
        axis /= np.linalg.norm(axis, axis=1, keepdims=True)
        np.testing.assert_allclose(np.abs(np.sum(axis * T[:, :3, 0], axis=1)), 1.0, atol=1e-5)


@pytest.fixture(scope="module")
def exports(tiny_dataset, tmp_path_factory):
    """Both exports of the tiny dataset (copied, so the tests can corrupt them)."""
    out = tmp_path_factory.mktemp("exports")
    shutil.copytree(tiny_dataset, out, dirs_exist_ok=True)
    assert main(["stage=export", "format=acronym", f"out={out}", *Q]) == 0
    assert main(["stage=export", "format=scenes", f"out={out}", *Q]) == 0
    return out


@pytest.mark.parametrize("fmt,sub", [("acronym", ""), ("acronym", "grasps"), ("scenes", ""), ("scenes", "scene_contacts")])
def test_verify_accepts_a_fresh_export(exports, fmt, sub, capsys):
    folder = exports / "export" / fmt / "demo" / sub
    assert main(["stage=verify", f"data={folder}", f"out={exports}", *Q]) == 0
    assert "problems=0" in capsys.readouterr().out
    import json

    report = json.loads((exports / "verify" / f"export-{fmt}-demo" / "report.json").read_text())
    c = report["counts"]
    assert report["format"] == fmt and c["problems"] == 0 and c["positives"] > 0 and c["negatives"] > 0
    assert c["contact_max_off_mesh_mm"] < 0.1
    if fmt == "acronym":
        assert c["files"] == 2 and c["grasps"] == c["positives"] + c["negatives"] == c["source_physics"] + c.get(
            "source_collision", 0
        ) + c.get("source_non_antipodal", 0)
    else:
        assert c["scenes"] == 2 and c["candidates"] == sum(c[f"kind_{k}"] for k in ("positive", "failed", "collides", "repaired"))


def test_verify_finds_broken_acronym_files(exports, tmp_path, capsys):
    root = tmp_path / "acronym"
    shutil.copytree(exports / "export" / "acronym" / "demo", root)
    a, b = sorted((root / "grasps").glob("*.h5"))
    with h5py.File(a, "r+") as f:
        f["grasps/transforms"][0, :3, :3] *= 1.1  # not rigid
        c = f["grasps/contacts"][()]
        c[1] += 0.01  # 1 cm off the surface
        f["grasps/contacts"][...] = c
        del f["gripper/type"]
        f["gripper/type"] = "franka_panda"
    with h5py.File(b, "r+") as f:
        f["grasps/qualities/flex/object_in_gripper"][...] = 1  # no negative left
    b.rename(b.with_name(b.name.replace("_1.0.h5", "_2.0.h5")))  # name and object/scale disagree
    assert main(["stage=verify", f"data={root}", f"out={tmp_path}", *Q]) == 1
    out = capsys.readouterr().out
    for msg in ("not rigid", "off the mesh surface", "'panda'", "no negative", "differs from object/scale"):
        assert msg in out, msg


def test_verify_finds_broken_scene_files(exports, tmp_path, capsys):
    root = tmp_path / "scenes"
    shutil.copytree(exports / "export" / "scenes" / "demo", root)
    path = sorted((root / "scene_contacts").glob("*.npz"))[0]
    data = dict(np.load(path, allow_pickle=False))
    data["candidate_contact_points"] = data["candidate_contact_points"] + 0.01
    data["obj_grasp_idcs"] = data["obj_grasp_idcs"] + 1
    np.savez(path, **data)
    assert main(["stage=verify", f"data={root}", f"out={tmp_path}", *Q]) == 1
    out = capsys.readouterr().out
    assert "off their object's surface" in out and "obj_grasp_idcs" in out


def test_export_without_labels_is_a_clear_error(tmp_path, capsys):
    assert main(["stage=export", f"out={tmp_path}", *Q]) == 1
    assert "stage=label" in capsys.readouterr().err
