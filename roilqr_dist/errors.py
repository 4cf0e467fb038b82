"""Error types that carry a one-line, user-facing message.

Every error the CLI reports without a traceback derives from ``RoilqrError``:
its ``str()`` names the offending field or step and what is allowed.
"""


class RoilqrError(Exception):
    """Base class for errors that are reported to the user as one line."""


class ConfigError(RoilqrError, ValueError):
    """A configuration field has a value that is not allowed."""


class SimulationError(RoilqrError, FloatingPointError):
    """A simulator produced non-finite values or the wrong shape."""


class EmptyBasisError(RoilqrError):
    """The POD snapshots carry no energy, so no basis can be built."""


def first_line(exc: BaseException) -> str:
    """The first line of an exception's message (or its type name): Ray's errors run to pages."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__
