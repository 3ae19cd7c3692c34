"""The stages of ``pgm demo``: the pipeline on built-in simulated demonstrations.

Each stage writes the real files of the command line into ``report/files/`` and the next stage
reads them back (never an object in memory):

1. demonstrations: ``pgm sim demos`` → ``demos.npz`` (tic-tac-toe turns on the Panda);
2. segmentation: ``pgm segment --out-library --out-sequences`` → ``library.json``, ``sequences.txt``;
3. induction: ``pgm induce --data --library --out-grammar`` → ``grammar.txt``;
4. attributes: ``pgm produce``-style turns of the learned grammar and library, one per field;
5. strategies: ``pgm learn --out-policy`` → ``policy-tictactoe.json``, ``policy-cleaning.json``;
6. execution: ``pgm sim play`` (games in pybullet, the cleaning plan on the two Pandas) with
   rendered frames.

The work is the library's (:mod:`pgm.inference.pipeline`, :mod:`pgm.sim.play`); these functions
only pass files along.
"""

from __future__ import annotations

#: the cleaning board executed (--quick: a board of the <= QUICK_MARKERS sub-grammar)
BOARD, QUICK_BOARD, QUICK_MARKERS = "ox.xo.x..", "ox.xo....", 4
SEEDS_NOTE = "primitive names: majority vote of the true labels over each learned primitive's segments"


def stage_demos(ctx) -> dict:
    """Simulated tic-tac-toe demonstrations with ground truth → ``files/demos.npz``."""
    from pgm.sim.demos import make_demos
    from pgm.sim.tasks import save_task_npz

    task = make_demos("tictactoe", seed=ctx.seed, n=8 if ctx.quick else None, columns="sides")
    save_task_npz(task, ctx.path("files/demos.npz"))
    lengths = [int(x.shape[0]) for x in task.demos]
    return {"demonstrations": len(task.demos), "distinct turns demonstrated": len({tuple(l) for l in task.true_labels}),
            "true primitives": len({n for l in task.true_labels for n in l}),
            "mean duration (s)": round(sum(lengths) / len(lengths) * task.dt, 2), "DoFs (7 arm + 2 fingers)": 9,
            "reads": [], "writes": ["files/demos.npz"]}


def stage_segment(ctx) -> dict:
    """ProbS on the file's demonstrations → ``files/library.json`` + ``files/sequences.txt``."""
    from pgm.inference.pipeline import learn_library, write_library_files
    from pgm.sim.tasks import load_data_task

    from ..plots import plot_segmentation

    _, _, task = load_data_task(ctx.path("files/demos.npz"), find_candidates=True)
    res = learn_library(task, seed=ctx.seed)
    write_library_files(res.segmentation, res.library.names, res.dof_sets, ctx.path("files/library.json"),
                        ctx.path("files/sequences.txt"), header=f"primitive names by {res.naming}", library=res.library)
    plot_segmentation(task.demos, res.segmentation, ctx.path("segmentation-tictactoe.png"),
                      dof_names=task.dof_names, title="ProbS on the simulated tic-tac-toe turns")
    f = res.figures
    return {"primitives K (learned / true)": f"{f['n_primitives']} / {f['n_true_primitives']}",
            "boundary F1 (tolerance ±3 samples)": round(f["boundary_f1"], 3), "ARI of per-sample labels": round(f["ari"], 3),
            "sequences equal the truth up to names": f["sequences_equal_truth"],
            "candidates per demonstration": round(f["mean_candidates"], 2), "ProbS iterations": f["iterations"],
            "primitive names": ", ".join(res.library.names), "naming": res.naming,
            "reads": ["files/demos.npz"], "writes": ["files/library.json", "files/sequences.txt"]}


def stage_induce(ctx) -> dict:
    """Induction on the read-back sequences with the library's connectivity → ``files/grammar.txt``."""
    from pgm.inference.pipeline import induce_grammar, language_equals, read_library_files
    from pgm.io import save_grammar
    from pgm.sim.demos import TICTACTOE_TURNS
    from pgm.sim.tasks import get, induction_task

    lib, dofs, seqs = read_library_files(ctx.path("files/library.json"), ctx.path("files/sequences.txt"))
    st = dict(get("tictactoe", "induction").settings)
    task = induction_task(seqs, name="tictactoe", weights=st["weights"], steps=150 if ctx.quick else st["steps"],
                          **{k: st[k] for k in ("eta_rules", "eta_productions", "eta_length")})
    task.chains = 2 if ctx.quick else st["chains"]
    result, pc = induce_grammar(task, lib, dofs, seed=ctx.seed)
    save_grammar(ctx.path("files/grammar.txt"), result.grammar)
    four = [t for t, _ in TICTACTOE_TURNS]
    return {"sequences read back": len(seqs), "distinct sequences": len(set(seqs)),
            "language = the four demonstrated turns of GR 4.6": language_equals(result.grammar, four),
            "language = the learned sequences": language_equals(result.grammar, set(seqs)),
            "log posterior (nats)": round(result.log_posterior, 3), "MH steps x chains": f"{task.steps} x {task.chains}",
            "grammar": result.grammar.pretty(),
            "reads": ["files/library.json", "files/sequences.txt"], "writes": ["files/grammar.txt"]}


def stage_attributes(ctx) -> dict:
    """Turns produced by the attributed learned grammar: which fields can the robot reach?"""
    from pgm.inference.pipeline import read_library_files
    from pgm.io import load_grammar
    from pgm.sim.play import turn_movement_grammar
    from pgm.sim.placement import produce_turn

    lib, _, _ = read_library_files(ctx.path("files/library.json"))
    mg = turn_movement_grammar(load_grammar(ctx.path("files/grammar.txt")), lib)
    ok, jumps = [], []
    for field in range(9):
        prod, _ = produce_turn(field, "near", grammar=mg, seed=ctx.seed)
        if not prod.producible:
            prod, _ = produce_turn(field, "far", grammar=mg, seed=ctx.seed)
        ok.append(prod.producible)
        jumps.append(prod.max_jump if prod.producible else 0.0)
    return {"fields with a producible turn (of 9)": sum(ok), "unproducible fields": [f for f in range(9) if not ok[f]],
            "largest jump between produced primitives (rad)": round(max(jumps), 5),
            "reads": ["files/library.json", "files/grammar.txt"], "writes": []}


def stage_learn(ctx) -> dict:
    """NPG strategies for tic-tac-toe and cleaning → the policy files."""
    from pgm.io import save_policy

    from .learn import learn_task

    t, _ = learn_task("tictactoe", iterations=20 if ctx.quick else 150, samples=50 if ctx.quick else 100,
                      trials=1 if ctx.quick else 10, seed=ctx.seed)
    save_policy(ctx.path("files/policy-tictactoe.json"), t)
    if ctx.quick:  # the sub-grammar of boards with <= 4 markers, evaluated on every such legal board
        from pgm.inference.tasks import learn
        from pgm.sim.tasks import make_cleaning_task

        c, _ = learn(make_cleaning_task(ctx.seed, markers=(2, 3, 4), max_markers=QUICK_MARKERS), iterations=3,
                     samples=4, trials=1, seed=ctx.seed)
    else:
        c, _ = learn_task("cleaning", iterations=15, samples=4, trials=1, seed=ctx.seed)
    save_policy(ctx.path("files/policy-cleaning.json"), c)
    e, ev = t["evaluation"], c["evaluation"]
    return {"tic-tac-toe exact expected return (learned / expectimax)": [round(e["expected_return"], 4), round(e["expectimax"], 4)],
            "tic-tac-toe exact win / draw / loss": [round(e["win"], 4), round(e["draw"], 4), round(e["loss"], 4)],
            "cleaning boards with collision-free minimum-step plans": f"{ev['minimum_steps']} / {ev['boards']}",
            "cleaning curriculum (markers per board)": f"2 to {QUICK_MARKERS} (--quick)" if ctx.quick else "2 to 9",
            "reads": [], "writes": ["files/policy-tictactoe.json", "files/policy-cleaning.json"]}


def stage_play(ctx) -> dict:
    """The strategies executed in pybullet from the files, with rendered frames."""
    from pgm.sim.play import cleaning_from_files, tictactoe_from_files

    files = ctx.path("files")
    games = 1 if ctx.quick else 3
    g = tictactoe_from_files(files / "grammar.txt", files / "library.json", files / "policy-tictactoe.json",
                             games=games, seed=ctx.seed, record=ctx.path("frames/tictactoe"))
    board = QUICK_BOARD if ctx.quick else BOARD
    c = cleaning_from_files(files / "policy-cleaning.json", board, record=ctx.path("frames/cleaning"),
                            frames_every=150 if ctx.quick else 40)
    from pathlib import Path

    shown = (g["frame_files"][:: max(1, len(g["frame_files"]) // 4)][:4] + c["frames"][:: max(1, len(c["frames"]) // 4)][:4])
    ctx.figures += [Path(f).resolve().relative_to(ctx.out.resolve()).as_posix() for f in shown]
    k = g["counts"]
    return {"games played": g["games"], "wins / draws / losses": f"{k['win']} / {k['draw']} / {k['loss']}",
            "games stopped at a move the turn grammar cannot produce": k["unproducible"],
            "chi-square p of W/D/L against the exact evaluation": None if g["p_value"] is None else round(g["p_value"], 3),
            "physical board = logical board after every move": g["boards_match"],
            "largest stone distance from its field centre (cm)": round(100 * g["max_placement_error_m"], 2),
            f"cleaning {board}: steps executed / in the plan": f"{c['steps']} / {c['plan_steps']}",
            "cleaning: arm-arm contact points": c["contacts"],
            "cleaning: smallest arm-arm distance (m)": None if c["min_distance_m"] is None else round(c["min_distance_m"], 3),
            "cleaning: every marker in its arm's basket": c["all_in_basket"],
            "reads": ["files/grammar.txt", "files/library.json", "files/policy-tictactoe.json", "files/policy-cleaning.json"],
            "writes": [], "frames": len(g["frame_files"]) + len(c["frames"])}
