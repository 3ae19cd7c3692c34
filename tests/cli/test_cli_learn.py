"""`pgm learn` end to end through the JSON contract (reduced sizes), with the results re-checked
independently of the learner: legality of every policy entry and plan, exact references."""

import json
import subprocess
import sys

import pytest

from pgm.cli import main


def run_json(capsys, *argv):
    rc = main(["learn", *argv, "--json"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    return json.loads(out)


def test_anbn_json_and_plot(capsys, tmp_path):
    from pgm.models.anbn import expected_reward, optimum

    png = tmp_path / "anbn.png"
    r = run_json(capsys, "--task", "anbn", "--iterations", "5", "--samples", "50", "--trials", "3",
                 "--desired-length", "6", "--seed", "1", "--plot", str(png))
    assert png.stat().st_size > 1000
    assert len(r["history"]["return"]) == 5 and len(r["history"]["return"][0]) == 3
    params = {(lhs, rhs): p for lhs, rhs, p in r["parameters"]}
    assert set(params) == {("START", "A"), ("A", "a A b"), ("A", "c A b"), ("A", "a A c"), ("A", "a b")}
    assert sum(p for (lhs, _), p in params.items() if lhs == "A") == pytest.approx(1.0)
    probs = [params[("A", x)] for x in ("a A b", "c A b", "a A c", "a b")]
    assert r["learned"]["expected_reward"] == pytest.approx(expected_reward(probs, 6.0))
    assert r["reference"]["expected_reward"] == pytest.approx(optimum(6.0).expected_reward)


def test_tictactoe_json_policy_is_legal_and_evaluation_exact(capsys):
    from pgm.sim.tictactoe import evaluate_policy, expectimax, reachable_states

    r = run_json(capsys, "--task", "tictactoe", "--iterations", "4", "--samples", "30", "--trials", "2", "--seed", "0")
    pol = r["policy"]
    assert "." * 9 in pol
    for board, p in pol.items():
        assert len(board) == 9 and len(p) == 9
        assert sum(p) == pytest.approx(1.0)
        assert all(p[i] == 0 for i, c in enumerate(board) if c != ".")
    # the policy covers every state reachable under it, and its exact evaluation is reproduced
    assert set(reachable_states(lambda b: pol[b])) == set(pol)
    e = evaluate_policy(pol)
    assert r["evaluation"]["expected_return"] == pytest.approx(e.expected_return)
    assert r["evaluation"]["loss"] == pytest.approx(e.loss)
    assert r["evaluation"]["expectimax"] == pytest.approx(expectimax().expected_return)


@pytest.mark.slow
def test_cleaning_json_plans_are_legal(capsys):
    from pgm.sim.cleaning import check_plan, legal_boards, min_steps

    r = run_json(capsys, "--task", "cleaning", "--iterations", "2", "--samples", "1", "--seed", "0")
    cmap = r["collision_map"]
    assert len(cmap) == 9 and all(len(row) == 9 for row in cmap)
    assert {p["board"] for p in r["plans"]} == set(legal_boards())
    for plan in r["plans"]:
        ns, nc = check_plan(plan["board"], [tuple(s) for s in plan["steps"]], cmap)
        assert nc == 0
        assert ns >= min_steps(plan["board"], cmap)
    assert len(r["history"]["stages"]) == 8


def test_bad_inputs_exit_2(capsys):
    assert main(["learn", "--task", "chess", "--json"]) == 2
    assert "unknown task" in capsys.readouterr().err
    assert main(["learn", "--task", "anbn", "--method", "sgd", "--iterations", "1", "--json"]) == 2
    assert "invalid choice: 'sgd'" in capsys.readouterr().err
    assert main(["learn", "--task", "anbn", "--iterations", "0", "--json"]) == 2
    assert "--iterations" in capsys.readouterr().err
