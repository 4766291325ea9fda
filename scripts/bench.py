#!/usr/bin/env python3
"""flexarm benchmarks: prints a table (medians of repeated runs, measured in one process).

    python3 scripts/bench.py [--repeat 3] [--only model,ptp,sweep] [--compile-jacobian]

Rows:
- model: building the spherical arm (energies, Lagrange, Functions); the one-time C
  compilation of its ODE (cold, in a fresh cache); evaluating M, the explicit right-hand side
  and its Jacobian, each per evaluation amortised over a mapped Function of 1,000 states.
- ptp: the paper's 5-s PTP (centred, offset) with CVODES and IDAS at rtol 1e-6, and undamped.
- optimize: the paper's PTP optimised on the full model (N = 100, T = 1.5 s, Radau degree 3):
  IPOPT's solve time and iterations, the time per derivative evaluation (point-by-point vs
  CasADi's own AD of the NLP), and the replay's residual vibration against the LQI step.
  One run by default (``--repeat-optimize``); the compiled per-point derivatives are cached
  (their one-time compilation, about 2 min, is not in the solve time).
"""

import argparse
import os
import statistics
import sys
import tempfile
import time

import casadi as ca
import numpy as np

from flexarm import load_model
from flexarm.codegen import compile_function
from flexarm.ptp import build_ptp
from flexarm.simulate import simulate

ROWS = []
QUIET = []


def say(text):
    """A section header (not in the --json output)."""
    if not QUIET:
        print(text, flush=True)


def row(name, value, unit, note="", key=None):
    """One benchmark row; ``key`` names it (with its unit) in the --json object."""
    key = key or "_".join("".join(c if c.isalnum() else " " for c in name.lower()).split())
    key = key if key.endswith(f"_{unit}") or not unit else f"{key}_{unit}"
    ROWS.append((key, name, value, unit, note))
    if not QUIET:
        print(f"  {name:<58} {value:>12.4g} {unit:<6} {note}", flush=True)


def median_time(fn, repeat):
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def bench_model(repeat, compile_jacobian):
    say("model (spherical_rrp, 9 coordinates)")
    row("build model (load + energies + Lagrange + Functions)",
        median_time(lambda: load_model("spherical_rrp").dynamics, repeat), "s")
    model = load_model("spherical_rrp")
    dyn = model.dynamics
    n, N = model.nq, 1000
    rng = np.random.default_rng(0)
    X = np.zeros((2 * n, N))
    X[0], X[1], X[2] = rng.uniform(-2, 2, N), rng.uniform(-1, 1, N), rng.uniform(0.1, 0.7, N)
    X[3:n] = rng.uniform(-0.01, 0.01, (n - 3, N))
    X[n:] = rng.uniform(-1, 1, (n, N))
    U = rng.uniform(-10, 10, (3, N))
    p = np.tile(dyn.parameter_values[:, None], (1, N))
    x = ca.SX.sym("x", 2 * n)
    u, ps = ca.SX.sym("u", 3), ca.SX.sym("p", dyn.parameter_values.size)
    ode = ca.Function("bench_ode", [x, u, ps], [dyn.parametric["ode"](x, u, ps)], {"cse": True})
    jac = ca.Function("bench_jac", [x, u, ps], [ca.jacobian(ode(x, u, ps), x)], {"cse": True})
    mass = ca.Function("bench_M", [x[:n], ps], [dyn.parametric["mass_matrix"](x[:n], ps)], {"cse": True})
    per = lambda f, *a: median_time(lambda: f.map(N)(*a), repeat) / N * 1e6  # noqa: E731
    row("M(q), CasADi VM", per(mass, X[:n], p), "us", f"{mass.n_instructions()} instructions")
    row("explicit RHS, CasADi VM", per(ode, X, U, p), "us", f"{ode.n_instructions()} instructions")
    row("Jacobian of the RHS (AD), CasADi VM", per(jac, X, U, p), "us",
        f"{jac.n_instructions()} instructions")
    with tempfile.TemporaryDirectory() as cache:
        os.environ["FLEXARM_CACHE"] = cache
        stats = {}
        t = time.perf_counter()
        fast = compile_function(ode, stats=stats)
        row("one-time C compilation of the RHS (cold cache)", time.perf_counter() - t, "s",
            "paid once, cached on disk")
        if stats["compiled"]:
            row("explicit RHS, compiled C", per(fast, X, U, p), "us")
            fd = ca.external(fast.name(), __import__("flexarm.codegen", fromlist=["x"]).last_library(
                fast.name()), {"enable_fd": True, "fd_method": "forward"})
            xs, us_ = ca.MX.sym("x", 2 * n), ca.MX.sym("u", 3)
            ps_mx = ca.MX.sym("p", dyn.parameter_values.size)
            jfd = ca.Function("jfd", [xs, us_, ps_mx], [ca.jacobian(fd(xs, us_, ps_mx), xs)])
            row("Jacobian by forward differences of the compiled RHS", per(jfd, X, U, p), "us",
                "what the integrators use")
            if compile_jacobian:
                t = time.perf_counter()
                cj = compile_function(jac)
                row("one-time C compilation of the AD Jacobian", time.perf_counter() - t, "s")
                row("Jacobian of the RHS (AD), compiled C", per(cj, X, U, p), "us")
        del os.environ["FLEXARM_CACHE"]


def bench_ptp(repeat):
    say("ptp (the paper's 5-s manoeuvre, rtol 1e-6, atol 1e-8; compilation excluded)")
    cases = [("centred", {}), ("offset", {"payload.offset": [-0.0707, -0.0707, 0.0]})]
    for label, ov in cases:
        model, ctrl, spec = build_ptp("spherical_rrp", "lqi_paper", ov)
        for integ in ("cvodes", "idas"):
            simulate(model, spec["start"], 0.01, 0.002, controller=ctrl, integrator=integ)  # compile/warm
            walls, steps = [], 0
            for _ in range(repeat):
                res = simulate(model, spec["start"], spec["tf"], spec["dt"], controller=ctrl,
                               integrator=integ)
                walls.append(res.wall_s)
                steps = res.stats["nsteps"]
            row(f"PTP {label}, {integ.upper()}", statistics.median(walls), "s",
                f"{steps} steps, status {res.status}", key=f"ptp_{label}_{integ}")
    model, ctrl, spec = build_ptp("spherical_rrp", "lqi_paper", {"link3.structural_damping": 0.0})
    res = simulate(model, spec["start"], spec["tf"], spec["dt"], controller=ctrl)
    row("PTP centred, CVODES, link3.structural_damping = 0", res.wall_s, "s",
        f"{res.stats['nsteps']} steps, status {res.status}", key="ptp_centred_undamped_cvodes")
    bench_controllers(repeat)


def bench_controllers(repeat):
    """The controller layer on the paper's 5-s PTP: continuous laws compiled into the ODE,
    and a 1-kHz sampled law (a CVODES call per sample)."""
    import flexarm

    say("controllers (the paper's 5-s PTP, rtol 1e-6, atol 1e-8)")
    model, lqi, spec = build_ptp("spherical_rrp", "lqi_paper")
    runs = [("LQI step, continuous law", "ptp_lqi_continuous", lqi, None),
            ("LQI step, sampled at 1 kHz (zero-order hold)", "ptp_lqi_sampled_1khz",
             lqi.sampled(1e-3), None)]
    for name in ("lqi_zvd", "lqr_flexible", "lqg_strain", "pd_gravity", "mpc_paper"):
        c = flexarm.controller_from_spec(model, flexarm.load_controller(name))
        kind = "sampled" if c.sample_time else "continuous"
        runs.append((f"{name} (file), {kind} law", f"ptp_{name}", c, None))
    for label, key, ctrl, ref in runs:
        simulate(model, spec["start"], 0.01, 0.002, controller=ctrl)  # compile/warm
        walls = []
        for _ in range(repeat):
            res = simulate(model, spec["start"], spec["tf"], spec["dt"], controller=ctrl)
            walls.append(res.wall_s)
        cs = res.stats.get("controller_stats")
        extra = (f", {cs['law_calls']} law calls, law max {1e3 * cs['max_solve_s']:.2f} ms"
                 if cs else "")
        row(label, statistics.median(walls), "s",
            f"{res.stats['nsteps']} steps{extra}, status {res.status}", key=key)
        if cs:
            row(f"  {label}: law per sample, median", 1e3 * cs["median_solve_s"], "ms",
                f"max {1e3 * cs['max_solve_s']:.3f} ms, sample time {1e3 * cs['sample_time']:g} ms",
                key=f"{key}_law_median")


def bench_optimize(repeat, robust=False):
    from flexarm.optimal_ptp import run_optimal_ptp

    say("optimize (paper PTP, full model, N = 100, T = 1.5 s; compilation excluded)")
    runs = [run_optimal_ptp(T=1.5, N=100) for _ in range(repeat)]
    solve = statistics.median(r.summary["solve_s"] for r in runs)
    s = runs[-1].summary
    stats = runs[-1].trajectory.stats
    row("optimisation solve (IPOPT)", solve, "s",
        f"{s['nlp_iterations']} iterations, {s['nlp_message']}; target 60 s")
    for key, label in (("hess_l", "Lagrangian Hessian"), ("jac_g", "constraint Jacobian")):
        n = max(stats.get(f"n_call_nlp_{key}", 0), 1)
        if f"t_wall_nlp_{key}" in stats:
            row(f"  {label}, per evaluation (point by point)", stats[f"t_wall_nlp_{key}"] / n,
                "s", f"{n} evaluations")
    from flexarm.optimize import optimize_ptp
    from flexarm.ptp import build_ptp

    arm, _, spec = build_ptp()
    ref = optimize_ptp(arm, spec["start"], spec["target"], T=1.5, N=100, derivatives="casadi",
                       ipopt_options={"ipopt.max_iter": 2})
    for key, label in (("hess_l", "Lagrangian Hessian"), ("jac_g", "constraint Jacobian")):
        n = max(ref.stats.get(f"n_call_nlp_{key}", 0), 1)
        row(f"  {label}, per evaluation (CasADi's own AD, VM)", ref.stats[f"t_wall_nlp_{key}"] / n,
            "s", f"{n} evaluations, 2 iterations")
    row("  replay residual: LQI step / optimised, u", s["improvement"]["u"], "x", "target 10")
    row("  replay residual: LQI step / optimised, v", s["improvement"]["v"], "x", "target 10")
    row("  replay residual: LQI step / optimised, phi", s["improvement"]["phi"], "x", "target 10")
    row("  verdict (1 = ok: converged and confirmed by the replay)",
        float(s["status"] == "ok"), "", s["message"][:60])
    if robust:
        bench_optimize_robust()


OFFSETS = ([0.0, 0.0, 0.0], [-0.0707, -0.0707, 0.0], [0.0707, 0.0707, 0.0],
           [-0.0707, 0.0707, 0.0], [0.0707, -0.0707, 0.0])  # payload centres in frame {4}, m


def bench_optimize_robust():
    """The rows of issue 14: the offset payload (continuation in the offset), closed-loop robust
    designs over 2 and 5 payloads, and the minimum-time move with a bound on its residual
    (each one run: minutes each)."""
    from flexarm.optimal_ptp import run_optimal_ptp
    from flexarm.optimize import Limits, Objective

    say("optimize beyond one nominal payload (paper PTP, N = 100, T = 1.5 s; one run each)")
    off = run_optimal_ptp(T=1.5, N=100, overrides={"payload.offset": list(OFFSETS[1])})
    s = off.summary
    # run_optimal_ptp's default for an offset payload: continuation from the centred design
    row("offset payload, continuation in the offset (IPOPT)", s["solve_s"], "s",
        f"{s['nlp_iterations']} iterations, {s['status']}: {s['nlp_message'][:40]}",
        key="optimize_offset_default_s")
    for k in (2, 5):
        r = run_optimal_ptp(T=1.5, N=100, cases=[{"payload.offset": list(o)} for o in OFFSETS[:k]],
                            robust="mean", closed_loop=True)
        s = r.summary
        worst = max(c["residual_tip"]["v"] for c in s.get("case_results", [])) \
            if s.get("case_results") else float("nan")
        row(f"closed-loop robust design, {k} payloads (IPOPT)", s["solve_s"], "s",
            f"{s['nlp_iterations']} iterations, {s['status']}; target {60 if k == 2 else 180} s",
            key=f"optimize_robust{k}_s")
        row(f"  worst replay residual v over the {k} payloads", worst, "m",
            key=f"optimize_robust{k}_residual_v_m")
    fast = run_optimal_ptp(T=None, N=100, objective=Objective(time=1.0),
                           limits=Limits(residual_energy=1e-6))
    s = fast.summary
    row("minimum-time move, residual energy <= 1e-6 J (IPOPT)", s["solve_s"], "s",
        f"T* = {s['T']:.4g} s, {s['nlp_iterations']} iterations, {s['status']}",
        key="optimize_min_time_s")
    row("  its horizon T*", s["T"], "s", key="optimize_min_time_T_s")
    if "residual_tip" in s:
        row("  its replay residual v", s["residual_tip"]["v"], "m",
            key="optimize_min_time_residual_v_m")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--only", default="model,ptp,sweep,optimize")
    parser.add_argument("--repeat-optimize", type=int, default=1,
                        help="runs of the optimisation row (default 1: it takes about a minute)")
    parser.add_argument("--robust", action="store_true",
                        help="also the optimisation rows beyond one payload (offset payload by "
                             "continuation, closed-loop robust 2 and 5 payloads, minimum "
                             "time): about 10 min")
    parser.add_argument("--compile-jacobian", action="store_true",
                        help="also compile the exact AD Jacobian (several minutes)")
    parser.add_argument("--json", action="store_true",
                        help="print one JSON object of all rows (names with units) instead")
    args = parser.parse_args(argv)
    if args.json:
        QUIET.append(True)
    only = set(args.only.split(","))
    if not args.json:
        print(f"flexarm benchmarks on {os.cpu_count()} cores; medians of {args.repeat} runs")
    if "model" in only:
        bench_model(args.repeat, args.compile_jacobian)
    if "ptp" in only:
        bench_ptp(args.repeat)
    if "optimize" in only:
        bench_optimize(args.repeat_optimize, args.robust)
    if "sweep" in only:
        try:
            from bench_sweep import bench_sweep  # noqa: PLC0415
        except ImportError:
            bench_sweep = None
        if bench_sweep is not None:
            bench_sweep(row, args.repeat)
    if args.json:
        import json

        print(json.dumps({"cores": os.cpu_count(), "repeat": args.repeat,
                          **{key: value for key, _, value, _, _ in ROWS},
                          "notes": {key: note for key, _, _, _, note in ROWS if note}}))
    return 0


if __name__ == "__main__":
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    sys.exit(main())
