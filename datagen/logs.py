"""Logging: the standard :mod:`logging` module under the ``datagen`` logger.

Console lines keep the pipeline's own ``[stage] message`` form on stdout (warnings and errors on
stderr); levels: INFO by default, ``-v``/``--verbose`` or ``hydra.verbose=true`` DEBUG,
``hydra.verbose=NAME[,NAME]`` DEBUG for those loggers only, ``-q``/``--quiet`` WARNING. Each run
also logs to a file beside its manifest (:func:`attach`, called by :mod:`datagen.runinfo`), with
times and levels. Progress bars (tqdm) are not log lines and are unchanged.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

ROOT = "datagen"
FILE_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


class _Console(logging.Filter):
    """Console lines: at or above the chosen level (DEBUG for the loggers ``hydra.verbose``
    names), below WARNING on stdout, WARNING and up on stderr."""

    def __init__(self, stderr: bool):
        super().__init__()
        self.stderr = stderr
        self.level = logging.INFO
        self.debug_names: list[str] = []

    def filter(self, record: logging.LogRecord) -> bool:
        if self.stderr:
            return record.levelno >= logging.WARNING
        if record.levelno >= logging.WARNING:
            return False
        if record.levelno >= self.level:
            return True
        return any(record.name == n or record.name.startswith(n + ".") for n in self.debug_names)


class _Stream(logging.StreamHandler):
    """A stream handler that looks up ``sys.stdout``/``sys.stderr`` at each line (so captured or
    redirected streams, as in tests and notebooks, get the lines)."""

    def __init__(self, name: str):
        super().__init__()
        self.stream_name = name

    @property
    def stream(self):
        return getattr(sys, self.stream_name)

    @stream.setter
    def stream(self, value):
        pass


def _console_filters(logger: logging.Logger) -> list[_Console]:
    return [f for h in logger.handlers for f in h.filters if isinstance(f, _Console)]


def configure(verbose: int = 0, quiet: int = 0, hydra_verbose: str | None = None) -> logging.Logger:
    """Console output of the ``datagen`` loggers at the level asked (idempotent). The loggers
    themselves pass everything (DEBUG): a run's log file gets every line."""
    logger = logging.getLogger(ROOT)
    if not _console_filters(logger):
        for stream in ("stdout", "stderr"):
            h = _Stream(stream)
            h.addFilter(_Console(stderr=stream == "stderr"))
            h.setFormatter(logging.Formatter("%(message)s"))
            logger.addHandler(h)
        logger.propagate = False
    level, names = logging.INFO, []
    hv = (hydra_verbose or "").strip()
    if verbose or hv.lower() in ("true", ROOT):
        level = logging.DEBUG
    elif hv and hv.lower() not in ("false", "null", "none"):
        names = [n.strip() for n in hv.strip("[]").split(",") if n.strip()]
        names = [n if n.startswith(ROOT) else f"{ROOT}.{n}" for n in names]
    if quiet:
        level = logging.WARNING
    for f in _console_filters(logger):
        f.level, f.debug_names = level, names
    logger.setLevel(logging.DEBUG)
    return logger


def get(name: str) -> logging.Logger:
    """The logger of a module: ``datagen.<module>`` for every package of the project, so one
    level and one set of handlers cover them all."""
    if not name.startswith(ROOT + ".") and name != ROOT:
        name = f"{ROOT}.{name}"
    logger = logging.getLogger(name)
    if not _console_filters(logging.getLogger(ROOT)):
        configure()
    return logger


def attach(path: str | Path) -> logging.Handler:
    """Every ``datagen`` log line from now on also in the file ``path`` (with time and level)."""
    handler = logging.FileHandler(path, encoding="utf-8")
    handler.setFormatter(logging.Formatter(FILE_FORMAT))
    logging.getLogger(ROOT).addHandler(handler)
    return handler


def detach(handler: logging.Handler) -> None:
    logging.getLogger(ROOT).removeHandler(handler)
    handler.close()
