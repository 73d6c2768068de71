"""One trial of the study, whichever sweep it belongs to: ``trial(spec)`` dispatches to the geometric studies
(trials.py), the acoustic one (acoustic.py), which both build on trials.py's scoring, or the error budget's
rehearsals (budget.py)."""

from __future__ import annotations

from mapcal.config import StudyConfig

from .acoustic import acoustic_trial
from .budget import budget_trial
from .trials import SWEEPS, _fig7, _fig8, _table1


def trial(spec: dict) -> dict:
    """Run one trial. ``spec``: study (a SWEEPS name), seed, cell_id, repeat, the cell's parameters and
    ``config`` (a StudyConfig dump; acoustic trials also ``full_config``). Returns ``{"key": ..., "rows": [...]}``,
    one row per method (plus the bound), each with the spec's key and cell parameters."""
    _single_threaded_blas()
    cfg = StudyConfig.model_validate(spec["config"])
    rows = {"fig7": _fig7, "fig8": _fig8, "table1": _table1, "acoustic": acoustic_trial,
            "budget": budget_trial}[spec["study"]](spec, cfg)
    common = {k: v for k, v in spec.items() if k not in ("config", "full_config")}
    return {"key": trial_key(spec), "rows": [{**common, **r} for r in rows]}


def trial_key(spec: dict) -> tuple[int, int, int, int]:
    return (SWEEPS.index(spec["study"]), int(spec["cell_id"]), int(spec["repeat"]), int(spec["seed"]))


_BLAS_LIMITED = False


def _single_threaded_blas() -> None:
    """Trials are the unit of parallelism: one BLAS thread per trial, in every executor alike (Dask's workers
    already run so), which also keeps every result bit-identical whatever runs it."""
    global _BLAS_LIMITED
    if _BLAS_LIMITED:
        return
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - threadpoolctl comes with the [study] extra
        return
    threadpool_limits(1)
    _BLAS_LIMITED = True
