"""The one error root of mapcal. Every error a user can cause is a :class:`MapcalError`; the command line
reports it as one line, ``error: ...``, with exit status 2 and no traceback.

- :class:`InputError` (also a ValueError): bad input (config, table, data file, pose set, command-line option);
  :class:`Unobservable` under it: the data do not determine X to the configured limit;
- :class:`RigStopped` (also a RuntimeError): the arm or the receiver stopped the run.
"""

import re


class MapcalError(Exception):
    """The root: an error whose one-line message tells the user what happened and what to do."""


class InputError(MapcalError, ValueError):
    """Bad input from the user (config, table, data file, pose set). The message is one line that says
    what is wrong and how to fix it."""


class RigStopped(MapcalError, RuntimeError):
    """The arm or the receiver stopped the run (protective stop, emergency stop, lost connection, no data)."""


_NUMPY_REPR = re.compile(r"np\.(?:float|int|uint|bool_|complex)\w*\((?P<value>[^()]*)\)")


def plain_numbers(message: str) -> str:
    """``message`` on one line with NumPy scalar reprs (``np.float64(0.8)``) written as plain numbers (``0.8``)."""
    return " ".join(_NUMPY_REPR.sub(r"\g<value>", message).split())


class Unobservable(InputError):
    """An estimator's data do not determine X to the configured limit (``[calibration] max_sd_rotation_deg``,
    ``max_sd_translation_mm``): it returns no X, and the message is the one-line reason."""
