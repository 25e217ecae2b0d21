"""One run from the command line's words: the config composed with Hydra's compose API and
checked (:func:`compose`, every problem one :class:`UsageError` naming the key), and the stage it
names run with the run's records (:func:`run_config`). Used by ``python -m datagen``
(``datagen/__main__.py``), Hydra's sweeps (``datagen/hydra_cli.py``) and the Python API."""

from __future__ import annotations

import re
import sys
from pathlib import Path
from typing import Any

from datagen.resources import package_data

CONF_DIR = package_data("conf")


class UsageError(ValueError):
    """A problem with the command line or the config it composes, said in one line."""


def options(group: str) -> list[str]:
    return sorted(p.stem for p in (CONF_DIR / group).glob("*.yaml"))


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
            raise UsageError(f"{group}: unknown option {option!r}; available: {', '.join(options(group))}") from None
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
