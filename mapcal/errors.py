"""Errors that the command line reports as ``error: ...`` with exit status 2."""


class InputError(ValueError):
    """Bad input from the user (config, table, data file, pose set). The message is one line that says
    what is wrong and how to fix it."""


class Unobservable(InputError):
    """An estimator's data do not determine X to the configured limit (``[calibration] max_sd_rotation_deg``,
    ``max_sd_translation_mm``): it returns no X, and the message is the one-line reason."""
