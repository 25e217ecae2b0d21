"""``python -m datagen [stage=NAME] [key=value ...]``: compose the Hydra config, check it, run a stage."""
from __future__ import annotations

import json
import re
import sys
from pathlib import Path

from datagen.resources import package_data

CONF_DIR = package_data("conf")

HELP = """\
usage: python -m datagen [stage=NAME] [GROUP=OPTION ...] [key=value ...] [--cfg] [--help]

Contact-grasp dataset pipeline. With no arguments: the embedded default, the data pipeline
(meshes -> analyze -> label -> scenes) on a small demo object set, written under ./outputs.

stages (stage=NAME):
{stages}

config groups (GROUP=OPTION):
{groups}

common keys:
  out=DIR            output root (default: outputs); stage outputs go to DIR/<stage>/<set>/
  seed=N             global seed; every unit derives its own from (seed, stage, unit id)
  objects.count=N    how many objects a generated set has
  objects.path=DIR   objects=folder: the folder of OBJ/STL/PLY/URDF files to import
  executor.workers=N parallel workers (0: one per core)
  data=DIR           stage=train/verify/export: the dataset folder to read
  progress=false     no progress bars

flags:
  --cfg    print the resolved config and exit
  --help   this text

examples:
  python -m datagen stage=meshes objects=primitive
  python -m datagen stage=label objects=primitive executor=ray label.trials=8
  python -m datagen stage=scenes objects=primitive volume=paper camera=default
"""


def _options(group: str) -> list[str]:
    return sorted(p.stem for p in (CONF_DIR / group).glob("*.yaml"))


def help_text() -> str:
    from datagen.config import GROUPS
    from datagen.stages import STAGE_MODULES

    stages = "\n".join(f"  {name:<10} {doc}" for name, (_, doc) in STAGE_MODULES.items())
    groups = "\n".join(f"  {g:<10} {', '.join(_options(g))}" for g in GROUPS)
    return HELP.format(stages=stages, groups=groups)


class UsageError(Exception):
    pass


def compose(overrides: list[str]):
    """Compose conf/config.yaml with the overrides -> a checked :class:`datagen.config.Config`."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from hydra.errors import HydraException, MissingConfigException
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    from datagen.config import Config, ConfigError, register_configs, stage_default_overrides, validate

    overrides = stage_default_overrides(overrides)
    register_configs()
    GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            dcfg = hydra_compose(config_name="config", overrides=overrides)
        obj = OmegaConf.to_object(dcfg)
    except MissingConfigException as e:
        m = re.search(r"Could not (?:find|load) '([^']+)/([^']+)'", str(e))
        if m:
            group, option = m.groups()
            raise UsageError(f"{group}: unknown option {option!r}; available: {', '.join(_options(group))}") from None
        raise UsageError(str(e).splitlines()[0]) from None
    except OmegaConfBaseException as e:
        key = getattr(e, "full_key", None)
        first = str(e).splitlines()[0]
        raise UsageError(f"{key}: {first}" if key else first) from None
    except HydraException as e:
        cause = e.__cause__
        if isinstance(cause, OmegaConfBaseException) and getattr(cause, "full_key", None):
            raise UsageError(f"{cause.full_key}: {str(cause).splitlines()[0]}") from None
        msg = str(e).splitlines()[0]
        m = re.search(r"Key '([^']+)' is not in struct", str(e)) or re.search(r"Could not override '([^']+)'", str(e))
        if m and "not in struct" not in msg:
            msg = f"{m.group(1)}: no such config key"
        raise UsageError(msg) from None
    finally:
        GlobalHydra.instance().clear()
    assert isinstance(obj, Config)
    # Absolute output root: workers (other processes, other cluster nodes) must write where the
    # driver means, whatever their working directory.
    obj.out = str(Path(obj.out).expanduser().resolve()) if obj.out else obj.out
    try:
        return validate(obj)
    except ConfigError as e:
        raise UsageError(str(e)) from None


# The project's own packages: an import error inside them is a bug and keeps its traceback.
PROJECT_PACKAGES = {"datagen", "meshes", "labeling", "training"}


def _sigterm_as_interrupt(fn):
    """SIGTERM (``kill``, a scheduler's stop) ends a run like Ctrl-C: workers are stopped, the
    output folder's lock released, finished units kept, exit 130."""
    import functools

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        import signal
        import threading

        if threading.current_thread() is not threading.main_thread():
            return fn(*args, **kwargs)

        def interrupt(signum, frame):
            raise KeyboardInterrupt

        previous = signal.signal(signal.SIGTERM, interrupt)
        try:
            return fn(*args, **kwargs)
        finally:
            signal.signal(signal.SIGTERM, previous)

    return wrapper


@_sigterm_as_interrupt
def main(argv: list[str] | None = None) -> int:
    try:
        return _main(argv)
    except ImportError as e:
        top = (e.name or "").split(".")[0]
        if not top or top in PROJECT_PACKAGES:
            raise
        # Typically a `ray job submit ... -- python -m datagen` whose `python` is not the
        # project's environment: say which interpreter, in one line.
        what = f"no module named {top!r}" if isinstance(e, ModuleNotFoundError) else \
            f"cannot import {e.name!r} ({str(e).splitlines()[0] if str(e) else type(e).__name__})"
        print(f"error: {what} for {sys.executable}: run datagen with the project's environment "
              "(activate its .venv, or use its image)", file=sys.stderr)
        return 1


def _main(argv: list[str] | None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if any(a in ("-h", "--help", "help") for a in argv):
        print(help_text())
        return 0
    print_cfg = "--cfg" in argv
    argv = [a for a in argv if a != "--cfg"]
    bad = [a for a in argv if a.startswith("-")]
    if bad:
        print(f"error: unknown flag {bad[0]!r} (see --help)", file=sys.stderr)
        return 2
    try:
        cfg = compose(argv)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if print_cfg:
        print(json.dumps(cfg.to_dict(), indent=2))
        return 0

    from datagen.stages import StageUnavailable, get_stage, run_stage_module

    try:
        module = get_stage(cfg.stage.name)
    except (KeyError, StageUnavailable) as e:
        print(f"error: {e.args[0]}", file=sys.stderr)
        return 2
    try:
        summary = run_stage_module(module, cfg)
    except KeyboardInterrupt:
        print("\ninterrupted: finished units are kept; run the same command again to resume", file=sys.stderr)
        return 130
    except (OSError, ValueError, ConnectionError) as e:
        # Missing inputs (an earlier stage not run), unreadable or bad data, an unreachable
        # cluster: one line, no traceback.
        print(f"error: {type(e).__name__ + ': ' if not isinstance(e, (FileNotFoundError, ValueError)) else ''}{e}",
              file=sys.stderr)
        return 1
    for line in summary.lines():
        print(line)
    if not summary.success:
        print(f"[{summary.stage}] {summary.failed} unit(s) failed; see the manifest in {summary.out_dir}",
              file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
