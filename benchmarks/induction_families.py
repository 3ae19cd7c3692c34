"""Grammar-induction search quality on corpora with known compact grammars (issue 15).

For every family of :mod:`pgm.corpora`, every prior and every seed, runs today's default
(``pgm induce --data``: the thesis chain, 400 MH steps from the least-general grammar), the
data-driven search (``--method search``) and Monte Carlo tree search (``--method mcts``, given
the wall time the data-driven search took on the same case), and measures the gap between the
reported grammar's log posterior and the best one known for that family and prior (the compact
reference grammar or anything any method found), the wall time of each run (same process, same
machine) and the held-out log-likelihood of the family's held-out sequences.  Writes the
generated page docs/induction-search.md, the posterior-trace figures
docs/img/induction-<family>.png and the held-out figure docs/img/induction-held-out.png.

    python benchmarks/induction_families.py --json [--quick] [--seeds N] [--families F,..] [--priors P,..] [--page PATH]
        [--img DIR] [--rows F] [--from-rows F [--rerun-search | --rerun-mcts]] [--first-seed K]
        [--merge-rows F,G --rows OUT]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import time
from pathlib import Path

import _common  # noqa: F401  (puts the checkout on sys.path)


METHODS = ("mh", "search", "mcts")
LABELS = {"mh": "thesis chain (mh)", "search": "data-driven search", "mcts": "MCTS, equal time"}


def _run(method, family, prior, seed, steps, time_limit=None):
    from pgm.connectivity import UNRESTRICTED
    from pgm.inference.tasks import held_out_scores, induce
    from pgm.sim.tasks import induction_task

    try:                      # every run cold: no inside-outside fits shared from earlier runs in the process
        from pgm.inference.induction import clear_shared_fits
    except ImportError:       # a library without shared fits
        def clear_shared_fits():
            return None
    clear_shared_fits()
    task = induction_task(family.sequences)
    t0, c0 = time.perf_counter(), time.process_time()
    res, _ = induce(task, UNRESTRICTED, prior=prior, method=method, seed=seed, steps=steps, time_limit=time_limit)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    ho = held_out_scores(res.grammar, family.held_out)["held_out_log_likelihood"] if family.held_out else None
    return res, {"method": method, "family": family.name, "prior": prior, "seed": seed, "wall_s": wall, "cpu_s": cpu,
                 "log_posterior": res.log_posterior, "map_log_posterior": res.map.log_posterior,
                 "accepted": res.accepted, "held_out": ho, "grammar": res.grammar.to_text(), "cold": True}


def _cpu(r):
    """A run's CPU seconds (one thread; rows of older runs have only wall time)."""
    return r.get("cpu_s", r["wall_s"])


def _fmt(x, nd=1):
    return "–" if x is None else f"{x:.{nd}f}"


def _sel(rows, method, prior=None, family=None):
    return [r for r in rows if r["method"] == method and (prior is None or r["prior"] == prior)
            and (family is None or r["family"] == family)]


def _held_out_cell(values, n):
    v = [x for x in values if x is not None]
    return f"{_fmt(statistics.median(v))} ({len(v)}/{n} produce it)" if v else f"– (0/{n})"


def _head_to_head(rows) -> str:
    """How often MCTS reported a grammar more than 1 nat better / worse than the data-driven search's
    on the same family, prior and seed."""
    search = {(r["family"], r["prior"], r["seed"]): r["log_posterior"] for r in _sel(rows, "search")}
    diffs = [r["log_posterior"] - search[k] for r in _sel(rows, "mcts")
             if (k := (r["family"], r["prior"], r["seed"])) in search]
    if not diffs:
        return ""
    better = [f"{r['family']}/{r['prior']}/seed {r['seed']}" for r in _sel(rows, "mcts")
              if r["log_posterior"] - search.get((r["family"], r["prior"], r["seed"]), math.inf) > 1.0]
    return (f"Case by case, MCTS reported a grammar more than 1 nat better than the data-driven search's in "
            f"{len(better)} of {len(diffs)} cases ({', '.join(better) or 'none'}) and more than 1 nat worse "
            f"in {sum(d < -1.0 for d in diffs)}.")


def _verdict(rows, best, priors, timing=None) -> str:
    """The issue's target, checked for the default method: within 1 nat of the best known on at least
    90 % of the cases (overall and per prior), in no more wall time than the thesis chain."""
    rs = _sel(rows, "search")
    if not rs:
        return ""
    within = sum(best[(r["family"], r["prior"])] - r["log_posterior"] <= 1.0 for r in rs)
    per = {p: [best[(r["family"], r["prior"])] - r["log_posterior"] <= 1.0 for r in _sel(rows, "search", p)]
           for p in priors}
    low = [p for p, v in per.items() if v and sum(v) < 0.9 * len(v)]
    mh = {(r["family"], r["prior"], r["seed"]): _cpu(r) for r in _sel(rows, "mh")}
    ratio = [_cpu(r) / mh[k] for r in rs if (k := (r["family"], r["prior"], r["seed"])) in mh]
    where = "median"
    if timing:                    # back-to-back runs in one process beat rows from different runs
        ratio = [c["search_s"] / c["mh_s"] for c in timing["cases"]]
        total = sum(c["search_s"] for c in timing["cases"]) / sum(c["mh_s"] for c in timing["cases"])
        where = (f"median over seed 0 of {len(ratio)} family × prior cases run back to back with the chain in one "
                 f"process ([below](#same-run-wall-times)); {total:.2f}× summed over them")
    slower = sum(x > 1.0 for x in ratio)
    met = within >= 0.9 * len(rs) and not low and ratio and statistics.median(ratio) <= 1.0
    return (f"**The default** (`pgm induce --data`, the data-driven search) is within 1 nat of the best known "
            f"posterior in {within} of {len(rs)} family × prior × seed cases ({100 * within / len(rs):.0f} %); "
            + (f"below 90 % under {', '.join(low)}; " if low else "at least 90 % under every prior; ")
            + (f"its CPU time is {statistics.median(ratio):.2f}× the thesis chain's ({where}; longer in {slower} "
               f"of {len(ratio)} cases). " if ratio else "")
            + ("The issue's target (≥ 90 % within 1 nat, no more time than the chain) is met."
               if met else "The issue's target (≥ 90 % within 1 nat, no more time than the chain) is not met."))


def _cost_note(rows, best, priors) -> str:
    """Where the search costs more CPU than the chain: per prior, the median CPU ratio and the
    chain's median gap there (the chain is cheap where it stalls far below the optimum)."""
    parts = []
    for p in priors:
        mh = {(r["family"], r["seed"]): r for r in _sel(rows, "mh", p)}
        pairs = [(_cpu(r) / _cpu(mh[k]), best[(r["family"], p)] - mh[k]["log_posterior"])
                 for r in _sel(rows, "search", p) if (k := (r["family"], r["seed"])) in mh]
        if pairs:
            parts.append(f"{p} {statistics.median(x for x, _ in pairs):.2f}× (chain's median gap "
                         f"{statistics.median(g for _, g in pairs):.1f} nats)")
    if not parts:
        return ""
    return ("Search CPU time / chain's, median per prior: " + "; ".join(parts) + ". Where the search costs more, "
            "the chain is cheap because it stalls: under the MDL priors most of its proposals repeat grammars it "
            "has already scored and rejected, so it fits few distinct grammars and ends far below the optimum, "
            "while the search scores every compound rewrite of its beam, most of them in its first three rounds "
            "(the flat starting grammar has the most rewrites). A narrower beam (width 2) fits fewer grammars but, "
            "tried on seed 0, misses the optional family under both MDL priors; fewer chunk candidates per "
            "grammar (20 instead of 40) saved no CPU time there.")


def _timing_section(timing) -> list:
    if not timing:
        return []
    lines = ["## Same-run wall times", "",
             f"The thesis chain (`--method mh`, 400 steps) and the default search on seed 0, cold, one after the "
             f"other in one process (load average {timing['load_start']} at the start, {timing['load_end']} at "
             f"the end; 2 cores shared with other work): the ratio is the comparison to read, the seconds "
             f"depend on the load.  Both use the chain's default scorer (`IncrementalScorer`, the same scores as "
             f"`GrammarScorer`, with which the search rows above were run).", "", "| family | prior | thesis chain (s) | search (s) | search / chain |",
             "|---|---|---|---|---|"]
    for c in timing["cases"]:
        lines.append(f"| {c['family']} | {c['prior']} | {c['mh_s']:.1f} | {c['search_s']:.1f} | "
                     f"{c['search_s'] / c['mh_s']:.2f} |")
    return lines + [""]


def _page(rows, best, refs, args, load, timing=None) -> str:
    from pgm.models.grammar_prior import PRIOR_NAMES

    priors = [p for p in PRIOR_NAMES if any(r["prior"] == p for r in rows)]
    lines = ["# Induction search on corpora with known compact grammars (generated)", "",
             "<!-- generated by benchmarks/induction_families.py; do not edit by hand -->", "",
             f"Generated by `python benchmarks/induction_families.py` ({args.seeds} seeds per family and prior; "
             f"load average at the start of the run(s) {load}, 2 cores shared with other work; each case's methods run "
             "back to back in one process, one thread, and are compared by CPU time, which the load disturbs less "
             "than wall time). **thesis chain**: `pgm induce --data F.txt --method mh`, the thesis' MH chain (400 steps "
             "from the least-general grammar, T 0.3 → 0.02, Occam window 1 nat; the default before the search). "
             "**data-driven search**: the default of `pgm induce --data F.txt` (`--method search`: compound "
             "rewrites, beam width 3, patience 3 rounds, then 60 MH polish steps; "
             "[induction.md](induction.md#the-data-driven-search)). "
             "**MCTS, equal time**: `--method mcts --time-limit S` with S the wall time the data-driven search "
             "took on the same family, prior and seed (Monte Carlo tree search over the same rewrites; "
             "[below](#monte-carlo-tree-search)). The gap is the best known log posterior for the family and "
             "prior (the reference grammar or anything any method found, here or in the earlier runs whose rows "
             "this page reuses) minus the reported grammar's; "
             "*within 1 nat* counts corpus × seed cases with gap ≤ 1.", ""]
    from pgm.corpora import FAMILY_NAMES

    warm = sorted({r["method"] for r in rows if not r.get("cold")})
    if warm:
        lines += [f"The {' and '.join(warm)} rows were measured before the benchmark cleared the inside-outside fits "
                  "that the scorers of one corpus share within a process: a run could reuse fits of the runs before "
                  "it (earlier methods and seeds of the same case), so their wall times are not cold"
                  + (" and the MCTS time limits taken from them are, if anything, short." if "search" in warm
                     else "; the other rows were run cold (one run at a time in each process)."), ""]
    missing = [f"{f}/{p}" for f in FAMILY_NAMES for p in PRIOR_NAMES if (f, p) not in best]
    if missing:
        lines += [f"Not run in this generation: {', '.join(missing)}.", ""]
    lines += [
             "| prior | method | within 1 nat | median / max gap (nats) | CPU time / thesis chain's (median, same case"
             + ("; –: these rows come from different runs, see [same-run wall times](#same-run-wall-times)"
                if timing else "") + ") |",
             "|---|---|---|---|---|"]
    for p in priors + ["all"]:
        for m in METHODS:
            rs = _sel(rows, m, None if p == "all" else p)
            if not rs:
                continue
            gaps = [best[(r["family"], r["prior"])] - r["log_posterior"] for r in rs]
            within = sum(g <= 1.0 for g in gaps)
            ratio = [_cpu(a) / _cpu(b) for a, b in zip(rs, _sel(rows, "mh", None if p == "all" else p))]
            lines.append(f"| {p} | {LABELS[m]} | {within}/{len(gaps)} ({100 * within / len(gaps):.0f} %) | "
                         f"{_fmt(statistics.median(gaps))} / {_fmt(max(gaps))} | "
                         f"{'–' if timing and m != 'mh' else _fmt(statistics.median(ratio), 2)} |")
    lines += ["", _verdict(rows, best, priors, timing), "", _cost_note(rows, best, priors)]
    lines += ["", "Per family and prior: the reference grammar's log posterior, the best known, and each "
              "method's median gap.", "", "| family | prior | reference | best known | gap mh | gap search | "
              "gap mcts |", "|---|---|---|---|---|---|---|"]
    for (fam, p), b in best.items():
        gaps = [_fmt(statistics.median([b - r["log_posterior"] for r in _sel(rows, m, p, fam)]))
                if _sel(rows, m, p, fam) else "–" for m in METHODS]
        lines.append(f"| {fam} | {p} | {_fmt(refs[(fam, p)])} | {_fmt(b)} | {' | '.join(gaps)} |")
    lines += ["", "## Generalisation", "",
              "Held-out log-likelihood Σ log P(s | G) of the family's held-out sequences (one more repetition "
              "than any demonstration, an unseen combination of choices), median over seeds of the grammars "
              "that produce them; – : probability 0 in every seed, the grammar does not generalise. "
              "`pgm induce --held-out F.txt` reports the same figure.", "",
              "| family | prior | mh | search | mcts | reference |", "|---|---|---|---|---|---|"]
    for (fam, p) in best:
        if refs.get((fam, "held_out")) is None:
            continue
        cells = [_held_out_cell([r["held_out"] for r in _sel(rows, m, p, fam)], len(_sel(rows, m, p, fam)))
                 for m in METHODS]
        lines.append(f"| {fam} | {p} | {' | '.join(cells)} | {_fmt(refs[(fam, 'held_out')])} |")
    lines += ["", "![held-out log-likelihood per family, prior and method](img/induction-held-out.png)", "",
              "## Posterior traces", "",
              "The thesis chain (seed 0, Grammar Poisson prior, the thesis' setting) on each family: its accepted "
              "grammars' normalised posteriors under all four priors and their likelihood, one figure per family "
              "(as Fig. 4.6 / 4.9):", ""]
    for fam in dict.fromkeys(r["family"] for r in rows):
        lines.append(f"![posterior traces, {fam}](img/induction-{fam}.png)")
    lines += [""] + _timing_section(timing)
    lines += ["## Monte Carlo tree search", "",
              "`--method mcts` (`pgm.inference.mcts.MCTSearch`) is the search the thesis names as future work: "
              "UCT over the same compound rewrites, each expansion scoring every move of a node, a short random "
              "rollout from the best new child, the best grammar seen reported (through the Occam window). "
              "Given the data-driven search's time on each case, the rows above compare the two. "
              + _head_to_head(rows) + " "
              "The acceptance rate of the thesis chain (why it accepts far fewer than the thesis' 324 of 400 "
              "proposals, and where proposals are rejected per operator) is measured in "
              "[induction.md](induction.md#the-acceptance-rate).", "",
              "```python", "from pgm.corpora import induction_families", "from pgm.inference import MCTSearch",
              "from pgm.models import MDLPrior", "",
              'fam = induction_families()["repeat"]            # s (a b)^k e, k = 1..4',
              "res = MCTSearch(MDLPrior(), iterations=4, progress_bar=False).fit(fam.sequences, seed=0)",
              "print(res.grammar.pretty())                     # the recursion: A_B_REPEAT -> a b A_B_REPEAT | a b",
              "print(res.map.log_posterior, res.initial.log_posterior)", "```", "",
              "From the command line: `pgm induce --data F.txt --method mcts --steps N` (tree iterations, "
              "default 30) or `--time-limit SECONDS` (alone: no iteration bound; with both, whichever ends "
              "first); a seed repeats an iteration-bounded search exactly. Tests: `tests/inference/test_mcts.py` "
              "(finds the recursive reference of the repeat family under the MDL prior with seed 0; the best "
              "grammar is never below the start, a hypothesis property; bad settings are errors).", ""]
    return "\n".join(lines)


def _plot_held_out(rows, refs, families, priors, path) -> None:
    """Grouped bars: per family with held-out sequences and prior, each method's median held-out
    log-likelihood (crosses at the axis floor: no seed's grammar produces them) and the reference's."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pgm.io import atomic_write_figure

    fams = [f.name for f in families if refs.get((f.name, "held_out")) is not None]
    if not fams:
        return
    fig, axes = plt.subplots(1, len(fams), figsize=(3.2 * len(fams), 3.4), sharey=True, squeeze=False)
    vals = [r["held_out"] for r in rows if r["held_out"] is not None] + [refs[(f, "held_out")] for f in fams]
    floor = min(vals) * 1.25 if vals else -1.0
    colours = {"mh": "tab:gray", "search": "tab:blue", "mcts": "tab:orange"}
    for ax, fam in zip(axes[0], fams):
        for i, p in enumerate(priors):
            for j, m in enumerate(METHODS):
                v = [r["held_out"] for r in _sel(rows, m, p, fam) if r["held_out"] is not None]
                x = i + (j - 1) * 0.27
                if v:
                    ax.bar(x, statistics.median(v), width=0.25, color=colours[m], label=m if i == 0 else None)
                else:
                    ax.plot([x], [floor], marker="x", color=colours[m], ms=7, label=m if i == 0 else None)
        ax.axhline(refs[(fam, "held_out")], color="k", ls="--", lw=1, label="reference")
        ax.set_xticks(range(len(priors)), [p.replace("-", "-\n", 1) for p in priors], fontsize=7)
        ax.set_title(fam, fontsize=9)
        ax.set_ylim(floor * 1.05, 0)
    axes[0][0].set_ylabel("held-out log-likelihood (nats)")
    handles = {}
    for ax in axes[0]:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(lab, h)
    fig.legend(list(handles.values()), list(handles), loc="lower center", ncol=len(handles), fontsize=7)
    fig.suptitle("held-out sequences: median over seeds (× = probability 0 in every seed)", fontsize=9)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    atomic_write_figure(fig, path, dpi=110)
    plt.close(fig)


def _timing(families, priors, path) -> None:
    """Wall times of the thesis chain and the default search on the same case, measured back to back
    in one process (cold: shared inside-outside fits cleared before each run)."""
    from pgm.io import atomic_write_text

    out = {"load_start": f"{os.getloadavg()[0]:.1f}", "cases": []}
    for fam in families:
        for p in priors:
            mh, search = _run("mh", fam, p, 0, None)[1], _run("search", fam, p, 0, None)[1]
            out["cases"].append({"family": fam.name, "prior": p, "mh_s": mh["wall_s"], "search_s": search["wall_s"]})
            print(f"timing {fam.name} {p}: mh {mh['wall_s']:.1f} s, search {search['wall_s']:.1f} s",
                  file=sys.stderr, flush=True)
            out["load_end"] = f"{os.getloadavg()[0]:.1f}"
            atomic_write_text(path, json.dumps(out))


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--quick", action="store_true", help="one family, two priors, one seed, short runs")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--first-seed", type=int, default=0,
                    help="seeds are first-seed .. first-seed + seeds - 1 (to run seeds in several jobs; "
                         "join their --rows files with --merge-rows)")
    ap.add_argument("--merge-rows", default=None, metavar="F,G,..",
                    help="join these --rows files into the --rows file and stop (no run)")
    ap.add_argument("--page", default=None, help="write the generated page here (default docs/induction-search.md)")
    ap.add_argument("--img", default=None, help="figure folder (default docs/img)")
    ap.add_argument("--rows", default=None, help="also write every run's row here (JSON), after each case")
    ap.add_argument("--from-rows", default=None, metavar="F",
                    help="write the page and the held-out figure from rows saved by --rows, running nothing")
    ap.add_argument("--families", default=None, help="comma-separated family names (default: all)")
    ap.add_argument("--priors", default=None, help="comma-separated prior names (default: all)")
    ap.add_argument("--timing", default=None, metavar="F",
                    help="run only the thesis chain and the default search, cold and alternating in this one "
                         "process, on seed 0 of each family and prior, and write their wall times to F (JSON); "
                         "with --from-rows: read them from F for the page's same-run wall-time comparison")
    ap.add_argument("--rerun-search", action="store_true",
                    help="with --from-rows: run the data-driven search and then MCTS again")
    ap.add_argument("--rerun-mcts", action="store_true",
                    help="with --from-rows: run MCTS again (at each saved search run's wall time)")
    args = ap.parse_args()
    from pgm.connectivity import UNRESTRICTED  # noqa: F401
    from pgm.corpora import induction_families
    from pgm.inference.induction import GrammarScorer
    from pgm.inference.tasks import held_out_scores, posterior_traces
    from pgm.io import atomic_write_text
    from pgm.models.grammar_prior import PRIOR_NAMES, make_prior
    from pgm.plots import plot_induction
    from pgm.progress import set_progress
    from pgm.sim.tasks import induction_task

    set_progress(False)
    import torch

    torch.set_num_threads(1)          # CPU-time ratios of one thread each
    root = Path(__file__).resolve().parents[1]
    page = Path(args.page) if args.page else root / "docs" / "induction-search.md"
    img = Path(args.img) if args.img else root / "docs" / "img"
    families = list(induction_families().values())
    if args.families:
        families = [f for f in families if f.name in args.families.split(",")]
    priors = PRIOR_NAMES
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    if args.merge_rows:
        parts = [json.loads(Path(f).read_text()) for f in args.merge_rows.split(",")]
        rows = [r for part in parts for r in part["rows"]]
        n = len({r["seed"] for r in rows})
        atomic_write_text(args.rows, json.dumps({"load": " / ".join(part["load"] for part in parts), "seeds": n,
                                                 "rows": rows}))
        return
    steps = None
    if args.quick:
        families, priors, seeds, steps = families[:1], PRIOR_NAMES[:2], range(1), 40
    load = f"{os.getloadavg()[0]:.1f}"
    rows, best, refs, cases = [], {}, {}, []
    saved = None
    if args.from_rows:
        saved = json.loads(Path(args.from_rows).read_text())
        load = saved["load"]
        args.seeds = saved["seeds"]
        names = {r["family"] for r in saved["rows"]}
        families = [f for f in families if f.name in names]
        priors = tuple(p for p in PRIOR_NAMES if any(r["prior"] == p for r in saved["rows"]))
    else:
        args.seeds = len(seeds)
    if args.priors:
        priors = tuple(p for p in priors if p in args.priors.split(","))
    if args.timing and not args.from_rows:
        _timing(families, priors, args.timing)
        return
    for fam in families:
        for p in priors:
            ref = GrammarScorer(fam.sequences, make_prior(p)).score(fam.reference).log_posterior
            refs[(fam.name, p)] = ref
            if fam.held_out:
                refs[(fam.name, "held_out")] = held_out_scores(fam.reference, fam.held_out)["held_out_log_likelihood"]
            found = [ref]
            if saved is not None:
                mine = [r for r in saved["rows"] if r["family"] == fam.name and r["prior"] == p]
                if not mine:
                    continue
                if args.rerun_search:        # the search again (cold), then MCTS at its new wall time
                    olds = [r for r in mine if r["method"] == "search"]
                    mine = [r for r in mine if r["method"] != "search"]
                    for r in olds:
                        mine.append(_run("search", fam, p, r["seed"], None)[1])
                if args.rerun_mcts or args.rerun_search:   # MCTS again, at each search run's wall time
                    mine = [r for r in mine if r["method"] != "mcts"]
                    for r in [r for r in mine if r["method"] == "search"]:
                        row = _run("mcts", fam, p, r["seed"], None, time_limit=r["wall_s"])[1]
                        mine.append(row)
                        print(f"{fam.name} {p} seed {r['seed']} mcts: log posterior {row['log_posterior']:.2f}, "
                              f"{row['wall_s']:.1f} s", file=sys.stderr, flush=True)
                rows += mine
                found += [x for r in mine for x in (r["log_posterior"], r["map_log_posterior"])]
                found += saved.get("found_before", {}).get(f"{fam.name}/{p}", [])   # earlier generations' finds
            for seed in (seeds if saved is None else ()):
                limit = None
                for method in METHODS:
                    res, row = _run(method, fam, p, seed, steps if method == "mh" else None,
                                    time_limit=limit if method == "mcts" else None)
                    if method == "search":
                        limit = row["wall_s"]
                    rows.append(row)
                    print(f"{fam.name} {p} seed {seed} {method}: log posterior {row['log_posterior']:.2f}, "
                          f"{row['wall_s']:.1f} s, CPU {row['cpu_s']:.1f} s", file=sys.stderr, flush=True)
                    found += [row["log_posterior"], row["map_log_posterior"]]
                    if method == "mh" and seed == 0 and p == "grammar-poisson":
                        plot_induction(posterior_traces(res, induction_task(fam.sequences)),
                                       img / f"induction-{fam.name}.png", grammar_text=res.grammar.pretty(),
                                       title=f"{fam.name}: thesis chain, Grammar Poisson prior, seed 0")
            best[(fam.name, p)] = max(found)
            if args.rows and (saved is None or args.rerun_mcts or args.rerun_search):
                atomic_write_text(args.rows, json.dumps({"load": load, "seeds": len(seeds), "rows": rows}))
    for r in rows:
        r["gap"] = best[(r["family"], r["prior"])] - r["log_posterior"]
    for fam in families:
        for p in priors:
            b = [r for r in rows if r["family"] == fam.name and r["prior"] == p and r["method"] == "mh"]
            a = [r for r in rows if r["family"] == fam.name and r["prior"] == p and r["method"] == "search"]
            c = [r for r in rows if r["family"] == fam.name and r["prior"] == p and r["method"] == "mcts"]
            if not (a and b and c):
                continue
            tb = statistics.median(r["wall_s"] for r in b)
            ta = statistics.median(r["wall_s"] for r in a)
            cases.append({"case": f"{fam.name}/{p}", "baseline": {"name": "mh 400 steps: median gap (nats)",
                                                                  "value": statistics.median(r["gap"] for r in b)},
                          "ours": {"name": "search: median gap (nats)", "value": statistics.median(r["gap"] for r in a)},
                          "ratio": tb / ta if ta else math.inf, "wall_s_mh": tb, "wall_s_search": ta,
                          "mcts_median_gap": statistics.median(r["gap"] for r in c),
                          "wall_s_mcts": statistics.median(r["wall_s"] for r in c)})
    _plot_held_out(rows, refs, families, priors, img / "induction-held-out.png")
    timing = json.loads(Path(args.timing).read_text()) if args.timing and args.from_rows else None
    atomic_write_text(page, _page(rows, best, refs, args, load, timing))
    obj = {"benchmark": "induction_families", "unit": "nats below the best known log posterior; ratio = speed",
           "cases": cases, "runs": [{k: v for k, v in r.items() if k != "grammar"} for r in rows]}
    print(json.dumps(obj, indent=None if args.json else 2))


if __name__ == "__main__":
    main()
