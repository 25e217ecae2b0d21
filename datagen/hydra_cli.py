"""Hydra's command line as its users know it, on top of the CLI's own composition.

A single run composes the config with Hydra's compose API (``datagen.cli.compose``: one-line
errors naming the key, outputs under ``out=``). Everything else goes through Hydra's own
machinery, the code ``@hydra.main`` runs: ``-m/--multirun`` sweeps (``seed=0,1,2``,
``seed=range(3)``, ``objects=glob(*)``) through the sweeper and a launcher plugin
(``hydra/launcher=basic`` by default, ``submitit_local`` / ``submitit_slurm`` with
``hydra-submitit-launcher``, ``ray`` with ``hydra-ray-launcher``), and ``--cfg job|hydra|all``,
``--resolve``, ``--package``, ``--info``, ``--shell-completion``, ``--hydra-help``,
``--version`` printed by Hydra. Every job of a sweep is composed and checked before the first
one starts, so a bad value in the third seed is the same one-line error as in a single run.

``hydra.*`` keys: ``hydra.run.dir`` is the output root of a single run (``out=``),
``hydra.job.chdir=true`` runs it in that folder (input paths given relative to the caller's
folder are resolved first), ``hydra.verbose`` sets log levels; ``hydra.sweep.dir`` /
``hydra.sweep.subdir`` (each job's ``out=``), ``hydra/launcher=`` and ``hydra.launcher.*`` apply
to sweeps. Any other ``hydra.*`` key, or a sweep key without ``-m``, is refused in one line.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

from datagen.cli import CONF_DIR, UsageError, compose, run_config

# hydra.* keys a single run honours; the rest of what Hydra knows applies to sweeps only
RUN_HYDRA_KEYS = ("hydra.run.dir", "hydra.job.chdir", "hydra.verbose")
SWEEP_HYDRA_PREFIXES = ("hydra.sweep.", "hydra.launcher.", "hydra.sweeper.", "hydra/launcher", "hydra/sweeper")
# Hydra flags that print something and exit (handed to Hydra unchanged)
PRINT_FLAGS = ("info", "shell_completion", "hydra_help")
LAUNCHER_EXTRAS = {"submitit_local": "slurm", "submitit_slurm": "slurm", "ray": "ray"}
LAUNCHER_PACKAGES = {"slurm": "hydra-submitit-launcher", "ray": "hydra-ray-launcher"}


class PrintedAndExit(Exception):
    """A flag that printed its answer (``--version``): exit with ``code``."""

    def __init__(self, code: int):
        super().__init__(code)
        self.code = code


def _parser() -> argparse.ArgumentParser:
    from hydra._internal.utils import get_args_parser

    parser = get_args_parser()

    def error(message: str):
        raise UsageError(message)

    parser.error = error  # type: ignore[method-assign]
    return parser


def _known_flags(parser: argparse.ArgumentParser) -> set[str]:
    return {s for a in parser._actions for s in a.option_strings} | {"-v", "--verbose", "-q", "--quiet"}


def parse(argv: list[str]) -> tuple[argparse.Namespace, list[str]]:
    """Hydra's own flags and the overrides; ``-v``/``--verbose`` and ``-q``/``--quiet`` (log
    levels) taken out first. A bare ``--cfg`` means ``--cfg job``. UsageError in one line."""
    parser = _parser()
    known = _known_flags(parser)
    verbose = quiet = 0
    rest: list[str] = []
    for i, a in enumerate(argv):
        if a in ("-v", "--verbose"):
            verbose += 1
        elif a in ("-q", "--quiet"):
            quiet += 1
        elif a.startswith("-") and a.split("=", 1)[0] not in known:
            raise UsageError(f"unknown flag {a!r} (see --help)")
        elif a in ("--cfg", "-c") and (i + 1 >= len(argv) or argv[i + 1].startswith("-") or "=" in argv[i + 1]):
            rest += [a, "job"]
        else:
            rest.append(a)
    try:
        args = parser.parse_args(rest)
    except SystemExit as e:  # --version: Hydra's version printed
        raise PrintedAndExit(int(e.code or 0)) from None
    args.verbose, args.quiet = verbose, quiet
    return args, list(args.overrides)


def _key(override: str) -> str:
    return override.split("=", 1)[0].lstrip("+~")


def is_hydra_override(override: str) -> bool:
    k = _key(override)
    return k == "hydra" or k.startswith("hydra.") or k.startswith("hydra/")


def check_hydra_overrides(overrides: list[str], multirun: bool) -> None:
    """Refuse, in one line, a ``hydra.*`` key this CLI would not honour."""
    for o in overrides:
        if not is_hydra_override(o):
            continue
        k = _key(o)
        if k in RUN_HYDRA_KEYS:
            continue
        if any(k == p.rstrip(".") or k.startswith(p) for p in SWEEP_HYDRA_PREFIXES):
            if not multirun:
                raise UsageError(f"{k}: applies to -m/--multirun sweeps only")
            continue
        raise UsageError(
            f"{k}: not used by datagen (it honours {', '.join(RUN_HYDRA_KEYS)}; with -m also "
            "hydra.sweep.dir, hydra.sweep.subdir, hydra/launcher=, hydra.launcher.*)"
        )


def _value(overrides: list[str], key: str) -> str | None:
    found = [o.split("=", 1)[1] for o in overrides if "=" in o and _key(o) == key]
    return found[-1] if found else None


def single_run_overrides(overrides: list[str]) -> tuple[list[str], dict[str, Any]]:
    """The config overrides of a single run and what its ``hydra.*`` keys ask: ``out`` from
    ``hydra.run.dir``, ``chdir``, ``verbose``."""
    check_hydra_overrides(overrides, multirun=False)
    plain = [o for o in overrides if not is_hydra_override(o)]
    run_dir = _value(overrides, "hydra.run.dir")
    if run_dir is not None:
        out = _value(plain, "out")
        if out is not None and Path(out).expanduser().resolve() != Path(run_dir).expanduser().resolve():
            raise UsageError(f"hydra.run.dir: {run_dir!r} and out={out!r} name two output roots; give one")
        plain.append(f"out={run_dir}")
    chdir = (_value(overrides, "hydra.job.chdir") or "false").lower()
    if chdir not in ("true", "false"):
        raise UsageError(f"hydra.job.chdir: must be true or false, got {chdir!r}")
    return plain, {"chdir": chdir == "true", "verbose": _value(overrides, "hydra.verbose")}


# ----------------------------------------------------------------------------- sweeps
def _search_path():
    from hydra._internal.utils import create_config_search_path

    return create_config_search_path(str(CONF_DIR))


def expand_sweep(overrides: list[str]) -> list[list[str]]:
    """The override list of every job of a basic sweep (``a=1,2``, ``range()``, ``glob()``,
    choice), as Hydra's basic sweeper forms them."""
    from hydra._internal.config_loader_impl import ConfigLoaderImpl
    from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    try:
        parser = OverridesParser.create(config_loader=ConfigLoaderImpl(config_search_path=_search_path()))
        parsed = parser.parse_overrides([o for o in overrides if not is_hydra_override(o)])
        batches = BasicSweeper.split_arguments(parsed, None)
    except (HydraException, OmegaConfBaseException) as e:
        raise UsageError(str(e).splitlines()[0]) from None
    return [list(job) for batch in batches for job in batch]


def _launcher_problem(overrides: list[str]) -> str | None:
    """One line for a ``hydra/launcher=`` choice whose plugin is not installed."""
    name = _value(overrides, "hydra/launcher")
    if name is None or name == "basic":
        return None
    from hydra.core.plugins import Plugins
    from hydra.plugins.launcher import Launcher

    installed = {p.__name__ for p in Plugins.instance().discover(Launcher)}
    need = {"submitit_local": "LocalLauncher", "submitit_slurm": "SlurmLauncher", "ray": "RayLauncher"}
    if name not in need:
        return (
            f"hydra/launcher: unknown option {name!r}; available: basic, submitit_local, submitit_slurm "
            "(extra 'slurm'), ray (extra 'ray')"
        )
    if need[name] not in installed:
        extra = LAUNCHER_EXTRAS[name]
        return (
            f"hydra/launcher: {name!r} needs {LAUNCHER_PACKAGES[extra]}: "
            f"pip install 'datagen[{extra}]' (or scripts/setup.sh with DATAGEN_EXTRAS={extra})"
        )
    return None


def check_sweep(overrides: list[str]) -> list[list[str]]:
    """Every job of the sweep composed and checked (one-line UsageError naming the job's
    overrides); the jobs' override lists."""

    check_hydra_overrides(overrides, multirun=True)
    problem = _launcher_problem(overrides)
    if problem:
        raise UsageError(problem)
    jobs = expand_sweep(overrides)
    for job in jobs:
        try:
            compose(job)
        except UsageError as e:
            what = " ".join(job)
            raise UsageError(f"{e} (in the sweep job {what!r})" if len(jobs) > 1 else str(e)) from None
    return jobs


def sweep_task(cfg) -> int:
    """One job of a sweep (any launcher, any process): its config as Hydra composed it, the
    output root its job folder; runs the stage like a single run and returns the exit status."""
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import OmegaConf

    from datagen.config import Config, validate

    hc = HydraConfig.get()
    obj = OmegaConf.to_object(cfg)
    assert isinstance(obj, Config)
    obj.out = str(Path(hc.runtime.output_dir).resolve())
    validate(obj)
    overrides = list(hc.overrides.task)
    # the command line that re-makes this one job (a job runs in a launcher's process, whose
    # own argv says nothing of the sweep)
    argv = [o for o in overrides if _key(o) != "out"] + [f"out={obj.out}"]
    return run_config(obj, argv=argv, overrides=overrides, job=f"{hc.job.num}")


def _hydra(task_name: str = "datagen"):
    from hydra._internal.hydra import Hydra

    from datagen.config import register_configs

    register_configs()
    return Hydra.create_main_hydra2(task_name=task_name, config_search_path=_search_path())


def multirun(overrides: list[str]) -> int:
    """Run a sweep through Hydra's sweeper and the chosen launcher; the largest exit status of
    its jobs (a job whose launcher lost it counts 1)."""
    from hydra.core.global_hydra import GlobalHydra
    from hydra.core.utils import JobStatus
    from hydra.errors import HydraException
    from hydra.types import RunMode
    from omegaconf.errors import OmegaConfBaseException

    from datagen.config import stage_default_overrides

    jobs = check_sweep(overrides)
    GlobalHydra.instance().clear()
    hydra = _hydra()
    try:
        # Hydra's own keys (hydra.launcher.*, hydra.sweep.*) checked as Hydra composes them, before
        # anything is launched: one line naming the key
        try:
            hydra.compose_config(
                config_name="config",
                overrides=stage_default_overrides(overrides),
                run_mode=RunMode.MULTIRUN,
                with_log_configuration=False,
            )
        except (HydraException, OmegaConfBaseException) as e:
            raise UsageError(_one_line(e)) from None
        batches = hydra.multirun(config_name="config", task_function=sweep_task, overrides=stage_default_overrides(overrides))
    finally:
        GlobalHydra.instance().clear()
    rc = 0
    returns = [r for batch in (batches or []) for r in (batch if isinstance(batch, (list, tuple)) else [batch])]
    for r in returns:
        if r.status == JobStatus.COMPLETED and isinstance(r._return_value, int):
            rc = max(rc, r._return_value)
        else:
            err = r._return_value
            print(
                f"error: sweep job {r.hydra_cfg.hydra.job.num if r.hydra_cfg else '?'}: "
                f"{type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}",
                file=sys.stderr,
            )
            rc = max(rc, 1)
    if len(returns) != len(jobs):
        print(f"error: {len(jobs)} sweep jobs, {len(returns)} returned", file=sys.stderr)
        rc = max(rc, 1)
    return rc


def _one_line(e: BaseException) -> str:
    """``key: reason`` of a Hydra or OmegaConf composition error."""
    import re

    text = str(e)
    cause = e.__cause__
    m = re.search(r"Could not override '([^']+)'", text)
    reason = str(cause).splitlines()[0] if cause is not None and str(cause) else text.splitlines()[0]
    if m and "To append to your config use" in text:
        reason = f"no such key (add one with +{m.group(1)}=VALUE where the node takes new keys)"
    return f"{m.group(1)}: {reason}" if m else text.splitlines()[0]


def hydra_print(args: argparse.Namespace, overrides: list[str]) -> int:
    """``--cfg``, ``--info``, ``--shell-completion``, ``--hydra-help``, ``--version``: Hydra's own
    output. ``--cfg`` composes and checks the overrides first (one-line errors)."""
    from hydra._internal.utils import _run_hydra
    from hydra.core.global_hydra import GlobalHydra

    from datagen.config import register_configs, stage_default_overrides

    if args.resolve and args.cfg is None:
        raise UsageError("--resolve: can only be used with --cfg (or --help)")
    if args.shell_completion and not any(_key(o) in ("install", "uninstall", "query") for o in overrides):
        raise UsageError(
            "--shell-completion: give install=bash|zsh|fish (print the script to source), uninstall=SHELL or query=SHELL"
        )
    if args.cfg is not None:
        check_hydra_overrides(overrides, multirun=bool(args.multirun))
        if args.multirun:
            check_sweep(overrides)
        else:
            compose(single_run_overrides(overrides)[0])
        overrides = stage_default_overrides(overrides)
    args.overrides = overrides
    args.config_path, args.config_name = str(CONF_DIR), "config"
    register_configs()
    GlobalHydra.instance().clear()
    if args.cfg == "hydra" and args.resolve and not args.package:
        return _print_resolved_hydra(overrides)
    try:
        _run_hydra(args=args, args_parser=_parser(), task_function=sweep_task, config_path=str(CONF_DIR), config_name="config")
    except SystemExit as e:
        return int(e.code or 0)
    finally:
        GlobalHydra.instance().clear()
    return 0


def _print_resolved_hydra(overrides: list[str]) -> int:
    """``--cfg hydra --resolve``: Hydra's node resolved against the whole config (it refers to
    ``out``, which Hydra's own printer drops before resolving), printed as Hydra prints it."""
    from hydra.core.global_hydra import GlobalHydra
    from hydra.types import RunMode
    from omegaconf import OmegaConf

    hydra = _hydra()
    try:
        cfg = hydra.compose_config(config_name="config", overrides=overrides, run_mode=RunMode.RUN, with_log_configuration=False)
        OmegaConf.resolve(cfg)
        sys.stdout.write(OmegaConf.to_yaml(OmegaConf.create({"hydra": cfg.hydra})))
    finally:
        GlobalHydra.instance().clear()
    return 0


def wants_hydra_print(args: argparse.Namespace) -> bool:
    return args.cfg is not None or any(getattr(args, f) for f in PRINT_FLAGS) or args.resolve


def refuse_unsupported(args: argparse.Namespace) -> None:
    for flag, name in (
        ("config_path", "--config-path/-cp"),
        ("config_name", "--config-name/-cn"),
        ("config_dir", "--config-dir/-cd"),
        ("experimental_rerun", "--experimental-rerun"),
    ):
        if getattr(args, flag):
            raise UsageError(
                f"{name}: not supported: the config is the project's conf/ ('config'); "
                "choose its options with GROUP=OPTION and key=value"
            )
    if args.package and args.cfg is None:
        raise UsageError("--package: can only be used with --cfg")


def chdir_inputs(overrides: list[str]) -> list[str]:
    """``hydra.job.chdir=true``: input folders given relative to the caller's folder, made
    absolute before the run moves into its output root."""
    out = []
    for o in overrides:
        k = _key(o)
        if k in ("data", "objects.path", "eval.checkpoint", "export.categories") and "=" in o:
            v = o.split("=", 1)[1]
            if v and v not in ("null", "default", "checkpoint") and not os.path.isabs(v) and os.path.exists(v):
                o = f"{o.split('=', 1)[0]}={os.path.abspath(v)}"
        out.append(o)
    return out
