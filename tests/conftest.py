"""Shared test setup: quiet progress bars, MuJoCo's rendering backend chosen before import, and
a session confined to temporary folders."""

import atexit
import os
import shutil
import tempfile
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("CI", os.environ.get("CI", "false"))

# Nothing outside the checkout: the suite runs with a HOME of its own (so no ~/.ray/auth_token,
# ~/.cache or ~/.config of the user is read or written: a local `ray.init()` makes its token
# here, matplotlib and torch keep their caches here), Ray's session files in a temporary folder
# of their own (short, for Ray's socket paths) instead of the shared /tmp/ray, and no user's
# cluster address or token. Set before anything imports ray, matplotlib or torch.
TEST_HOME = Path(tempfile.mkdtemp(prefix="datagen-test-home-"))
RAY_TMPDIR = Path(tempfile.mkdtemp(prefix="dgray"))
atexit.register(shutil.rmtree, TEST_HOME, True)
atexit.register(shutil.rmtree, RAY_TMPDIR, True)
os.environ.update(
    HOME=str(TEST_HOME),
    XDG_CACHE_HOME=str(TEST_HOME / ".cache"),
    XDG_CONFIG_HOME=str(TEST_HOME / ".config"),
    XDG_DATA_HOME=str(TEST_HOME / ".local" / "share"),
    MPLCONFIGDIR=str(TEST_HOME / ".config" / "matplotlib"),
    RAY_TMPDIR=str(RAY_TMPDIR),
    RAY_USAGE_STATS_ENABLED="0",
    DATAGEN_TEST_HOME=str(TEST_HOME),
    # Token authentication as Ray ships it (the default since 2.61), whatever the caller's shell
    # says; every Ray of the session shares the one token under TEST_HOME/.ray.
    RAY_AUTH_MODE="token",
)
for _var in ("RAY_ADDRESS", "RAY_AUTH_TOKEN", "RAY_AUTH_TOKEN_PATH"):
    os.environ.pop(_var, None)

import pytest  # noqa: E402  (after the environment above is cleaned)

# The smallest complete dataset: 2 objects through meshes -> analyze -> label -> scenes.
TINY_PIPELINE = [
    "objects.count=2",
    "analyze.contacts=400",
    "label.pairs_per_object=8",
    "label.angles_per_pair=2",
    "label.trials=2",
    "scenes.num_scenes=2",
    "scenes.scenes_per_shard=1",
    "scenes.object_counts=[3]",
    "camera=small",
    "volume.keep_after=[6]",
    "executor=serial",
    "progress=false",
]


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """Output root of a tiny end-to-end pipeline run (shared by the tests that read datasets)."""
    from datagen.__main__ import main

    out = tmp_path_factory.mktemp("tiny")
    assert main([f"out={out}", *TINY_PIPELINE]) == 0
    return out
