"""``python -m datagen [stage=NAME] [key=value ...]``: compose the Hydra config, check it, run a stage."""

from __future__ import annotations

import sys
from pathlib import Path

from datagen.cli import CONF_DIR, UsageError, compose, options, run_config

__all__ = ["CONF_DIR", "UsageError", "compose", "main", "run_config"]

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


def help_text() -> str:
    from datagen.config import GROUPS
    from datagen.stages import STAGE_MODULES

    stages = "\n".join(f"  {name:<10} {doc}" for name, (_, doc) in STAGE_MODULES.items())
    groups = "\n".join(f"  {g:<10} {', '.join(options(g))}" for g in GROUPS)
    return HELP.format(stages=stages, groups=groups)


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


if __name__ == "__main__":
    sys.exit(main())
