"""stage=verify finds corrupted datasets; stage=export writes ACRONYM files plain h5py can read."""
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
            assert f["gripper/type"][()].decode() == "franka_panda"
        assert T.shape[1:] == (4, 4) and len(T) == len(success) == len(contacts) > 0
        assert set(np.unique(success)) <= {0, 1} and scale == 1.0
        assert (root / mesh_file).is_file()
        R = T[:, :3, :3]
        np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
        # The fingertip centre lies at the contacts' midpoint, and ACRONYM's finger axis (x) is the grasp axis.
        tip = T[:, :3, 3] + gripper.fingertip_depth_m * T[:, :3, 2]
        np.testing.assert_allclose(tip, contacts.mean(axis=1), atol=1e-5)
        axis = contacts[:, 1] - contacts[:, 0]
        axis /= np.linalg.norm(axis, axis=1, keepdims=True)
        np.testing.assert_allclose(np.abs(np.sum(axis * T[:, :3, 0], axis=1)), 1.0, atol=1e-5)


def test_export_without_labels_is_a_clear_error(tmp_path, capsys):
    assert main(["stage=export", f"out={tmp_path}", *Q]) == 1
    assert "stage=label" in capsys.readouterr().err
