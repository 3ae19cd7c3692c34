"""Shared helpers for benchmark scripts (``python benchmarks/NAME.py --json``).

Each script measures a baseline and our implementation *in the same process*, a few repeats
each, takes medians, and prints one JSON object::

    {"benchmark": NAME, "unit": ..., "cases": [{"case": ..., "baseline": {"name", "value"},
     "ours": {"name", "value"}, "ratio": ours_over_baseline_speed}]}
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

# Make the repository importable when a script is run from a checkout.
ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def median_time(fn, repeats: int = 3, warmup: int = 1, clock=time.perf_counter) -> float:
    """Median time of ``fn()`` in seconds over ``repeats`` runs after ``warmup`` runs, read on
    ``clock`` (wall time by default)."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = clock()
        fn()
        times.append(clock() - t0)
    return statistics.median(times)


def median_cpu_time(fn, repeats: int = 3) -> float:
    """Median process CPU time of ``fn()`` (all threads) after one warm-up run: unlike wall time it
    does not count waiting for a core, so it stays meaningful on a shared, loaded machine."""
    return median_time(fn, repeats, clock=time.process_time)


def case(name: str, baseline_name: str, baseline_value: float, ours_name: str, ours_value: float,
         *, higher_is_better: bool = False, **extra) -> dict:
    """One case.  Values are times (lower is better) unless ``higher_is_better`` (rates)."""
    if higher_is_better:
        ratio = ours_value / baseline_value if baseline_value else float("inf")
    else:
        ratio = baseline_value / ours_value if ours_value else float("inf")
    out = {"case": name, "baseline": {"name": baseline_name, "value": baseline_value},
           "ours": {"name": ours_name, "value": ours_value}, "ratio": ratio}
    out.update(extra)
    return out


def parse_args(description: str) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--quick", action="store_true", help="smaller sizes (smoke test)")
    return p.parse_args()


def emit(benchmark: str, unit: str, cases: list[dict], args: argparse.Namespace | None = None, **extra) -> dict:
    obj = {"benchmark": benchmark, "unit": unit, "cases": cases}
    obj.update(extra)
    if args is None or args.json:
        print(json.dumps(obj))
    else:
        print(f"{benchmark} ({unit})")
        for c in cases:
            print(f"  {c['case']}: baseline {c['baseline']['name']}={c['baseline']['value']:.4g}, "
                  f"ours {c['ours']['name']}={c['ours']['value']:.4g}, ratio {c['ratio']:.1f}x")
    return obj
