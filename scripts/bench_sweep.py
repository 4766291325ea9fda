"""Sweep rows of scripts/bench.py: 8 paper PTP cases on 1 and on 2 local workers."""

import statistics
import tempfile
import time

from flexarm.ptp import run_ptp
from flexarm.sweep import sweep


def bench_sweep(row, repeat=3):
    print("sweep (8 cases of the paper's 5-s PTP, payload offsets along a line)")
    cases = [{"payload.offset": [-0.0707 * k / 7, -0.0707 * k / 7, 0.0]} for k in range(8)]
    run_ptp("spherical_rrp", "lqi_paper")  # warm the compiled-code cache
    single_wall = statistics.median(run_ptp("spherical_rrp", "lqi_paper")[2].wall_s
                                    for _ in range(repeat))
    totals, runs = {1: [], 2: []}, {}
    for _ in range(repeat):  # alternate, so that machine noise hits both alike
        for workers in (1, 2):
            with tempfile.TemporaryDirectory() as out:
                t = time.perf_counter()
                runs[workers] = sweep("spherical_rrp", "lqi_paper", cases, out, workers=workers,
                                      progress=False, plots=False)
                totals[workers].append(time.perf_counter() - t)
    totals = {k: statistics.median(v) for k, v in totals.items()}
    for workers in (1, 2):
        rows = runs[workers]
        row(f"sweep of 8 cases, {workers} worker{'s' if workers > 1 else ''} (cases and summary)",
            totals[workers], "s", f"{sum(r['status'] == 'ok' for r in rows)}/8 ok")
        if workers == 1:
            per_case = statistics.median(r["wall_s"] for r in rows)
            row("  per case: total / 8 (1 worker; design, simulation, files)", totals[1] / 8, "s")
            row("  per case: median simulation wall time in the sweep", per_case, "s",
                f"single flexarm ptp run (median): {single_wall:.3f} s "
                f"({100 * (per_case / single_wall - 1):+.0f} %)")
    row("speed-up, 2 workers over 1", totals[1] / totals[2], "x", "target >= 1.7")
    from flexarm.plots import plot_sweep

    with tempfile.TemporaryDirectory() as out:
        rows = sweep("spherical_rrp", "lqi_paper", cases, out, workers=2, progress=False,
                     plots=False)
        t = time.perf_counter()
        plot_sweep(rows, cases, out, f"{out}/cases")
        row("  the comparison plots at the end (serial)", time.perf_counter() - t, "s")
