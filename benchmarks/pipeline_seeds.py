"""The pipeline on 5 demonstration seeds: writes the generated section of docs/pipeline-results.md.

For each seed: simulated tic-tac-toe demonstrations (``make_demos(columns="sides")``) → the
task's rest candidates → ProbS (K, boundary F1, sequences equal to the truth up to names) →
grammar induction with the library's connectivity (is the language the four turns?) → games
of one NPG strategy against the thesis opponent in pybullet with the attributed turn grammar of
the learned grammar and library (W/D/L against the strategy's exact outcome probabilities,
placement errors) → one cleaning plan of the learned cleaning policy on the two Pandas
(contacts, steps against the plan's).

Before that, the cause of merged primitives: for every layout of ``sim.demos.COLUMNS`` and
seed, the true segments' weights (ProbS's weight space: translation-invariant projections,
ProbS's basis size) give the distance between the centres of pick_near/pick_far and of
place_left/place_right, each primitive's spread (root mean squared distance to its centre) and
the Anderson-Darling statistic G-means computes when it tests the pooled pair for a split
(critical value at ProbS's significance), and the K that G-means finds on all true segments.

    python benchmarks/pipeline_seeds.py [--seeds 0,1,2,3,4] [--games 20] [--out docs/pipeline-results.md]
        [--rows-out R.json]   # one process per seed, then: --from-rows R0.json,R1.json,...
    python benchmarks/pipeline_seeds.py --candidates [--seeds ...]   # the rest-candidate section only
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

LAYOUT = "sides"
PAIRS = (("pick_near", "pick_far"), ("place_left", "place_right"))


def split_statistics(layout: str, seed: int) -> dict:
    """G-means' view of the true segments of one demonstration set (see the module docstring)."""
    import math

    import torch

    from pgm.inference.gmeans import ad_corrected, ad_critical_value, anderson_darling, gmeans, kmeans
    from pgm.inference.probs import ProbS, project_graph_segments
    from pgm.promp import RBFBasis
    from pgm.segments import SegmentGraph
    from pgm.sim.demos import PROBS_SETTINGS, make_demos

    task = make_demos("tictactoe", seed=seed, columns=layout)
    basis, alpha = RBFBasis(PROBS_SETTINGS["n_basis"]), ProbS().gmeans_alpha
    Ws, labels = [], []
    for x, b, lab in zip(task.demos, task.true_boundaries, task.true_labels):
        W, _ = project_graph_segments(x, SegmentGraph(x.shape[0], b.tolist(), max_skip=0), basis, 1e-4, True)
        Ws.append(W)
        labels += lab
    W = torch.cat(Ws)
    row = {"layout": layout, "seed": seed, "critical": ad_critical_value(alpha), "gmeans_k": gmeans(W, alpha=alpha).k}
    for a, b in PAIRS:
        rows = torch.tensor([lab in (a, b) for lab in labels])
        X = W[rows]
        ca, cb = (W[torch.tensor([lab == n for lab in labels])].mean(0) for n in (a, b))
        spread = [float(((W[torch.tensor([lab == n for lab in labels])] - c) ** 2).sum(1).mean().sqrt())
                  for n, c in ((a, ca), (b, cb))]
        # G-means' split test on the pooled pair: children along the principal direction, 2-means,
        # Anderson-Darling of the projections on the line joining the children
        c = X.mean(0)
        ev, evec = torch.linalg.eigh((X - c).T @ (X - c) / X.shape[0])
        step = evec[:, -1] * math.sqrt(2 * float(ev[-1]) / math.pi)
        ch, _ = kmeans(X, torch.stack([c + step, c - step]))
        v = ch[0] - ch[1]
        ad = ad_corrected(anderson_darling((X @ v) / (v @ v)), X.shape[0])
        row[f"{a}/{b}"] = {"distance": float((ca - cb).norm()), "spread": spread, "ad": ad}
    return row


def candidate_coverage(seed: int) -> dict:
    """For the pipeline's layout at both sensor-noise levels: how many true transitions have a
    candidate of the task's rest heuristic within ±3 samples, and the largest (over the
    transitions) of the smallest smoothed speed (max over the DoFs) within ±3 samples."""
    from pgm.segments import _velocity, low_velocity
    from pgm.sim.demos import NOISE_STD, REST_HEURISTIC, SIDES_NOISE_STD, make_demos

    params = REST_HEURISTIC[1]
    row = {"seed": seed, "threshold": params["threshold"]}
    for key, noise in (("layout", SIDES_NOISE_STD), ("doubled", NOISE_STD)):
        task = make_demos("tictactoe", seed=seed, columns=LAYOUT, noise=noise)
        found = total = 0
        worst = 0.0
        for x, b in zip(task.demos, task.true_boundaries):
            c = low_velocity(x, dt=task.dt, **params)
            speed = _velocity(x, None, params["smooth"], task.dt)[1].abs().max(-1).values
            for t in b.tolist():
                found += bool(c.numel()) and int((c - t).abs().min()) <= 3
                total += 1
                worst = max(worst, float(speed[max(0, t - 3): t + 4].min()))
        row[key] = {"noise": noise, "found": found, "total": total, "worst_speed": worst}
    return row


def coverage_table(rows) -> str:
    lines = ["| seed | sensor noise (rad) | transitions with a rest candidate within ±3 samples | largest smallest speed near a transition (rad/s) |",
             "|---|---|---|---|"]
    for r in rows:
        for key in ("layout", "doubled"):
            c = r[key]
            lines.append(f"| {r['seed']} | {c['noise']:.2e} | {c['found']} / {c['total']} | {c['worst_speed']:.4f} |")
    thr = rows[0]["threshold"] if rows else float("nan")
    lines += ["", f"Rest threshold of the task's heuristic: {thr} rad/s (every DoF slower, 40 ms smoothing); speeds "
              "are the smoothed speed of the fastest DoF, minimised over ±3 samples around each true transition."]
    return "\n".join(lines) + "\n"


def statistics_table(stats) -> str:
    lines = ["| layout | seed | pick_near–pick_far: distance / spreads / A-D | place_left–place_right: distance / spreads / A-D | "
             "G-means K on the true segments |", "|---|---|---|---|---|"]
    for r in stats:
        cells = []
        for a, b in PAIRS:
            c = r[f"{a}/{b}"]
            mark = "split" if c["ad"] > r["critical"] else "merged"
            cells.append(f"{c['distance']:.2f} / {c['spread'][0]:.2f}, {c['spread'][1]:.2f} / {c['ad']:.2f} ({mark})")
        lines.append(f"| {r['layout']} | {r['seed']} | {cells[0]} | {cells[1]} | {r['gmeans_k']} |")
    crit = stats[0]["critical"] if stats else float("nan")
    lines += ["", f"Distances and spreads in ProbS's weight space (radians); A-D: the corrected Anderson-Darling "
              f"statistic of G-means' split test on the pooled pair, which splits above {crit:.3f} (significance of "
              "ProbS's G-means); 'spread' is each primitive's root mean squared distance to its centre."]
    return "\n".join(lines) + "\n"


def run_seed(seed: int, games: int, policy: dict, cleaning: dict, log) -> dict:
    from pgm.inference.pipeline import induce_grammar, language_equals, learn_library
    from pgm.sim.demos import TICTACTOE_TURNS, make_demos
    from pgm.sim.play import play_tictactoe, run_cleaning, turn_movement_grammar
    from pgm.sim.tasks import get, induction_task

    row = {"seed": seed}
    task = make_demos("tictactoe", seed=seed, columns=LAYOUT)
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
        mg = turn_movement_grammar(res.grammar, lib.library)  # GR 4.1 on the learned grammar and library
        ev = policy["evaluation"]
        play = play_tictactoe(mg, policy["policy"], games, seed=seed,
                              exact={k: ev[k] for k in ("win", "draw", "loss")}).to_dict()
        row.update(games=play["games"], counts=play["counts"], p_value=play["p_value"], exact_p_value=play["exact_p_value"],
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


def pooled_line(rows, evaluation) -> str:
    """One line: the games of every seed pooled (the same strategy everywhere) against the exact
    evaluation, by the exact multinomial test and the expected counts."""
    from pgm.sim.play import exact_outcome_test

    played = [r for r in rows if r.get("games")]
    c = {k: sum(int((r.get("counts") or {}).get(k, 0)) for r in played) for k in ("win", "draw", "loss", "unproducible")}
    n = c["win"] + c["draw"] + c["loss"]
    if not n:
        return "No game was completed."
    ex = {k: evaluation[k] for k in ("win", "draw", "loss")}
    p = exact_outcome_test(c, ex)
    expected = "/".join(f"{n * ex[k]:.1f}" for k in ("win", "draw", "loss"))
    stopped = f", {c['unproducible']} stopped (unproducible move)" if c["unproducible"] else ""
    return (f"All seeds pooled: {n} completed games{stopped}, W/D/L {c['win']}/{c['draw']}/{c['loss']} "
            f"(expected {expected}); exact multinomial test against the exact evaluation: p = {p:.3f} "
            f"({'consistent' if p >= 0.05 else 'NOT consistent'} at the 5 % level).")


def table(rows, policy_eval, board) -> str:
    lines = ["| seed | K (7 true) | boundary F1 (±3 samples) | sequences = truth up to names | language = 4 turns | "
             "games W/D/L | exact multinomial p vs exact evaluation | physical = logical board after every executed move | largest placement error (cm) | "
             "cleaning contacts | cleaning steps / plan |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        c = r.get("counts") or {}
        wdl = (f"{c.get('win', 0)}/{c.get('draw', 0)}/{c.get('loss', 0)}" + (f" (+{c['unproducible']} stopped: unproducible move)" if c.get("unproducible") else "")) if r.get("games") else f"not played: {r.get('play_error', '')}"
        err = f"{100 * r['max_placement_error_m']:.2f}" if r.get("games") else "–"
        p = f"{r['exact_p_value']:.2f}" if r.get("exact_p_value") is not None else "–"
        lines.append(f"| {r['seed']} | {r['n_primitives']} | {r['boundary_f1']:.3f} | {r['sequences_equal_truth']} | "
                     f"{r['language_is_four_turns']} | {wdl} | {p} | {r.get('boards_match', '–')} | {err} | "
                     f"{r['cleaning_contacts']} | {r['cleaning_steps']} / {r['cleaning_plan_steps']} |")
    e = policy_eval
    lines += ["", pooled_line(rows, e)]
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
    ap.add_argument("--games", type=int, default=20)
    ap.add_argument("--board", default="ox.xo.x..")
    ap.add_argument("--out", default="docs/pipeline-results.md")
    ap.add_argument("--rows-out", default=None, help="write this run's rows (JSON) instead of the page")
    ap.add_argument("--from-rows", default=None, help="comma-separated row files of earlier runs: write the page")
    ap.add_argument("--candidates", action="store_true", help="only the rest-candidate coverage section")
    args = ap.parse_args(argv)

    def log(msg):
        sys.stderr.write(f"[pipeline] {msg}\n")
        sys.stderr.flush()

    from pgm.cli.learn import learn_task
    from pgm.io import atomic_write_text
    from pgm.report import replace_section
    from pgm.sim.demos import COLUMNS

    if args.candidates:
        rows = [candidate_coverage(int(s)) for s in args.seeds.split(",")]
        replace_section(args.out, "pipeline-candidates", coverage_table(rows), title="Pipeline results")
        return 0
    if args.from_rows:
        docs = [json.loads(open(f).read()) for f in args.from_rows.split(",")]
        rows = sorted((r for d in docs for r in d["rows"]), key=lambda r: r["seed"])
        stats = sorted((r for d in docs for r in d["stats"]), key=lambda r: (r["layout"], r["seed"]))
        evaluation = docs[0]["evaluation"]
    else:
        seeds = [int(s) for s in args.seeds.split(",")]
        stats = [split_statistics(layout, s) for layout in COLUMNS for s in seeds]
        log("split statistics done")
        ttt, _ = learn_task("tictactoe", iterations=60, trials=2, seed=0)
        cl, _ = learn_task("cleaning", iterations=10, samples=4, trials=1, seed=0)
        cleaning = {"plans": cl["plans"], "board": args.board}
        rows = [run_seed(s, args.games, ttt, cleaning, log) for s in seeds]
        evaluation = ttt["evaluation"]
        if args.rows_out:
            atomic_write_text(args.rows_out, json.dumps({"rows": rows, "stats": stats, "evaluation": evaluation}, default=str))
            return 0
    replace_section(args.out, "pipeline-statistics", statistics_table(stats), title="Pipeline results")
    replace_section(args.out, "pipeline-seeds", table(rows, evaluation, args.board), title="Pipeline results")
    print(json.dumps({"rows": rows}, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
