"""``python -m datagen [stage=NAME] [key=value ...]``: compose the Hydra config, check it, run a stage."""

from __future__ import annotations

import re
import sys
from pathlib import Path
from typing import Any

from datagen.resources import package_data

CONF_DIR = package_data("conf")

HELP = """\
usage: python -m datagen [-m] [stage=NAME] [GROUP=OPTION ...] [key=value ...] [--cfg job] [--help]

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

flags (Hydra's own; see --hydra-help):
  -m, --multirun       a sweep: seed=0,1,2  seed=range(3)  objects=glob(*)  one job each, under
                       hydra.sweep.dir (default OUT/multirun/DATE/TIME/N); hydra/launcher=basic
                       (default), submitit_local, submitit_slurm (extra 'slurm'), ray (extra 'ray')
  --cfg job|hydra|all  print the composed config (YAML) and exit; --resolve resolves it,
                       --package PKG prints one section
  --info [WHAT]        Hydra's information (all, config, defaults, defaults-tree, plugins, searchpath)
  --shell-completion   install=bash|zsh|fish: tab completion of overrides
  -v, --verbose        debug log lines too (hydra.verbose=true; hydra.verbose=NAME for one logger)
  -q, --quiet          warnings and errors only
  --help               this text

hydra keys: hydra.run.dir=DIR (the output root, as out=DIR), hydra.job.chdir=true (run in it),
  with -m: hydra.sweep.dir=DIR, hydra.sweep.subdir=PATTERN, hydra.launcher.KEY=VALUE

examples:
  python -m datagen stage=meshes objects=primitive
  python -m datagen stage=label objects=primitive executor=ray label.trials=8
  python -m datagen stage=scenes objects=primitive volume=paper camera=default
  python -m datagen -m stage=meshes seed=0,1 hydra/launcher=submitit_slurm
"""


def _options(group: str) -> list[str]:
    return sorted(p.stem for p in (CONF_DIR / group).glob("*.yaml"))


def help_text() -> str:
    from datagen.config import GROUPS
    from datagen.stages import STAGE_MODULES

    stages = "\n".join(f"  {name:<10} {doc}" for name, (_, doc) in STAGE_MODULES.items())
    groups = "\n".join(f"  {g:<10} {', '.join(_options(g))}" for g in GROUPS)
    return HELP.format(stages=stages, groups=groups)


from datagen.hydra_cli import UsageError  # noqa: E402  (one error type for every usage problem)


def _added_key_problem(override: str) -> str | None:
    """``+key=value`` for a key outside the schema: the same one line as a typo without ``+``
    (Hydra would add it to the config, and the schema would drop it silently)."""
    import dataclasses

    from datagen.config import GROUPS, Config

    if not override.startswith("+"):
        return None
    key = override.lstrip("+").split("=", 1)[0].split("@", 1)[0]
    if key in GROUPS or "/" in key or key == "hydra" or key.startswith("hydra."):
        return None  # a config group option (+recipe=paper), Hydra's own node
    node: Any = Config
    for part in key.split("."):
        if node is dict:
            return None  # a dict-valued field takes new keys
        if node is None:
            return f"{key}: Key {part!r} not in a value (it has no sub-keys)"
        names = {f.name: f for f in dataclasses.fields(node)}
        if part not in names:
            return f"{key}: Key {part!r} not in {node.__name__!r}"
        f = names[part]
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        node = type(default) if dataclasses.is_dataclass(default) else (dict if isinstance(default, dict) else None)
    return None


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
    for o in overrides:
        problem = _added_key_problem(o)
        if problem:
            raise UsageError(problem)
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
        what = (
            f"no module named {top!r}"
            if isinstance(e, ModuleNotFoundError)
            else f"cannot import {e.name!r} ({str(e).splitlines()[0] if str(e) else type(e).__name__})"
        )
        print(
            f"error: {what} for {sys.executable}: run datagen with the project's environment "
            "(activate its .venv, or use its image)",
            file=sys.stderr,
        )
        return 1


def _main(argv: list[str] | None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if any(a in ("-h", "--help", "help") for a in argv):
        print(help_text())
        return 0
    from datagen import hydra_cli, logs

    try:
        args, overrides = hydra_cli.parse(argv)
        hydra_cli.refuse_unsupported(args)
        if hydra_cli.wants_hydra_print(args):
            return hydra_cli.hydra_print(args, overrides)
        logs.configure(verbose=args.verbose, quiet=args.quiet, hydra_verbose=hydra_cli._value(overrides, "hydra.verbose"))
        if args.multirun:
            return hydra_cli.multirun(overrides)
        plain, hydra_opts = hydra_cli.single_run_overrides(overrides)
        if hydra_opts["chdir"]:
            plain = hydra_cli.chdir_inputs(plain)
        cfg = compose(plain)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except hydra_cli.PrintedAndExit as e:
        return e.code
    if not hydra_opts["chdir"]:
        return run_config(cfg, argv=argv, overrides=overrides)
    # hydra.job.chdir=true: the run's working directory is its output root (Hydra's meaning)
    import os

    here = os.getcwd()
    Path(cfg.out).mkdir(parents=True, exist_ok=True)
    os.chdir(cfg.out)
    try:
        return run_config(cfg, argv=argv, overrides=overrides)
    finally:
        os.chdir(here)


def run_config(cfg, argv: list[str] | None = None, overrides: list[str] | None = None, job: str | None = None) -> int:
    """Run the stage a checked config names; the exit status (errors in one line on stderr)."""
    from datagen import logs, outcome, runinfo
    from datagen.stages import StageUnavailable, get_stage, run_stage_module

    try:
        module = get_stage(cfg.stage.name)
    except (KeyError, StageUnavailable) as e:
        print(f"error: {e.args[0]}", file=sys.stderr)
        return 2
    before = outcome.folders(cfg.out)
    try:
        with runinfo.invocation(argv if argv is not None else sys.argv[1:], overrides or [], job=job):
            summary = run_stage_module(module, cfg)
            for line in summary.lines():  # on stdout and in the run's log file
                logs.get("datagen.cli").info(line)
    except KeyboardInterrupt:
        print("\ninterrupted: finished units are kept; run the same command again to resume", file=sys.stderr)
        return 130
    except (OSError, ValueError, ConnectionError) as e:
        # Missing inputs (an earlier stage not run), unreadable or bad data, an unreachable
        # cluster: one line, no traceback, and no folder left that holds nothing.
        outcome.remove_empty_new(cfg.out, before)
        print(
            f"error: {type(e).__name__ + ': ' if not isinstance(e, (FileNotFoundError, ValueError)) else ''}{e}", file=sys.stderr
        )
        return 1
    if not summary.success:
        print(f"[{summary.stage}] {summary.failed} unit(s) failed; see the manifest in {summary.out_dir}", file=sys.stderr)
        return 1
    problem = outcome.nothing_made(summary)
    if problem:
        print(f"error: {problem}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
