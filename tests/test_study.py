"""mapcal study: determinism over executors (processes, threads, a local Dask cluster), sane trial results,
the command line's bad input, and the outputs of a tiny quick run."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from mapcal.cli import main
from mapcal.config import Config, config_from_dict
from mapcal.errors import InputError
from mapcal.study.runner import CSV_COLUMNS, build_specs, csv_text, default_executor, read_trials_csv, run_study, spec_key
from mapcal.study.trials import trial

TINY = {"n_poses": 24, "n_calibration": 12, "n_evaluation": 12, "fig7_errors_mm": [0.0, 1.0],
        "quick_fig7_errors_mm": [0.0, 1.0], "fig8_points": [8], "fig8_scales": [2.0], "fig8_errors_mm": [1.0],
        "table1_steps": 3, "bound_draws": 16, "repeats": 1, "quick_repeats": 1}


def tiny_config(**study) -> Config:
    return config_from_dict({"study": {**TINY, **study}})


def _csv(rows) -> str:
    by_key = {}
    for r in rows:
        by_key.setdefault(spec_key(r), []).append(r)
    return csv_text(by_key)


def test_same_rows_whatever_the_executor():
    distributed = pytest.importorskip("distributed")
    specs = build_specs(tiny_config(), seed=3)
    assert {s["study"] for s in specs} == {"fig7", "fig8", "table1"}
    reference = _csv(run_study(specs, default_executor(1), progress=False))
    assert _csv(run_study(specs, default_executor(2), progress=False)) == reference
    with ThreadPoolExecutor(2) as pool:
        assert _csv(run_study(specs, pool, progress=False)) == reference
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as client:
        executor = client.get_executor()
        assert _csv(run_study(list(reversed(specs)), executor, progress=False)) == reference
    assert reference != _csv(run_study(build_specs(tiny_config(), seed=4), ThreadPoolExecutor(2), progress=False))


def _mean(specs, method, metric="accuracy_mm"):
    vals = [r[metric] for s in specs for r in trial(s)["rows"] if r["method"] == method and r["ok"]]
    assert len(vals) == len(specs), f"{method} failed on some draws"
    return float(np.mean(vals))


def test_zero_error_gives_zero_error_and_error_grows_with_noise():
    cfg = tiny_config().study.model_dump(mode="json")
    base = {"seed": 0, "cell_id": 0, "config": cfg}
    clean7 = trial({**base, "study": "fig7", "repeat": 0, "seg_mm": 0.0, "oop_mm": 0.0})["rows"]
    clean8 = trial({**base, "study": "fig8", "repeat": 0, "n_points": 8, "scale": 2.0, "seg_mm": 0.0, "oop_mm": 0.0})["rows"]
    for row in clean7 + clean8:
        if row["method"] != "bound":
            assert row["ok"] == 1, row["error"]
            assert row["accuracy_mm"] < 1e-6 and row["rotation_error_deg"] < 1e-6, row["method"]
    low = [{**base, "study": "fig7", "repeat": r, "seg_mm": 0.25, "oop_mm": 0.25} for r in range(4)]
    high = [{**s, "seg_mm": 2.0, "oop_mm": 2.0} for s in low]
    for method in ("bxp", "ml", "bound"):
        assert _mean(high, method, "precision_mm") > 2 * _mean(low, method, "precision_mm")


def test_ml_not_worse_than_the_paper_on_the_same_data():
    cfg = tiny_config().study.model_dump(mode="json")
    specs = [{"study": "fig8", "seed": 1, "cell_id": 0, "repeat": r, "n_points": 8, "scale": 2.0, "seg_mm": 1.0,
              "oop_mm": 0.0, "config": cfg} for r in range(3)]
    assert _mean(specs, "ml") <= _mean(specs, "paper")
    assert _mean(specs, "ml", "rotation_error_deg") <= _mean(specs, "paper", "rotation_error_deg")


def test_planar_phantom_is_refused_by_registration_but_not_by_the_ml():
    cfg = tiny_config().study.model_dump(mode="json")
    rows = trial({"study": "fig8", "seed": 0, "cell_id": 0, "repeat": 0, "n_points": 4, "scale": 1.0, "seg_mm": 0.5,
                  "oop_mm": 0.0, "config": cfg})["rows"]
    by = {r["method"]: r for r in rows}
    assert by["paper"]["ok"] == 0 and "registration" in by["paper"]["error"]
    assert by["ml"]["ok"] == 1 and by["ml"]["accuracy_mm"] < 1.0


@pytest.mark.parametrize("argv, message", [
    (["study", "--repeats", "0"], "--repeats must be at least 1"),
    (["study", "--workers", "0"], "--workers must be at least 1"),
    (["study", "--scheduler", "not-an-address"], "is not a Dask scheduler address"),
    (["study", "--scheduler", "tcp://127.0.0.1:1", "--scheduler-timeout", "1"], "cannot reach the Dask scheduler"),
])
def test_bad_input_exits_2_with_one_line(argv, message, capsys, tmp_path):
    pytest.importorskip("distributed")
    assert main([*argv, "--out", str(tmp_path / "out"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and message in err[0]


def test_study_config_is_validated():
    with pytest.raises(InputError, match="study.n_calibration"):
        config_from_dict({"study": {"n_poses": 50}})
    with pytest.raises(InputError, match="fig8_points"):
        config_from_dict({"study": {"fig8_points": [6]}})


def test_quick_run_writes_every_output_and_resumes(tmp_path, capsys):
    cfg = tmp_path / "tiny.toml"
    cfg.write_text("[study]\n" + "\n".join(f"{k} = {v!r}".replace("'", '"') for k, v in TINY.items()) + "\n")
    out = tmp_path / "study"
    argv = ["study", "--quick", "--config", str(cfg), "--out", str(out), "--workers", "2", "--quiet"]
    assert main(argv) == 0
    rows = read_trials_csv(out / "trials.csv")
    assert tuple(rows[0]) == CSV_COLUMNS
    assert {r["method"] for r in rows} >= {"bxp", "paper", "tsai", "base-aligned", "ml", "bound"}
    for name in ("fig7.png", "fig7_maps.png", "fig8.png", "table1.md", "table1.csv", "summary.md", "run.json"):
        assert (out / name).stat().st_size > 0, name
    summary = (out / "summary.md").read_text()
    assert "Claim 1" in summary and "Claim 9" in summary and "reproduce" in summary
    first = (out / "trials.csv").read_text()
    assert main(argv) == 0  # everything done: resumes with nothing to run, same table
    assert (out / "trials.csv").read_text() == first
    capsys.readouterr()
    assert main([*argv, "--seed", "5"]) == 2  # other settings in the same folder: refused, nothing lost
    assert "other settings" in capsys.readouterr().err
    assert (out / "trials.csv").read_text() == first


def test_an_observability_refusal_is_a_no_result_row():
    """With the gate at the calibration defaults (1°, 1 mm) a noisy draw's estimators return no X: the trial's
    rows say "no result: <reason>" (ok = 0) rather than crash or score a large error; the bound row stays."""
    cfg = tiny_config(max_sd_rotation_deg=1.0, max_sd_translation_mm=1.0).study.model_dump(mode="json")
    rows = trial({"seed": 0, "cell_id": 0, "config": cfg, "study": "fig7", "repeat": 0, "seg_mm": 2.0, "oop_mm": 2.0})["rows"]
    by = {r["method"]: r for r in rows}
    for method in ("bxp", "ml"):
        assert by[method]["ok"] == 0 and by[method]["error"].startswith(f"no result: {method}"), by[method]
        assert "not determined" in by[method]["error"] and "accuracy_mm" not in by[method]
    assert by["bound"]["ok"] == 1
