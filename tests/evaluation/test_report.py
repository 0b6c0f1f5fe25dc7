"""Report tables with seed-level intervals, the return-to-go sweep table and the report's figures."""

import csv
import math

import pytest

from torchrl_test.evaluation.report import (
    markdown_sweep,
    markdown_table1,
    markdown_table2,
    plot_return_vs_steps,
    plot_sweep,
    sweep_rows,
    table1_rows,
    table2_rows,
    write_csv,
)

T2 = 12.706205  # t_{0.975, 1}: two seeds
T3 = 4.302653  # t_{0.975, 2}: three episodes or seeds


def _ep(success, steps, ret, pick=5.0):
    return {"success": success, "steps": steps, "return": ret, "steps_pick": pick}


def _two_seeds():
    """TEST: seed 0 wins 2 of 2 (steps 20, 30), seed 1 wins 1 of 2 (40, 80); the heuristic: one seed."""
    return {("test", "square_table"): {0: [_ep(1.0, 20.0, -2.0), _ep(1.0, 30.0, -4.0)],
                                       1: [_ep(1.0, 40.0, -6.0), _ep(0.0, 80.0, -12.0)]},
            ("heuristic", "square_table"): {0: [_ep(1.0, 50.0, -6.0), _ep(1.0, 50.0, -6.0)]}}


def test_table1_with_two_seeds_shows_both_intervals(tmp_path):
    rows = table1_rows(_two_seeds(), {"square_table": -6.0}, furniture=("square_table",))
    test, heuristic = rows
    assert test["key"] == "test" and test["seeds_square_table"] == 2 and test["episodes_square_table"] == 4
    assert test["ASR_square_table"] == pytest.approx(0.75)
    # per episode: successes 1, 1, 1, 0 -> sd 0.5 over 4 episodes, t_{0.975, 3} = 3.182446
    assert test["ASR_ci_square_table"] == pytest.approx(3.182446 * 0.5 / 2, rel=1e-6)
    # over seeds: means 1.0 and 0.5 -> sd sqrt(0.125), half-width t_{0.975,1} * 0.25
    assert test["ASR_seed_ci_square_table"] == pytest.approx(T2 * 0.25, rel=1e-6)
    # AS: seed means 25 and 60 -> half-width t_{0.975,1} * 17.5
    assert test["AS_square_table"] == pytest.approx(42.5)
    assert test["AS_seed_ci_square_table"] == pytest.approx(T2 * 17.5, rel=1e-6)
    # AR against -6: per-seed mean returns -3, -9 -> AR 1.5, 0.5
    assert test["AR_square_table"] == pytest.approx(1.0)
    assert test["AR_seed_ci_square_table"] == pytest.approx(T2 * 0.5, rel=1e-6)
    assert heuristic["seeds_square_table"] == 1 and math.isnan(heuristic["AS_seed_ci_square_table"])

    md = markdown_table1(rows, furniture=("square_table",))
    lines = md.splitlines()
    assert lines[0] == "| Method (Square Table) | AR (↑) | ASR (↑) | AS (↓) | Seeds |"
    assert lines[2] == "| TEST (Ours) | 1.00 ± 1.15 (± 6.35) | 0.75 ± 0.80 (± 3.18) | 42.5 ± 41.8 (± 222.4) | 2 |"
    assert lines[3] == "| Heuristic Policy | 1.00 ± 0.00 (± n/a) | 1.00 ± 0.00 (± n/a) | 50.0 ± 0.0 (± n/a) | 1 |"
    assert "training seeds' means" in md

    path = write_csv(rows, tmp_path / "t1.csv")
    read = list(csv.DictReader(open(path)))
    assert {"ASR_square_table", "ASR_ci_square_table", "ASR_seed_ci_square_table", "seeds_square_table"} <= set(read[0])
    assert float(read[0]["AS_seed_ci_square_table"]) == pytest.approx(T2 * 17.5, rel=1e-6)
    assert read[1]["AS_seed_ci_square_table"] == "nan"


def test_table1_rows_on_two_furniture_and_a_plain_list():
    eps = _two_seeds()
    eps[("test", "stool")] = [_ep(0.0, 80.0, -12.0)]  # a plain list: one policy, one "seed"
    eps[("heuristic", "stool")] = {0: [_ep(1.0, 60.0, -8.0)]}
    rows = table1_rows(eps, {"square_table": -6.0, "stool": -8.0})
    assert rows[0]["seeds_stool"] == 1 and rows[0]["AR_stool"] == pytest.approx(0.5)
    line = markdown_table1(rows).splitlines()[2]
    assert line.startswith("| TEST (Ours) | 1.00 ± 1.15 (± 6.35) / 0.50 ± 0.00 (± n/a) |")
    assert line.endswith("| 2 / 1 |")


def test_table2_pools_seeds_with_both_intervals():
    eps = _two_seeds()[("test", "square_table")]
    rows = table2_rows({0.0: eps, 1.0: {0: eps[1], 1: eps[0], 2: eps[0]}}, -6.0)
    assert [r["noise_cm"] for r in rows] == [1.0, 0.0]
    assert rows[0]["seeds"] == 3 and rows[1]["seeds"] == 2
    # noise 1 cm: ASR per seed 0.5, 1, 1 -> mean 5/6, sd sqrt(1/12)
    assert rows[0]["ASR"] == pytest.approx(5 / 6)
    assert rows[0]["ASR_seed_ci"] == pytest.approx(T3 * math.sqrt(1 / 12) / math.sqrt(3), rel=1e-6)
    md = markdown_table2(rows)
    assert md.splitlines()[3] == "| 0.0 | 1.00 ± 1.15 (± 6.35) | 0.75 ± 0.80 (± 3.18) | 42.5 ± 41.8 (± 222.4) | 2 |"
    square = table2_rows({0.0: eps, 1.0: {0: eps[1], 1: eps[0], 2: eps[0]}}, -6.0, furniture="square_table")
    stool = table2_rows({0.0: eps}, -6.0, furniture="stool")
    assert [r["furniture"] for r in square + stool] == ["square_table"] * 2 + ["stool"]
    named = markdown_table2(square + stool).splitlines()  # rows of several furniture: a column names each
    assert named[0].startswith("| Furniture | Noise level (cm) |") and named[1] == "|---" * 6 + "|"
    assert named[2].startswith("| square table | 1.0 | ") and named[4] == "| stool " + md.splitlines()[3]


def test_sweep_rows_and_markdown():
    eps = {"q0.5": {0: [_ep(0.0, 80.0, -12.0)], 1: [_ep(1.0, 40.0, -6.0)], 2: [_ep(0.0, 80.0, -10.0)]},
           "q0.9": {0: [_ep(1.0, 30.0, -4.0)], 1: [_ep(1.0, 20.0, -2.0)], 2: [_ep(1.0, 40.0, -6.0)]},
           "max": {0: [_ep(1.0, 25.0, -3.0)]}}
    rows = sweep_rows(eps, reference_return=-6.0)
    assert [r["R0"] for r in rows] == ["q0.5", "q0.9", "max"]
    q05, q09, top = rows
    assert q05["ASR"] == pytest.approx(1 / 3) and q05["seeds"] == 3 and q05["episodes"] == 3
    # ASR per seed 0, 1, 0: sd sqrt(1/3); AS per seed 80, 40, 80: sd sqrt(1600/3)
    assert q05["ASR_seed_ci"] == pytest.approx(T3 * math.sqrt(1 / 3) / math.sqrt(3), rel=1e-6)
    assert q05["AS_seed_ci"] == pytest.approx(T3 * math.sqrt(1600 / 3) / math.sqrt(3), rel=1e-6)
    assert q09["AS"] == pytest.approx(30.0) and q09["AS_seed_ci"] == pytest.approx(T3 * 10 / math.sqrt(3), rel=1e-6)
    assert q09["AR"] == pytest.approx(1 + (-4.0 + 6.0) / 6.0)
    assert math.isnan(top["ASR_seed_ci"])
    md = markdown_sweep(rows).splitlines()
    assert md[0] == "| Target R_0 | ASR (↑) | AS (↓) | AR (↑) | Seeds |"
    assert md[3] == "| q0.9 | 1.00 ± 0.00 (± 0.00) | 30.0 ± 24.8 (± 24.8) | 1.33 ± 0.83 (± 0.83) | 3 |"
    assert md[4] == "| max | 1.00 ± 0.00 (± n/a) | 25.0 ± 0.0 (± n/a) | 1.50 ± 0.00 (± n/a) | 1 |"


def _png(path):
    assert path.exists() and path.stat().st_size > 1000
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plots_write_files(tmp_path):
    eps = _two_seeds()
    eps[("test", "stool")] = {0: [_ep(0.0, 80.0, -12.0), _ep(1.0, 35.0, -3.0)]}
    _png(plot_return_vs_steps(eps, tmp_path / "figs" / "return_vs_steps.png"))
    rows = sweep_rows({"q0.5": {0: [_ep(0.0, 80.0, -12.0)], 1: [_ep(1.0, 40.0, -6.0)]},
                       "constant": {0: [_ep(1.0, 30.0, -4.0)]}}, reference_return=-6.0)
    _png(plot_sweep(rows, tmp_path / "sweep.png"))
    with pytest.raises(ValueError):
        plot_sweep([], tmp_path / "none.png")
    with pytest.raises(ValueError):
        plot_return_vs_steps({}, tmp_path / "none.png")
