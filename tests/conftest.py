"""Shared test setup: quiet progress bars, and MuJoCo's rendering backend chosen before import."""
import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("CI", os.environ.get("CI", "false"))
