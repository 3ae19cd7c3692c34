"""The pipeline on 5 demonstration seeds: writes the generated section of docs/pipeline-results.md.

For each seed: simulated tic-tac-toe demonstrations (``make_demos(columns="board")``) → the
task's rest candidates → ProbS (K, boundary F1, sequences equal to the truth up to names) →
grammar induction with the library's connectivity (is the language the four turns?) → games
of one NPG strategy against the thesis opponent in pybullet with the attributed turn grammar of
the learned grammar and library (W/D/L against the strategy's exact outcome probabilities,
placement errors) → one cleaning plan of the learned cleaning policy on the two Pandas
(contacts, steps against the plan's).

    python benchmarks/pipeline_seeds.py [--seeds 0,1,2,3,4] [--games 3] [--out docs/pipeline-results.md]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time


def run_seed(seed: int, games: int, policy: dict, cleaning: dict, log) -> dict:
    from pgm.inference.pipeline import induce_grammar, language_equals, learn_library
    from pgm.models.attributes import movement_grammar
    from pgm.sim.demos import TICTACTOE_TURNS, make_demos
    from pgm.sim.placement import ARM_DOFS, turn_samples
    from pgm.sim.play import play_tictactoe, run_cleaning, turn_keywords
    from pgm.sim.tasks import get, induction_task

    row = {"seed": seed}
    task = make_demos("tictactoe", seed=seed, columns="board")
    t0 = time.perf_counter()
    lib = learn_library(task, seed=seed)
    row.update({k: lib.figures[k] for k in ("n_primitives", "boundary_f1", "ari", "sequences_equal_truth")})
    row["names"] = list(lib.library.names)
    log(f"seed {seed}: ProbS K={row['n_primitives']} F1={row['boundary_f1']:.3f} ({time.perf_counter() - t0:.0f} s)")
    st = dict(get("tictactoe", "induction").settings)
    it = induction_task(lib.sequences, **{k: st[k] for k in ("eta_rules", "eta_productions", "eta_length", "steps")},
                        name="tictactoe", weights=st["weights"])
    it = dataclasses.replace(it, chains=4)
    res, _ = induce_grammar(it, lib.library, lib.dof_sets, seed=seed)
    four = [t for t, _ in TICTACTOE_TURNS]
    row["language_is_four_turns"] = language_equals(res.grammar, four)
    row["language_is_demonstrated"] = language_equals(res.grammar, set(lib.sequences))
    row["grammar"] = res.grammar.to_text()
    log(f"seed {seed}: induced grammar, four turns: {row['language_is_four_turns']}")
    try:
        samples = turn_samples()
        n = {a: samples.get(a, 50) for a in lib.library.names}
        mg = movement_grammar(res.grammar, lib.library, turn_keywords(lib.library.names), target_dofs=ARM_DOFS, n_samples=n)
        ev = policy["evaluation"]
        play = play_tictactoe(mg, policy["policy"], games, seed=seed,
                              exact={k: ev[k] for k in ("win", "draw", "loss")}).to_dict()
        row.update(games=play["games"], counts=play["counts"], p_value=play["p_value"],
                   boards_match=play["boards_match"], max_placement_error_m=play["max_placement_error_m"])
    except Exception as exc:  # a seed whose grammar cannot produce a move is reported, not hidden
        row.update(games=0, play_error=str(exc).splitlines()[0][:160])
    log(f"seed {seed}: games {row.get('counts')} {row.get('play_error', '')}")
    plan = next(p for p in cleaning["plans"] if p["board"] == cleaning["board"])
    steps = [tuple(None if v is None else int(v) for v in s) for s in plan["steps"]]
    cl = run_cleaning(cleaning["board"], steps)
    row.update(cleaning_board=cleaning["board"], cleaning_contacts=cl["contacts"], cleaning_steps=cl["steps"],
               cleaning_plan_steps=cl["plan_steps"], cleaning_all_in_basket=cl["all_in_basket"],
               cleaning_min_distance_m=cl["min_distance_m"])
    return row


def table(rows, policy_eval, board) -> str:
    lines = ["| seed | K (7 true) | boundary F1 (±3 samples) | sequences = truth up to names | language = 4 turns | "
             "games W/D/L | chi-square p vs exact | physical = logical board after every executed move | largest placement error (cm) | "
             "cleaning contacts | cleaning steps / plan |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        c = r.get("counts") or {}
        wdl = (f"{c.get('win', 0)}/{c.get('draw', 0)}/{c.get('loss', 0)}" + (f" (+{c['unproducible']} stopped: unproducible move)" if c.get("unproducible") else "")) if r.get("games") else f"not played: {r.get('play_error', '')}"
        err = f"{100 * r['max_placement_error_m']:.2f}" if r.get("games") else "–"
        p = f"{r['p_value']:.2f}" if r.get("p_value") is not None else "–"
        lines.append(f"| {r['seed']} | {r['n_primitives']} | {r['boundary_f1']:.3f} | {r['sequences_equal_truth']} | "
                     f"{r['language_is_four_turns']} | {wdl} | {p} | {r.get('boards_match', '–')} | {err} | "
                     f"{r['cleaning_contacts']} | {r['cleaning_steps']} / {r['cleaning_plan_steps']} |")
    e = policy_eval
    lines += ["", f"The strategy's exact outcome probabilities (the same NPG policy for every seed): win {e['win']:.4f}, "
              f"draw {e['draw']:.4f}, loss {e['loss']:.4f}.  Cleaning board `{board}` (left arm removes o, right arm x), "
              "the plan of the learned cleaning policy.  Primitive names are a majority vote of the true labels "
              "over each learned primitive's segments.", ""]
    for r in rows:
        lines.append(f"- seed {r['seed']}: names {', '.join(r['names'])}; grammar: `{' / '.join(r['grammar'].splitlines())}`")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", default="0,1,2,3,4")
    ap.add_argument("--games", type=int, default=3)
    ap.add_argument("--board", default="ox.xo.x..")
    ap.add_argument("--out", default="docs/pipeline-results.md")
    args = ap.parse_args(argv)

    def log(msg):
        sys.stderr.write(f"[pipeline] {msg}\n")
        sys.stderr.flush()

    from pgm.cli.learn import learn_task
    from pgm.report import replace_section

    ttt, _ = learn_task("tictactoe", iterations=60, trials=2, seed=0)
    cl, _ = learn_task("cleaning", iterations=10, samples=4, trials=1, seed=0)
    cleaning = {"plans": cl["plans"], "board": args.board}
    rows = [run_seed(int(s), args.games, ttt, cleaning, log) for s in args.seeds.split(",")]
    body = table(rows, ttt["evaluation"], args.board)
    replace_section(args.out, "pipeline-seeds", body, title="Pipeline results")
    print(json.dumps({"rows": rows}, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
