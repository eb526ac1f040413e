"""Logging to stderr: stdout carries only results."""

import logging
import sys
from typing import Protocol

LOGGER_NAME = "gtauav"


def get_logger(name: str | None = None) -> logging.Logger:
    """The package's logger (gtauav, or gtauav.<name>)."""
    return logging.getLogger(LOGGER_NAME if name is None else f"{LOGGER_NAME}.{name}")


def configure(verbosity: int) -> None:
    """verbosity: -1 quiet (warnings only), 0 info, 1+ debug."""
    level = logging.WARNING if verbosity < 0 else logging.INFO if verbosity == 0 else logging.DEBUG
    logger = logging.getLogger(LOGGER_NAME)
    logger.handlers.clear()
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(message)s" if verbosity <= 0 else "%(levelname)s %(name)s: %(message)s"))
    logger.addHandler(handler)
    logger.setLevel(level)
    logger.propagate = False


def progress_enabled() -> bool:
    """Progress bars only when info-level logging is on."""
    return logging.getLogger(LOGGER_NAME).getEffectiveLevel() <= logging.INFO


class Summary(Protocol):
    """What every command's run returns to its CLI: the lines it logs when done."""

    def lines(self) -> list[str]:
        """The summary, a line per fact, for stderr."""


def log_summary(command: str, summary: Summary) -> None:
    """Log a run's summary on stderr (stdout is for results)."""
    logger = get_logger(command)
    for line in summary.lines():
        logger.info(line)
