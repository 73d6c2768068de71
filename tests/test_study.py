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
from mapcal.study.dispatch import trial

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


# ------------------------------------------------------------------------ paper-code on paper-like tables
def _paper_like_table(seed: int):
    """The study's Fig. 8 generator: random orientations N(0, 40°) per axis, 12 points over 15 mm, N(0, 0.5 mm)
    on lateral and range, one midplane row (pose 0, point 0), 60 calibration poses."""
    from mapcal.calibration.observations import Observations
    from mapcal.calibration.synthetic import random_image_to_tcp
    from mapcal.study.trials import paper_data, phantom_model_mm

    cfg = config_from_dict({"study": {"n_poses": 60, "n_calibration": 59, "n_evaluation": 1}}).study
    rng = np.random.default_rng(seed)
    x = random_image_to_tcp(rng)
    obs, _ = paper_data(cfg, x, phantom_model_mm(12, 3.0, cfg.spacing_mm), rng, array="linear")
    err = rng.normal(scale=0.5, size=(len(obs), 2))
    image, range_mm = obs.image_mm.copy(), obs.range_mm + err[:, 1]
    image[:, 0] += err[:, 0]
    image[obs.midplane, 1] = range_mm[obs.midplane]
    assert obs.midplane.sum() == 1 and len(np.unique(obs.pose)) == 60
    return Observations.build(obs.pose, obs.point, obs.tcp_pose, image, range_mm), x


def test_paper_code_and_ml_on_paper_like_linear_tables():
    from mapcal.calibration.estimators import calibrate
    from mapcal.calibration.metrics import target_registration_error
    from mapcal.config import CalibrationConfig, NoiseModel

    ccfg = CalibrationConfig(noise=NoiseModel(lateral_mm=0.5, axial_mm=0.5, elevation_mm=0.5, range_mm=0.5, midplane_mm=0.05))
    tre = {"paper-code": [], "ml": [], "paper": []}
    for seed in range(8):
        obs, x = _paper_like_table(seed)
        for method in tre:
            tre[method].append(target_registration_error(calibrate(obs, ccfg, method).image_to_tcp, x)["centre"])
    mean = {m: float(np.mean(v)) for m, v in tre.items()}
    assert mean["paper-code"] < 0.6 and mean["ml"] < 0.2, mean
    assert mean["paper"] > mean["paper-code"], mean  # the all-pairs fit is what the consecutive-pair chain is not


def test_paper_code_start_at_the_true_rolls_is_evaluation_only_and_reaches_the_same_fit():
    from mapcal.calibration.paper_code import paper_code
    from mapcal.config import CalibrationConfig, NoiseModel
    cfg = tiny_config().study.model_dump(mode="json")
    rows = trial({"study": "fig8", "seed": 2, "cell_id": 0, "repeat": 0, "n_points": 12, "scale": 3.0, "seg_mm": 0.5,
                  "oop_mm": 0.0, "distribution": "normal", "config": cfg})["rows"]
    by = {r["method"]: r for r in rows}
    assert by["paper-code"]["ok"] == 1 and by["paper-code-truth"]["ok"] == 1
    assert abs(by["paper-code"]["accuracy_mm"] - by["paper-code-truth"]["accuracy_mm"]) < 0.05
    obs, _ = _paper_like_table(3)
    ccfg = CalibrationConfig(noise=NoiseModel())
    seen = {}

    def start(groups, partial):
        seen["n"] = len(groups.ids)
        return np.zeros(len(groups.ids))  # a poor start: far from the star estimate

    a = paper_code(obs, ccfg, start).image_to_tcp
    b = paper_code(obs, ccfg).image_to_tcp
    assert seen["n"] == 60  # the hook replaced the star start for every registrable group
    assert np.all(np.isfinite(a)) and np.all(np.isfinite(b))


# ---------------------------------------------------------------------------------- uniform segmentation error
def test_uniform_cells_model_the_mean_and_have_no_bound_row():
    cfg = tiny_config().study.model_dump(mode="json")
    spec = {"study": "fig8", "seed": 0, "cell_id": 0, "repeat": 0, "n_points": 8, "scale": 3.0, "seg_mm": 1.0, "oop_mm": 0.0,
            "config": cfg}
    uni = {r["method"]: r for r in trial({**spec, "distribution": "uniform"})["rows"]}
    nor = {r["method"]: r for r in trial({**spec, "distribution": "normal"})["rows"]}
    assert "bound" in nor and "bound" not in uni and "ml-misspecified" not in nor
    assert uni["ml"]["ok"] == 1 and uni["ml-misspecified"]["ok"] == 1
    # the mean s/2 = 0.5 mm on lateral and range biases X when not modelled, and not when it is
    assert uni["ml-misspecified"]["accuracy_mm"] > 0.2 > uni["ml"]["accuracy_mm"]
    specs = build_specs(config_from_dict({"study": {**TINY, "segmentation_distribution": ["normal", "uniform"]}}))
    cells = {(s["study"], s.get("distribution"), s["seg_mm"], s["oop_mm"]) for s in specs}
    assert ("fig8", "uniform", 1.0, 0.0) in cells and ("fig7", "uniform", 1.0, 0.0) in cells
    assert not any(d == "uniform" and seg == 0 for _, d, seg, _ in cells)  # error-free cells run once
    with pytest.raises(InputError, match="segmentation_distribution"):
        config_from_dict({"study": {"segmentation_distribution": "laplace"}})


# ------------------------------------------------------------------------ claims regenerated from trials.csv
def _synthetic_trials(tmp_path):
    """A small trials.csv with chosen numbers: paper-code is submillimetre at 0.5 mm under N(0, s) only, paper
    nowhere; BXp and the ML as given."""
    rows = []

    def add(study, method, repeat, acc, dist="normal", **cell):
        rows.append({"study": study, "cell_id": 0, "repeat": repeat, "seed": 0, "method": method, "ok": 1,
                     "distribution": dist, "accuracy_mm": acc, "accuracy_abs_mm": acc, "precision_mm": acc,
                     "rotation_error_deg": acc, "translation_error_mm": acc, **cell})

    for dist in ("normal", "uniform"):
        for n in (8, 12):
            for scale in (1.0, 3.0):
                cell = dict(n_points=n, scale=scale, phantom_mm=5.0 * scale)
                for e in (0.5, 1.0):
                    for r in range(2):
                        pc = (0.3 if r == 0 else 0.5) if (dist == "normal" and e == 0.5) else 1.5 + r
                        add("fig8", "paper-code", r, pc, dist, seg_mm=e, oop_mm=0.0, **cell)
                        add("fig8", "paper", r, 3.0 + r, dist, seg_mm=e, oop_mm=0.0, **cell)
                        add("fig8", "ml", r, 0.05 * e, dist, seg_mm=e, oop_mm=0.0, **cell)
                        if dist == "normal":
                            for m in ("paper-code", "paper", "ml"):
                                add("fig8", m, r, 0.2 * e, dist, seg_mm=0.0, oop_mm=e, **cell)
        for s in (0.0, 0.5, 1.0):
            for o in (0.0, 0.5, 1.0):
                if s == 0 and dist == "uniform":
                    continue
                for r in range(2):
                    add("fig7", "bxp", r, 0.1 * s + 0.05 * o + 0.01 * r, dist, seg_mm=s, oop_mm=o)
                    add("fig7", "ml", r, 0.05 * s + 0.02 * o, dist, seg_mm=s, oop_mm=o)
    by_key = {}
    for i, row in enumerate(rows):
        row["cell_id"] = i  # one row per key is enough here
        by_key[spec_key(row)] = [{c: "" if row.get(c) is None else str(row.get(c)) for c in CSV_COLUMNS}]
    path = tmp_path / "trials.csv"
    path.write_text(csv_text(by_key))
    return path


def test_summary_claims_are_regenerated_from_trials_csv(tmp_path):
    from mapcal.study.report import write_outputs

    path = _synthetic_trials(tmp_path)
    rows = read_trials_csv(path)
    write_outputs(tmp_path, rows, tiny_config().study, {"command": "test", "n_trials": len(rows)})
    summary = (tmp_path / "summary.md").read_text()
    # every cell's mean from the csv itself
    vals = [float(r["accuracy_mm"]) for r in rows if r["study"] == "fig8" and r["method"] == "paper-code"
            and r["distribution"] == "normal" and r["seg_mm"] == "0.5" and r["n_points"] == "12" and r["scale"] == "3.0"]
    assert len(vals) == 2
    cell = f"12 pts/15 mm {np.mean(vals):.3f}"
    assert cell == "12 pts/15 mm 0.400"
    line = next(s for s in summary.splitlines() if s.startswith("- N(0, s), *paper-code: the authors' all-pairs fit*:")
                and "at 0.5 mm" in s)
    assert "**reproduces**" in line and cell in line
    uni = next(s for s in summary.splitlines() if s.startswith("- U[0, s), *paper-code: the authors' all-pairs fit*:")
               and "at 0.5 mm" in s)
    assert "**does not reproduce**" in uni and "12 pts/15 mm 2.000" in uni
    row1 = next(s for s in summary.splitlines() if s.startswith("| 1 |"))
    assert "| does not (both) | N(0, s): reproduces, U[0, s): does not |" in row1
    assert "- Reproduces with the authors' all-pairs fit, not with eq. 14 as printed: 1 (" in summary
    assert "with N(0, s) only)" in summary.split("- Reproduces with the authors' all-pairs fit")[1].splitlines()[0]
    bxp = np.mean([float(r["accuracy_mm"]) for r in rows if r["study"] == "fig7" and r["method"] == "bxp"
                   and r["seg_mm"] == "0.0" and r["oop_mm"] == "1.0"])
    assert f"accuracy {bxp:.3f} mm" in summary
    assert "truth" not in summary.split("## What was simulated")[0].replace("paper-code-truth", "")
    # the Fig. 8 cell table carries the same means
    assert "| N(0, s) | segmentation | 0.5 | 12 pts × 15 mm | 3.500 | 0.400 |" in (tmp_path / "fig8.md").read_text()


def test_readme_quotes_the_study_verdicts_word_for_word():
    from pathlib import Path

    from mapcal.study.report import verdict_block

    root = Path(__file__).resolve().parent.parent
    block = verdict_block((root / "docs" / "study" / "summary.md").read_text(encoding="utf-8"))
    assert "Reproduces with eq. 14 as printed" in block and "| 1 |" in block
    assert block in (root / "README.md").read_text(encoding="utf-8")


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


def test_docs_study_summary_is_what_its_trials_csv_gives():
    """docs/study/summary.md's verdicts are regenerated, word for word, from docs/study/trials.csv."""
    from pathlib import Path

    from mapcal.study.report import Table, verdict_block, verdict_text

    docs = Path(__file__).resolve().parent.parent / "docs" / "study"
    t = Table(read_trials_csv(docs / "trials.csv"))
    assert verdict_text(t).strip() + "\n" == verdict_block((docs / "summary.md").read_text(encoding="utf-8"))
