"""The one error root of mapcal. Every error a user can cause is a :class:`MapcalError`; the command line
reports it as one line, ``error: ...``, with exit status 2 and no traceback.

- :class:`InputError` (also a ValueError): bad input (config, table, data file, pose set, command-line option);
  :class:`Unobservable` under it: the data do not determine X to the configured limit;
- :class:`RigStopped` (also a RuntimeError): the arm or the receiver stopped the run.

A stop by the user (Ctrl-C, SIGTERM, SIGHUP) is a KeyboardInterrupt; :func:`interrupt_in` finds it also where
compiled code handed it on as a SystemError.
"""

from __future__ import annotations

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


def interrupt_name(exc: KeyboardInterrupt) -> str:
    """The signal a KeyboardInterrupt stands for: "SIGTERM", "SIGHUP" (mapcal.cli's handlers) or Ctrl-C."""
    return str(exc.args[0]) if exc.args else "Ctrl-C"


def interrupt_in(exc: BaseException) -> KeyboardInterrupt | None:
    """The KeyboardInterrupt ``exc`` is or was raised from (its ``__cause__`` / unsuppressed ``__context__``
    chain), else None. A signal that lands while compiled code runs Python (a numba segmentation kernel calling
    its ``_numba_unpickle``) reaches the caller as a SystemError raised from the KeyboardInterrupt; it is still
    the user's stop, not a crash."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, KeyboardInterrupt):
            return exc
        seen.add(id(exc))
        exc = exc.__cause__ or (None if exc.__suppress_context__ else exc.__context__)
    return None
