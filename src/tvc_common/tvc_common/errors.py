"""The suite's error types, each a one-line message, and the one error line of every CLI.

Bag errors carry the bag's path in the message (and in ``.path``), so a failing import or
test names the file at fault, whatever library raised underneath.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from typing import NoReturn, Union

PathLike = Union[str, "os.PathLike[str]"]


class BagError(Exception):
    """A rosbag2 bag cannot be read or written. ``str(exc)`` is ``"<path>: <reason>"``."""

    def __init__(self, path: PathLike, reason: str):
        self.path = os.fspath(path)
        self.reason = " ".join(str(reason).split()) or type(self).__name__
        super().__init__(f"{self.path}: {self.reason}")


class BagReadError(BagError):
    """The bag is missing, not a rosbag2 bag, or holds messages that cannot be decoded."""


class BagWriteError(BagError):
    """The bag cannot be created or written (exists already, bad samples, disk error)."""


class RunError(RuntimeError):
    """A ROS run (plant, controller, recorder processes) failed; one line saying why."""


class RunTimeout(RunError):
    """A ROS run did not finish within its wall-clock timeout; its processes were killed."""


class InvalidParameter(ValueError):
    """A parameter value that cannot be simulated or used; the message is one line naming it."""


class StartupError(Exception):
    """A node cannot start with the configuration it was given; the message is the one line
    it logs before it exits 2."""


class UnusableInput(ValueError):
    """A recording or model an analysis cannot use; the message is one line."""


class RecordingError(UnusableInput):
    """A recording or mapping that cannot be read; the message names the file."""


class OutputError(OSError):
    """An output directory that cannot be made or written; the message is one line naming
    it and what to do."""


def fail(message: object, code: int = 2) -> int:
    """One line on stderr (whitespace folded), and the exit code: how every CLI reports bad
    input."""
    print(f"error: {' '.join(str(message).split())}", file=sys.stderr)
    return code


class ArgumentParser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` whose usage errors are the contract's one line (``error:``
    what, and where the help is), exit 2, instead of the usage block and the message."""

    def error(self, message: str) -> NoReturn:
        """One line on stderr, exit 2 (argparse's code for a bad command line)."""
        self.exit(2, f"error: {' '.join(message.split())} (see {self.prog} --help)\n")


def _number(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        # inf and nan parse as floats: each would reach the analysis (int(inf) raises, a nan
        # compares False everywhere)
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number; give a number "
                                         "such as 1.5")
    return value


def finite_float(text: str) -> float:
    """``type=`` of a float option: a finite number (argparse's ``float`` takes inf, nan)."""
    return _number(text)


def positive_float(text: str) -> float:
    """``type=`` of a float option that must be finite and > 0 (a length, a rate)."""
    value = _number(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be > 0")
    return value


def nonnegative_float(text: str) -> float:
    """``type=`` of a float option that must be finite and >= 0 (a noise, a spread)."""
    value = _number(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= 0")
    return value
