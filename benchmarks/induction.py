"""Grammar induction benchmark: MH steps per second with and without the per-structure score
cache, the full re-parsing scorer against the incremental one (kept forests,
``inference/incremental.py``), the scale case of issue 15 (10,000 sequences of which 1,000
distinct, 400 MH steps: time and peak memory), the thesis' step budgets (tictactoe 400 steps, toolbox 400 steps), and MH against the
beam-search baseline on the best posterior reached, and the toolbox task default (MH started from the
beam grammar) against the plain chain.  Every measurement starts with no inside-outside fits shared
from an earlier one (``clear_shared_fits``).

    python benchmarks/induction.py --json [--quick]
"""

from __future__ import annotations

import math
import time

from _common import case, emit, parse_args


def _mh(task, steps, seed, cache=True, incremental=False):
    from pgm.inference.incremental import IncrementalScorer
    from pgm.inference.induction import GrammarMH, GrammarScorer, clear_shared_fits, geometric_schedule
    from pgm.models.grammar_prior import make_prior

    clear_shared_fits()          # cold: no fits left over from an earlier measurement

    prior = make_prior("grammar-poisson", eta_rules=task.eta_rules, eta_productions=task.eta_productions,
                       eta_length=task.eta_length)
    mh = GrammarMH(prior, steps=steps, weights=task.weights, connectivity=task.primitive_connectivity.connectivity,
                   temperature=geometric_schedule(0.3, 0.02, steps), progress_bar=False)
    scorer = (IncrementalScorer if incremental else GrammarScorer)(task.sequences, prior, cache=cache)
    t0 = time.perf_counter()
    res = mh.fit(task.sequences, seed=seed, scorer=scorer)
    return time.perf_counter() - t0, res


def scale_corpus(n_distinct: int = 1000, n_total: int = 10_000, seed: int = 0) -> list[tuple[str, ...]]:
    """``n_total`` sequences of which ``n_distinct`` are distinct: ``go``, five blocks of two
    symbols each one of four alternatives, zero to three repetitions of ``r q``, ``stop`` (12 to
    18 symbols; a compact grammar has one nonterminal per block and a recursive tail)."""
    import random

    rng = random.Random(seed)
    blocks = [[(f"a{k}{j}", f"b{k}{j}") for j in range(4)] for k in range(5)]
    seen: set = set()
    while len(seen) < n_distinct:
        s = ["go"]
        for b in blocks:
            s.extend(rng.choice(b))
        s.extend(("r", "q") * rng.randint(0, 3))
        s.append("stop")
        seen.add(tuple(s))
    distinct = sorted(seen)
    out = distinct + [rng.choice(distinct) for _ in range(n_total - n_distinct)]
    rng.shuffle(out)
    return out


def _scale_case(n_distinct, n_total, steps, baseline_steps):
    """The scale case: the incremental scorer over ``steps`` MH steps against the full
    re-parsing scorer's seconds per step over its first ``baseline_steps`` steps (the full run
    would take hours); peak RSS of the process after each."""
    import resource

    from pgm.inference.incremental import IncrementalScorer
    from pgm.inference.induction import GrammarMH, GrammarScorer, clear_shared_fits, geometric_schedule
    from pgm.models.grammar_prior import make_prior

    seqs = scale_corpus(n_distinct, n_total)
    prior = make_prior("grammar-poisson", eta_rules=5, eta_productions=2, eta_length=3)

    def run(cls, n):
        clear_shared_fits()
        mh = GrammarMH(prior, steps=n, temperature=geometric_schedule(0.3, 0.02, steps), progress_bar=False)
        t0, c0 = time.perf_counter(), time.process_time()
        scorer = cls(seqs, prior)
        res = mh.fit(seqs, seed=0, scorer=scorer)
        return time.perf_counter() - t0, time.process_time() - c0, res, scorer

    t_inc, cpu_inc, res, scorer = run(IncrementalScorer, steps)
    rss_inc = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    t_full, cpu_full, _, _ = run(GrammarScorer, baseline_steps)
    rss_full = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    # CPU seconds: the run is one thread, so on a quiet machine its wall time is about its CPU
    # time; on a loaded one the wall time also counts the other jobs' turns
    return case(f"scale: {n_total} sequences ({n_distinct} distinct), {steps} MH steps (steps per CPU second)",
                f"full re-parse ({baseline_steps} steps)", baseline_steps / cpu_full, "kept forests",
                steps / cpu_inc, higher_is_better=True, cpu_seconds_incremental=cpu_inc,
                wall_seconds_incremental=t_inc, steps=steps, cpu_seconds_full_per_step=cpu_full / baseline_steps,
                within_time_budget=cpu_inc <= 60.0, time_budget_s=60.0,
                peak_rss_mb_after_incremental=rss_inc, peak_rss_mb_after_full=rss_full,
                accepted=res.accepted, log_posterior_map=res.map.log_posterior,
                sequences_reparsed=scorer.stats["reparsed"], forests_kept=scorer.stats["kept"],
                forests_from_memo=scorer.stats["memo"], charts_built=scorer.stats["charts"],
                forests_without_chart=scorer.stats["no_chart"], fits=scorer.stats["fits"],
                fits_from_parent_counts=scorer.stats["derived"])


def main():
    args = parse_args(__doc__)
    from pgm.inference.induction import BeamSearch, clear_shared_fits
    from pgm.models.grammar_prior import make_prior
    from pgm.sim.tasks import load_induction_task
    from pgm.progress import set_progress

    set_progress(False)
    cases = []
    full = 40 if args.quick else 400
    base_steps = 20 if args.quick else 100
    for name in ("tictactoe", "toolbox"):
        task = load_induction_task(name, seed=0)
        t_nocache, _ = _mh(task, base_steps, seed=0, cache=False)
        t_cache, _ = _mh(task, base_steps, seed=0, cache=True)
        cases.append(case(f"{name}: {base_steps} MH steps (steps/s)", "no score cache", base_steps / t_nocache,
                          "per-structure cache", base_steps / t_cache, higher_is_better=True))
        t_inc, _ = _mh(task, base_steps, seed=0, cache=True, incremental=True)
        cases.append(case(f"{name}: {base_steps} MH steps, full re-parse vs kept forests (steps/s)",
                          "full re-parse", base_steps / t_cache, "kept forests", base_steps / t_inc,
                          higher_is_better=True))
    if args.quick:
        cases.append(_scale_case(100, 1000, 20, 2))
    else:
        cases.append(_scale_case(1000, 10_000, 400, 1))   # the full scorer: minutes per step here
        t_full, res = _mh(task, full, seed=0)
        limit = 20.0 if name == "tictactoe" else 120.0
        prior = make_prior("grammar-poisson", eta_rules=task.eta_rules, eta_productions=task.eta_productions,
                           eta_length=task.eta_length)
        clear_shared_fits()
        t1 = time.perf_counter()
        beam = BeamSearch(prior, width=3, connectivity=task.primitive_connectivity.connectivity,
                          max_evaluations=full).fit(task.sequences)
        t_beam = time.perf_counter() - t1
        cases.append(case(f"{name}: best posterior, beam (width 3, {full} evaluations) vs MH ({full} steps)",
                          "beam search", math.exp(beam.log_posterior), "MH", math.exp(res.map.log_posterior),
                          higher_is_better=True, log_posterior_beam=beam.log_posterior,
                          log_posterior_mh=res.map.log_posterior, seconds_beam=t_beam, seconds_mh=t_full,
                          mh_steps_per_second=full / t_full, within_time_budget=t_full < limit,
                          time_budget_s=limit))
    # the toolbox task default: MH started from the beam-search grammar (pgm.inference.tasks.induce)
    from pgm.inference.tasks import induce

    task = load_induction_task("toolbox", seed=0)
    clear_shared_fits()
    t1 = time.perf_counter()
    res_b, _ = induce(task, task.primitive_connectivity.connectivity, steps=full, seed=0, init="beam")
    t_b = time.perf_counter() - t1
    clear_shared_fits()
    t1 = time.perf_counter()
    res_p, _ = induce(task, task.primitive_connectivity.connectivity, steps=full, seed=0, init="lgg")
    t_p = time.perf_counter() - t1
    cases.append(case(f"toolbox: MAP posterior, MH from GR 4.6 vs beam -> MH ({full} steps, task default)",
                      "MH from GR 4.6", math.exp(res_p.map.log_posterior), "beam -> MH",
                      math.exp(res_b.map.log_posterior), higher_is_better=True, seconds_lgg=t_p, seconds_beam_mh=t_b,
                      within_time_budget=t_b < 120.0, time_budget_s=120.0))
    task = load_induction_task("tictactoe", seed=0)
    clear_shared_fits()
    t1 = time.perf_counter()
    res_1, _ = induce(task, task.primitive_connectivity.connectivity, steps=full, seed=0, chains=1)
    t_1 = time.perf_counter() - t1
    clear_shared_fits()
    t1 = time.perf_counter()
    res_8, _ = induce(task, task.primitive_connectivity.connectivity, steps=full, seed=0)
    t_8 = time.perf_counter() - t1
    cases.append(case(f"tictactoe: MAP posterior, 1 chain vs {task.chains} chains of {full} steps (task default)",
                      "1 chain", math.exp(res_1.map.log_posterior), f"{task.chains} chains",
                      math.exp(res_8.map.log_posterior), higher_is_better=True, seconds_1_chain=t_1,
                      seconds_task_default=t_8, within_time_budget=t_8 < 20.0, time_budget_s=20.0))
    emit("induction", "steps per second / posterior", cases, args)


if __name__ == "__main__":
    main()
