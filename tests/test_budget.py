"""The error budget (mapcal.study.budget, ``mapcal budget``): the additivity arithmetic on a constructed table, bad
input, and a tiny budget end to end through the command line (real simulated rehearsals on a small grid)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from mapcal.cli import main
from mapcal.study.budget import budget_table, cells

ROOT = Path(__file__).resolve().parent.parent


def _rows(tre_by_on: dict, seeds: int = 2) -> list[dict]:
    """CSV-like rows: for each set of sources on (a ',' string), ``seeds`` rows of that TRE (and of the other metrics)."""
    return [{"on": on, "ok": "True", "rotation_error_deg": str(v), "translation_error_mm": str(v),
             "tre_centre_mm": str(v)} for on, v in tre_by_on.items() for _ in range(seeds)]


def test_additivity_and_shares_of_a_constructed_table():
    """Mean squares floor 1, a alone 2, b alone 3, all 4: the excesses add up exactly (ratio 1); all 7: ratio 0.5.
    A failed trial is counted, not averaged."""
    rows = _rows({"": 1.0, "a": np.sqrt(2), "b": np.sqrt(3), "a,b": 2.0})
    rows.append({"on": "a", "ok": "False", "error": "no element"})
    t = budget_table(rows, ["a", "b"])
    by = {r["cell"]: r for r in t["rows"]}
    assert [r["cell"] for r in t["rows"]] == [c for c, _ in cells(["a", "b"])] == ["all", "none", "a alone", "b alone",
                                                                                  "a off", "b off"]
    add = t["additivity"]["tre_centre_mm"]
    assert add["sum_alone_minus_floor"] == pytest.approx(3.0) and add["all_minus_floor"] == pytest.approx(3.0)
    assert add["ratio"] == pytest.approx(1.0)
    assert by["a alone"]["share"] == pytest.approx(1 / 3) and by["b alone"]["share"] == pytest.approx(2 / 3)
    assert by["a off"]["share"] == pytest.approx((4 - 3) / 3)  # "a off" is "b alone": turning a off saves 4 - 3
    assert by["all"]["rms_tre_centre_mm"] == pytest.approx(2.0) and by["a alone"]["n"] == 2
    assert by["a alone"]["n_failed"] == 1 and by["none"]["n_failed"] == 0
    assert budget_table(_rows({"": 1.0, "a": np.sqrt(2), "b": np.sqrt(3), "a,b": np.sqrt(7)}), ["a", "b"]
                        )["additivity"]["tre_centre_mm"]["ratio"] == pytest.approx(0.5)


def _vector_rows(errors: dict) -> list[dict]:
    """CSV-like rows with error vectors: ``errors`` maps each set of sources on to one (3,) vector per seed, used for
    all three metrics."""
    from mapcal.study.budget import ERROR_VECTORS

    rows = []
    for on, per_seed in errors.items():
        for seed, v in enumerate(per_seed):
            v = np.asarray(v, float)
            row = {"on": on, "ok": "True", "seed": str(seed)}
            for m, cols in ERROR_VECTORS.items():
                row[m] = str(np.linalg.norm(v))
                row.update({c: str(x) for c, x in zip(cols, v)})
            rows.append(row)
    return rows


def test_the_paired_variances_take_the_floor_out_and_add_up_for_independent_sources():
    """The floor's error e0 is large and points along a's effect: the unpaired excess of "a alone" (|e0 + da|^2 -
    |e0|^2) carries 2 e0.da, the paired one is |da|^2 exactly; with a's and b's effects orthogonal and additive the
    paired check is exactly 1; "a off" (= "b alone") is paired against "all", so it is |da|^2 again."""
    e0 = [np.array([3.0, 0, 0]), np.array([0, 3.0, 0])]
    da = [np.array([1.0, 0, 0]), np.array([0, 1.0, 0])]
    db = [np.array([0, 0, 2.0]), np.array([0, 0, -2.0])]
    rows = _vector_rows({"": e0, "a": [e + d for e, d in zip(e0, da)], "b": [e + d for e, d in zip(e0, db)],
                         "a,b": [e + d + f for e, d, f in zip(e0, da, db)]})
    t = budget_table(rows, ["a", "b"])
    by = {r["cell"]: r for r in t["rows"]}
    assert by["a alone"]["paired_ms_tre_centre_mm"] == pytest.approx(1.0)
    assert by["b alone"]["paired_ms_tre_centre_mm"] == pytest.approx(4.0)
    assert by["all"]["paired_ms_tre_centre_mm"] == pytest.approx(5.0) and by["none"]["paired_ms_tre_centre_mm"] == 0
    assert by["a off"]["paired_ms_tre_centre_mm"] == pytest.approx(1.0)  # all minus (b alone): a's effect
    assert by["a alone"]["ms_tre_centre_mm"] - by["none"]["ms_tre_centre_mm"] == pytest.approx(7.0)  # 1 + 2*3*1
    assert t["paired_additivity"]["tre_centre_mm"]["ratio"] == pytest.approx(1.0)
    assert by["b alone"]["share"] == pytest.approx(0.8) and by["all"]["n_paired"] == 2
    # an interaction: with b on, a's effect doubles; the paired check then says the sources do not add up
    rows = _vector_rows({"": e0, "a": [e + d for e, d in zip(e0, da)], "b": [e + d for e, d in zip(e0, db)],
                         "a,b": [e + 2 * d + f for e, d, f in zip(e0, da, db)]})
    assert budget_table(rows, ["a", "b"])["paired_additivity"]["tre_centre_mm"]["ratio"] == pytest.approx(5 / 8)


@pytest.mark.parametrize("argv, message", [
    (["--sources", "thermometer,bogus"], "unknown source 'bogus'"),
    (["--seeds", "0"], "--seeds must be at least 1"),
])
def test_bad_input_is_one_line_and_exit_2(argv, message, tmp_path, capsys):
    assert main(["budget", "--out", str(tmp_path / "b"), *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and err.startswith("error: ")
    assert not (tmp_path / "b").exists()


def _tiny_config(path: Path) -> Path:
    """configs/sim.toml with 4 points per pose, the system delay and the thermometer on."""
    text = (ROOT / "configs" / "sim.toml").read_text(encoding="utf-8")
    for pattern, value in ((r"^n_points = \d+", "n_points = 4"),
                           (r"^#? ?system_delay_s = .*$", "system_delay_s = 1.0e-6"),
                           (r"^#? ?water_temperature_error_c = .*$", "water_temperature_error_c = 1.0")):
        text, n = re.subn(pattern, value, text, count=1, flags=re.M)
        assert n == 1, pattern
    path.write_text(text, encoding="utf-8")
    return path


def test_a_tiny_budget_end_to_end(tmp_path, capsys):
    """2 sources x 2 seeds on the 2^3 grid (4 distinct cells: with two sources "a off" is "b alone"): exit 0, the table, the chart,
    budget.json/csv and report.html; a second run of the same command reruns nothing (resumed) and agrees."""
    config = _tiny_config(tmp_path / "tiny.toml")
    out = tmp_path / "budget"
    argv = ["budget", "--config", str(config), "--sources", "delay,thermometer", "--seeds", "2", "--steps", "2", "--workers", "2",
            "--out", str(out), "--quiet"]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "| delay alone | 2 |" in printed and "additivity (tre_centre_mm" in printed
    budget = json.loads((out / "budget.json").read_text())
    by = {r["cell"]: r for r in budget["rows"]}
    assert set(by) == {"all", "none", "delay alone", "thermometer alone", "delay off", "thermometer off"}
    assert all(r["n"] == 2 and r["n_failed"] == 0 for r in budget["rows"])
    assert by["delay off"]["rms_tre_centre_mm"] == by["thermometer alone"]["rms_tre_centre_mm"]
    # 1 us of unknown delay: every range 1.5 mm long, a translation error the floor does not have
    assert by["delay alone"]["rms_translation_error_mm"] > by["none"]["rms_translation_error_mm"]
    assert (out / "budget.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "budget.csv").read_text().splitlines()[0].startswith("cell,on,n,")
    assert "<img src='budget.png'" in (out / "report.html").read_text()
    assert len((out / "trials.csv").read_text().splitlines()) == 1 + 8
    assert main(argv) == 0  # every trial kept: nothing runs again
    assert json.loads((out / "budget.json").read_text())["rows"] == budget["rows"]
    assert main(["report", str(out)]) == 0 and "report.html" in capsys.readouterr().out
