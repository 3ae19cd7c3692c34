"""The race of ProbS's starts (``ProbS(init="auto", prune_starts=True)``, the default).

``init="auto"`` runs EM from several starts and keeps the run with the highest objective (the
tempered evidence Σ_τ log Z_κ(τ)).  Run one after the other, every start goes to convergence,
although on the letters two of the three end in the same segmentation and the third (the
over-segmentation start, the most expensive: its library starts with 15 primitives) ends far
below them.  The race runs the starts in lockstep, one E-step (and M-step) each per round, and
after each round stops a start that cannot change the answer:

* **duplicate** — its MAP segmentation is *settled* (it repeated, after the start's
  temperature schedule) and equals, cuts and label partition, the MAP of another running start
  with an objective at least as high, or of a finished one: from the same segmentation the two
  climb to the same fixed point, and the answer (the segmentation) is that one either way;
* **far behind** — its MAP is settled and its objective is below another start's (at the
  target temperature) by more than :data:`PRUNE_MARGIN` of their magnitude.  Once a start's
  segmentation has settled, the remaining EM steps only polish its library; on the letters that
  raised the objective by at most 1.1 % (over-segmentation start) where the gap to the winner
  was 45 %.

Stopped runs are listed in ``result.alternatives`` (``"pruned": True``, their objective when
stopped) but never returned.  What it saves and that the answers equal those of the full runs
is measured by ``benchmarks/probs_speed.py`` and tested in tests/inference/test_probs_race.py.
"""

from __future__ import annotations

#: a settled start whose objective is below another's by more than this fraction of the larger
#: magnitude is stopped (its polishing steps gained <= 1.1 % on the letters; the gap was 45 %)
PRUNE_MARGIN = 0.1


def map_key(segmentations) -> tuple:
    """A hashable key of MAP segmentations: per demonstration the cuts and the labels renumbered
    by first use (two runs with the same key segment alike, up to naming the primitives)."""
    names: dict = {}
    out = []
    for seg in segmentations:
        out.append(tuple((int(a), names.setdefault(k, len(names))) for a, _, k in seg))
    return tuple(out)


def _should_stop(i, state, done, stopped) -> bool:
    """Whether live run ``i`` is a duplicate of, or far behind, a run that is not stopped."""
    obj, frozen, _, key = state[i]
    if not frozen:
        return False
    for j, (o, fz, at_target, k) in state.items():
        if j == i or j in stopped:
            continue
        if k == key and fz and (j in done or o >= obj):
            return True
        if at_target and obj < o - PRUNE_MARGIN * max(abs(o), abs(obj)):
            return True
    return False


def race(algo, ctx, starts):
    """Run ``algo``'s EM from every start in lockstep, stopping starts that cannot win.

    Returns ``(runs, stopped)``: one :class:`~pgm.inference.probs.ProbSResult` per start in the
    order given, and the list of those that were stopped early."""
    gens = {i: algo._em_run(ctx, s) for i, s in enumerate(starts)}
    results: dict = {}
    state: dict = {}
    stopped: set = set()
    done: set = set()
    while gens:
        for i in list(gens):
            try:
                state[i] = next(gens[i])
            except StopIteration as end:
                results[i] = end.value
                state[i] = (end.value.objective, True, True, map_key(end.value.segmentations))
                done.add(i)
                del gens[i]
        for i in list(gens):
            if _should_stop(i, state, done, stopped):
                try:
                    gens[i].send(True)
                except StopIteration as end:
                    results[i] = end.value
                stopped.add(i)
                del gens[i]
    runs = [results[i] for i in range(len(starts))]
    return runs, [runs[i] for i in sorted(stopped)]
