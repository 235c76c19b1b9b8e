"""The sewtwin exception tree.

Every failure that a user can cause or must act on is a :class:`SewTwinError`. The CLI turns
one into a single line ``file:line: field.path: what was expected`` and exit code 2. Bad
arguments to a library function stay :class:`ValueError`. Nothing returns ``None`` to signal
failure.
"""

from __future__ import annotations

import re

__all__ = [
    "SewTwinError",
    "ConfigError",
    "OutputError",
    "TrajectoryFileError",
    "PlanningError",
    "ReachabilityError",
    "CalibrationError",
    "HardwareError",
    "HardwareInitError",
    "HardwareOperationError",
    "HardwareTimeoutError",
    "SafetyError",
]


class SewTwinError(Exception):
    """Base of all sewtwin errors.

    Parameters
    ----------
    message : str
        What was wrong and what was expected.
    file : str or path-like, optional
        The file the error is about.
    field : str, optional
        Dotted field path inside that file, e.g. ``segments[1].points_m[3]``.
    line : int, optional
        1-based line number in ``file`` where known.
    """

    def __init__(self, message: str, *, file=None, field: str | None = None,
                 line: int | None = None) -> None:
        self.message = _plain_numbers(" ".join(str(message).split()))
        self.file = None if file is None else str(file)
        self.field = field
        self.line = line
        super().__init__(self.one_line())

    def at_line(self, line: int | None) -> "SewTwinError":
        """Set the 1-based line (e.g. from a cell's line map after the fact); returns self."""
        self.line = line
        self.args = (self.one_line(),)
        return self

    def one_line(self) -> str:
        """The error as one line: ``file:line: field: message`` (parts that are known)."""
        where = ""
        if self.file is not None:
            where = self.file + (f":{self.line}" if self.line is not None else "") + ": "
        elif self.line is not None:
            where = f"line {self.line}: "
        field = f"{self.field}: " if self.field else ""
        return f"{where}{field}{self.message}"


class ConfigError(SewTwinError):
    """A cell file, layout file or other configuration is malformed."""


class OutputError(SewTwinError):
    """An output cannot be written (no permission, disk full, a folder in the way, or it
    would replace the command's input); nothing was written."""


class TrajectoryFileError(ConfigError):
    """A trajectory CSV/JSON file is malformed."""


class PlanningError(SewTwinError):
    """The seam cannot be planned as asked (degenerate curve, impossible schedule, ...)."""


class ReachabilityError(PlanningError):
    """A pose cannot be reached by the arm (IK failure, joint limit, collision)."""


class CalibrationError(SewTwinError):
    """Calibration failed: no markers, too few views, inconsistent images, ..."""


class HardwareError(SewTwinError):
    """Base of errors from the hardware link."""


class HardwareInitError(HardwareError):
    """The bus or a drive could not be opened or brought up."""


class HardwareOperationError(HardwareError):
    """An operation on an open bus or drive failed."""


class HardwareTimeoutError(HardwareError, TimeoutError):
    """The controller did not answer in time."""


class SafetyError(HardwareError):
    """A command was refused because it would violate a limit; nothing was sent."""


# numpy 2 reprs numbers as np.float64(7.0); a message prints the plain number.
_NP_SCALAR = re.compile(r"np\.(?:float|int|uint|complex)\d*\(([^()]*)\)")
_NP_BOOL = re.compile(r"np\.(True|False)_")


def _plain_numbers(text: str) -> str:
    return _NP_BOOL.sub(r"\1", _NP_SCALAR.sub(r"\1", text))
