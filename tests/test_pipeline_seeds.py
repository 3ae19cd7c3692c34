"""benchmarks/pipeline_seeds.py's page writing on hand-made rows (no ProbS, no games): the games
of every seed are pooled and tested by the exact multinomial test of sim.play."""

import importlib.util
import json
from pathlib import Path

from pgm.report import read_section
from pgm.sim.play import exact_outcome_test

ROOT = Path(__file__).resolve().parents[1]
EVAL = {"win": 0.8324, "draw": 0.1536, "loss": 0.0140, "expected_return": 1.6}


def _module():
    spec = importlib.util.spec_from_file_location("pipeline_seeds", ROOT / "benchmarks" / "pipeline_seeds.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _row(seed, w, d, l, unproducible=0):
    return {"seed": seed, "n_primitives": 7, "boundary_f1": 1.0, "sequences_equal_truth": True,
            "language_is_four_turns": True, "names": ["a"], "grammar": "START -> a (1.00)",
            "games": w + d + l + unproducible, "counts": {"win": w, "draw": d, "loss": l, "unproducible": unproducible},
            "p_value": 0.5, "exact_p_value": exact_outcome_test({"win": w, "draw": d, "loss": l}, EVAL),
            "boards_match": True, "max_placement_error_m": 0.001, "cleaning_contacts": 0, "cleaning_steps": 5,
            "cleaning_plan_steps": 5}


def test_pooled_line_sums_the_seeds_and_tests_them_exactly():
    mod = _module()
    rows = [_row(0, 17, 3, 0), _row(1, 15, 4, 1, unproducible=2), {"seed": 2, "games": 0, "play_error": "x"}]
    line = mod.pooled_line(rows, EVAL)
    p = exact_outcome_test({"win": 32, "draw": 7, "loss": 1}, EVAL)
    assert "40 completed games" in line and "2 stopped" in line and "W/D/L 32/7/1" in line
    assert f"p = {p:.3f}" in line and "consistent" in line
    bad = mod.pooled_line([_row(0, 5, 10, 5)], EVAL)
    assert "NOT consistent" in bad


def test_page_from_rows_keeps_the_prose(tmp_path):
    mod = _module()
    page = tmp_path / "page.md"
    page.write_text("# Pipeline results\n\nProse typed by hand.\n")
    rows = tmp_path / "r.json"
    rows.write_text(json.dumps({"rows": [_row(1, 16, 4, 0), _row(0, 18, 2, 0)], "stats": [], "evaluation": EVAL}))
    assert mod.main(["--from-rows", str(rows), "--out", str(page)]) == 0
    text = page.read_text()
    assert text.startswith("# Pipeline results\n\nProse typed by hand.\n")
    seeds = read_section(page, "pipeline-seeds")
    assert seeds.index("| 0 | 7 |") < seeds.index("| 1 | 7 |")
    assert "W/D/L 34/6/0" in seeds
