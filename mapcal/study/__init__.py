"""The paper's simulation study (Zhang et al. 2018, Figs 7-8, a Table 1 analogue) and mapcal past it:
``trial(spec)`` (dispatch.py; the sweeps in trials.py and acoustic.py), ``build_specs`` and ``run_study(specs, executor)`` (runner.py), the outputs
(report.py); ``mapcal study`` is mapcal.cli.study."""

from .runner import build_specs, run_study
from .dispatch import trial

__all__ = ["build_specs", "run_study", "trial"]
