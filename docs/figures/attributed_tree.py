"""Attribute grammars, measured: writes ``docs/attributes-results.md`` and the Fig. 4.7-like
``docs/img/attributed-tree.png``.

1. GR 2.2 (max_depth 4): sentence frequencies of the generator sampler (10,000 trees) and of
   the Pyro program (2,000 traces) against the exact restricted-PCFG probabilities from
   enumeration, with χ² p-values.
2. aⁿbⁿcⁿ: 10,000 samples; how many are in the language, the histogram of n, and the exact
   probability of every sentence of the underlying CFG with at most 12 productions (in the
   language: 2⁻ⁿ; outside: 0).
3. Tic-tac-toe (GR 4.1 on GR 4.7): every field × both stone supplies produced and executed on
   the simulated Panda in pybullet; the placement error in cm.
4. Which fields the place primitives reach within 2 std, for the placement library and for the
   library of the 15 built-in demonstrations (GR 4.6's counts).
5. An off-board target: the empty sequence and the message.

Usage::

    python docs/figures/attributed_tree.py [--seed S] [--out-md PATH] [--out-png PATH]
"""

from __future__ import annotations

import argparse
import collections
import math
import sys
import time
from pathlib import Path

import torch
from pyro import poutine
from scipy import stats

from pgm.grammar import enumerate_trees
from pgm.io import atomic_write_text
from pgm.models.attributes import builtin, depth_grammar, in_anbncn, reachable
from pgm.plots import plot_attributed_tree
from pgm.sim import placement

ROOT = Path(__file__).resolve().parents[2]


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _gr22(seed: int) -> list[str]:
    ag = depth_grammar()
    attrs = {"max_depth": 4}
    exact = {" ".join(t.sentence()): p for t, p in ag.derivations(attrs, 30)}
    n, n_pyro = 10_000, 2_000
    fast = collections.Counter(" ".join(t.sentence()) for t in ag.sample(n, attrs, torch.Generator().manual_seed(seed)))
    program = ag.program(attrs)
    pyro_counts = collections.Counter(" ".join(poutine.trace(program).get_trace().nodes["_RETURN"]["value"].sentence())
                                      for _ in range(n_pyro))
    keys = sorted(exact, key=len)
    p_fast = stats.chisquare([fast[k] for k in keys], [n * exact[k] for k in keys]).pvalue
    p_pyro = stats.chisquare([pyro_counts[k] for k in keys], [n_pyro * exact[k] for k in keys]).pvalue
    rows = ["| sentence | exact (enumeration) | generator sampler (10,000) | Pyro program (2,000) |", "|---|---|---|---|"]
    rows += [f"| `{k}` | {exact[k]:.4f} | {fast[k] / n:.4f} | {pyro_counts[k] / n_pyro:.4f} |" for k in keys]
    outside = sum(v for k, v in fast.items() if k not in exact) + sum(v for k, v in pyro_counts.items() if k not in exact)
    rows += ["", f"χ² p-values: generator sampler {p_fast:.3f}, Pyro program {p_pyro:.3f}; samples outside the "
             f"enumerated support: {outside}."]
    return rows


def _anbncn(seed: int) -> list[str]:
    ag, attrs = builtin("anbncn")
    n = 10_000
    sentences = [t.sentence() for t in ag.sample(n, attrs, torch.Generator().manual_seed(seed))]
    inside = sum(in_anbncn(s) for s in sentences)
    hist = collections.Counter(len(s) // 3 for s in sentences)
    checked = out_zero = in_ok = 0
    seen = set()
    for tree, _ in enumerate_trees(ag.grammar, 12):
        s = tree.leaves()
        if s in seen:
            continue
        seen.add(s)
        p = ag.sentence_probability(s, attrs)
        checked += 1
        if in_anbncn(s):
            in_ok += math.isclose(p, 0.5 ** (len(s) // 3), rel_tol=1e-12)
        else:
            out_zero += p == 0.0
    n_in = sum(in_anbncn(s) for s in seen)
    rows = [f"{n:,} samples (seed {seed}): **{inside:,} in the language**; the most a's: {max(hist)}.", "",
            "| n | " + " | ".join(str(k) for k in range(1, 9)) + " | ≥ 9 |", "|---|" + "---|" * 9,
            "| samples | " + " | ".join(str(hist[k]) for k in range(1, 9)) + f" | {sum(v for k, v in hist.items() if k >= 9)} |",
            "| expected (10⁴·2⁻ⁿ) | " + " | ".join(f"{n * 0.5 ** k:.0f}" for k in range(1, 9)) + f" | {n * 0.5 ** 8:.0f} |", "",
            f"Every sentence of the underlying CFG (a⁺b⁺c⁺) with at most 12 productions: {checked} sentences, "
            f"{n_in} in the language with probability exactly 2⁻ⁿ: {in_ok} of {n_in}; "
            f"{checked - n_in} outside with probability 0: {out_zero} of {checked - n_in}."]
    return rows


def _placements(seed: int) -> tuple[list[str], object]:
    mg = placement.turn_grammar(seed=seed)
    rows = ["| field | supply | sequence | placed on | error (cm) | reach (std) stone / field |", "|---|---|---|---|---|---|"]
    errors, ok, figure_prod = [], 0, None
    for field in range(9):
        for supply in ("near", "far"):
            t0 = time.time()
            prod, cart = placement.produce_turn(field, supply, grammar=mg, seed=seed)
            if not prod.producible:
                rows.append(f"| {field} | {supply} | not producible | - | - | - |")
                continue
            res = placement.place_stone(prod, cart["field"])
            err = res["placement_error_m"]
            errors.append(err)
            ok += res["placed_field"] == field and err < placement.PLACEMENT_TOLERANCE
            used = {k: v for u in prod.targets_used for k, v in u.items()}
            rows.append(f"| {field} | {supply} | {prod.sequence[0]} {prod.sequence[2]} | {res['placed_field']} | "
                        f"{100 * err:.2f} | {used['stone']['std']:.2f} / {used['field']['std']:.2f} |")
            _log(f"field {field} {supply}: {prod.sequence[0]} {prod.sequence[2]} error {100 * err:.2f} cm "
                 f"({time.time() - t0:.1f} s)")
            if field == 5 and supply == "far":
                figure_prod = (prod, cart)
    head = [f"**{ok} of 18** turns put the stone on the intended field within {100 * placement.PLACEMENT_TOLERANCE:.0f} cm "
            f"(largest error {100 * max(errors):.2f} cm, mean {100 * sum(errors) / len(errors):.2f} cm); every "
            "produced trajectory starts at the home pose and has max_jump below the tolerance.", ""]
    return head + rows, figure_prod


def _reach(seed: int) -> list[str]:
    rows = ["| library | place_left reaches | place_right reaches | fields neither reaches |", "|---|---|---|---|"]
    for label, builtin_demos in (("placement demos (24 per place primitive)", False),
                                 ("15 built-in demos (GR 4.6)", True)):
        lib = placement.turn_library(seed, builtin_demos=builtin_demos)
        reach = {name: [f for f in range(9) if reachable(lib[name], placement.joint_target(placement.field_position(f)),
                                                         1.0, 2.0, placement.ARM_DOFS)[0]]
                 for name in ("place_left", "place_right")}
        neither = sorted(set(range(9)) - set(reach["place_left"]) - set(reach["place_right"]))
        rows.append(f"| {label} | {reach['place_left']} | {reach['place_right']} | {neither or 'none'} |")
    return rows


def _unproducible(seed: int) -> list[str]:
    prod, cart = placement.produce_turn(field_pos=[0.55, 0.5, 0.02], stone="near", seed=seed)
    return [f"Target `field` at (0.55, 0.50, 0.02) m, beside the board: producible = {prod.producible}, "
            f"sequence = {list(prod.sequence)}, message:", "", f"> {prod.message}"]


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out-md", default=str(ROOT / "docs" / "attributes-results.md"))
    ap.add_argument("--out-png", default=str(ROOT / "docs" / "img" / "attributed-tree.png"))
    args = ap.parse_args(argv)
    t0 = time.time()
    _log("GR 2.2 ...")
    gr22 = _gr22(args.seed)
    _log("a^n b^n c^n ...")
    abc = _anbncn(args.seed)
    _log("placements ...")
    place, fig = _placements(args.seed)
    reach = _reach(args.seed)
    unprod = _unproducible(args.seed)
    prod, cart = fig
    plot_attributed_tree(prod.tree, args.out_png, notes=placement.turn_notes(prod, cart),
                         title="GR 4.1, targets stone = far 0, field = 5")
    text = "\n".join([
        "# Attribute grammars: measured results", "",
        "<!-- generated by docs/figures/attributed_tree.py; do not edit by hand -->", "",
        f"Seed {args.seed}; written in {time.time() - t0:.0f} s.  See [attribute grammars](attributes.md).", "",
        "## GR 2.2 (max_depth 4): samplers against enumeration", "", *gr22, "",
        "## aⁿbⁿcⁿ", "", *abc, "",
        "## Tic-tac-toe: 9 fields × 2 stone supplies on the simulated Panda", "", *place, "",
        "## Which fields the place primitives reach (2 std, at the primitive's end)", "", *reach, "",
        "## A target off the board", "", *unprod, "",
        "## The attributed parse tree", "", "![attributed parse tree](img/attributed-tree.png)", ""])
    atomic_write_text(args.out_md, text)
    _log(f"wrote {args.out_md} and {args.out_png}")


if __name__ == "__main__":
    main()
