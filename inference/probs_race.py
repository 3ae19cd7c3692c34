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

**Workers** (ProbS ``workers``).  Within a round the live starts are independent: each reads
the shared fit context (data, projections, graphs) and changes only its own state (library,
generator, history); the caches they share (on the segment graphs and their forests:
index plans, phase tables, the compiled forest) are filled check-then-set with complete values
that equal whichever start fills them.  With ``workers`` > 1 a round's starts run on that
many threads (torch's operations release the GIL; the Python glue does not, and limits the
gain), the stopping rules run after the whole round as before.  For the race, torch's intra-op threads are set to
``torch.get_num_threads() // workers`` (at least 1) and restored afterwards, so the workers do
not oversubscribe the cores (on 2 cores: 2 workers of one thread each).  ProbS's default is
``workers=1``: on two quiet cores one start after the other, each operation on both threads, is
faster (the letters: 3.9 s against 4.4 s), and the workers pay only where other processes
compete for the cores and torch's multi-threaded operations wait for them (docs/speed.md).
With workers each start's arithmetic is exactly that of a one-after-the-other race at that
thread count, whichever thread runs it and in whichever order, so the result does
not depend on timing: the order in which a round's starts are handed to the threads (longest
last round first, so the costly over-segmentation start does not run last) only changes when
each finishes.
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from concurrent.futures import ThreadPoolExecutor, wait

import torch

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


def default_workers(n_starts: int) -> int:
    """ProbS ``workers=None``: one thread per live start, at most torch's intra-op thread count
    (the cores torch was told to use; 2 on a 2-core machine, 1 under the test suite)."""
    return max(1, min(int(n_starts), torch.get_num_threads()))


def _advance(gen):
    """One round of a start: ``(True, state)`` after an E-step, ``(False, result)`` at its end,
    and the seconds it took (which orders the next round's hand-out to the threads)."""
    t = time.perf_counter()
    try:
        out = (True, next(gen))
    except StopIteration as end:
        out = (False, end.value)
    return out, time.perf_counter() - t


@contextmanager
def worker_pool(workers: int):
    """``workers`` threads for independent pieces of work (``None`` for 1: run them in the
    caller's thread), torch's intra-op threads set to ``torch.get_num_threads() // workers`` (at
    least 1) meanwhile and restored afterwards, so the threads do not oversubscribe the cores."""
    if workers <= 1:
        yield None
        return
    threads = torch.get_num_threads()
    torch.set_num_threads(max(1, threads // workers))
    try:
        with ThreadPoolExecutor(workers, thread_name_prefix="probs-race") as pool:
            yield pool
    finally:
        torch.set_num_threads(threads)


def race(algo, ctx, starts, workers: int = 1):
    """Run ``algo``'s EM from every start in lockstep, stopping starts that cannot win.

    ``workers``: how many of a round's starts run at once, on threads (see the module docstring;
    1: one after the other, in the order given).  Returns ``(runs, stopped)``: one
    :class:`~pgm.inference.probs.ProbSResult` per start in the order given, and the list of
    those that were stopped early."""
    with worker_pool(max(1, min(int(workers), len(starts)))) as pool:
        return _race(algo, ctx, starts, pool)


def _race(algo, ctx, starts, pool):
    gens = {i: algo._em_run(ctx, s) for i, s in enumerate(starts)}
    results: dict = {}
    state: dict = {}
    stopped: set = set()
    done: set = set()
    cost = {i: 0.0 for i in gens}  # seconds of each start's last round
    try:
        while gens:
            live = list(gens)
            if pool is None or len(live) == 1:
                outs = {i: _advance(gens[i]) for i in live}
            else:  # the costliest first; results do not depend on this order
                futures = {i: pool.submit(_advance, gens[i]) for i in sorted(live, key=lambda i: -cost[i])}
                wait(futures.values())  # all of the round, also where one of them failed
                outs = {i: futures[i].result() for i in live}
            for i in live:
                (running, value), cost[i] = outs[i]
                if running:
                    state[i] = value
                else:
                    results[i] = value
                    state[i] = (value.objective, True, True, map_key(value.segmentations))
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
    finally:
        for gen in gens.values():  # an error in one start: close the others (no-op otherwise)
            gen.close()
    runs = [results[i] for i in range(len(starts))]
    return runs, [runs[i] for i in sorted(stopped)]
