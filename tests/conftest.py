"""Shared test setup: quiet progress bars, and MuJoCo's rendering backend chosen before import."""
import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("CI", os.environ.get("CI", "false"))

import pytest

# The smallest complete dataset: 2 objects through meshes -> analyze -> label -> scenes.
TINY_PIPELINE = [
    "objects.count=2", "analyze.contacts=400", "label.pairs_per_object=8", "label.angles_per_pair=2",
    "label.trials=2", "scenes.num_scenes=2", "scenes.scenes_per_shard=1", "scenes.object_counts=[3]",
    "camera=small", "volume.keep_after=[6]", "executor=serial", "progress=false",
]


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """Output root of a tiny end-to-end pipeline run (shared by the tests that read datasets)."""
    from datagen.__main__ import main

    out = tmp_path_factory.mktemp("tiny")
    assert main([f"out={out}", *TINY_PIPELINE]) == 0
    return out
