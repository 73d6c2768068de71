"""Errors that the command line reports as ``error: ...`` with exit status 2."""

import re


class InputError(ValueError):
    """Bad input from the user (config, table, data file, pose set). The message is one line that says
    what is wrong and how to fix it."""


_NUMPY_REPR = re.compile(r"np\.(?:float|int|uint|bool_|complex)\w*\((?P<value>[^()]*)\)")


def plain_numbers(message: str) -> str:
    """``message`` on one line with NumPy scalar reprs (``np.float64(0.8)``) written as plain numbers (``0.8``)."""
    return " ".join(_NUMPY_REPR.sub(r"\g<value>", message).split())


class Unobservable(InputError):
    """An estimator's data do not determine X to the configured limit (``[calibration] max_sd_rotation_deg``,
    ``max_sd_translation_mm``): it returns no X, and the message is the one-line reason."""
