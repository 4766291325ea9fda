#!/usr/bin/env python3
"""flexarm benchmarks: prints a table (medians of repeated runs, measured in one process).

    python3 scripts/bench.py [--repeat 3] [--only model,modes,ptp,urdf,sweep] [--compile-jacobian]
    python3 scripts/bench.py --json    # one JSON object of all rows, names with units

Rows:
- model: building the spherical arm (energies, Lagrange, Functions); the one-time C
  compilation of its ODE (cold, in a fresh cache); evaluating M, the explicit right-hand side
  and its Jacobians (exact, and forward differences of the compiled code), each per
  evaluation amortised over a mapped Function of 1,000 states; with --compile-jacobian also
  the cold compilations of the exact Jacobian and of the optimisation's per-point derivatives.
- modes: the same for (bending, torsion) modes (2,2), (4,4), (8,8) of link 3, with the cold
  compilation a first simulation pays (the ODE with its stiff Newton matrix), the PTP's
  wall time and the growth exponents in the number of coordinates.
- ptp: the paper's 5-s PTP (centred, offset) with CVODES and IDAS at rtol 1e-6, each with
  both Newton matrices (steps, Newton iterations, failures, Jacobian evaluations), and
  undamped (with the default method, Adams there, and with BDF).
- sweep: 8 and 64 cases on 1 and 2 workers (the speed-up from the 64), and the machine's own
  ceiling (a pool of pure-Python work); sweep1000: 1,000 cases (payload offset x mass) on 2
  workers (minutes).
- urdf: the UR5 from its URDF with a flexible aluminium forearm (ur5_flexible: 2 bending
  modes per plane and 1 torsion mode, 11 coordinates): building, the cold compilation of its
  ODE, its compiled right-hand side per evaluation, the 3-s PTP of lqi_ur5_flexible; and the
  rigid UR5's compiled right-hand side against Pinocchio's ABA on the same URDF, both called
  one state at a time from Python in one loop (each call's Python-to-C overhead counted:
  numpy in, numpy out).
- identify: the paper's arm identified from a 3-s closed-loop PTP (the LQI sampled every
  2 ms) recorded at 500 Hz (1501 samples of the joints, the inputs and the tip's u, v, phi,
  with seeded noise): payload mass and offsets x, y from the model file's values (0.213 kg,
  centred) against a hidden 0.35 kg at (-0.0707, -0.0707) m: the wall time of
  ``flexarm.identify`` (building, the replays, Levenberg-Marquardt over the growing horizon,
  the covariance), its iterations and the estimates' errors in standard errors; the compiled
  per-point derivatives are cached (their one-time compilation is not in the time).
- optimize: the paper's PTP optimised on the full model (N = 100, T = 1.5 s, Radau degree 3):
  IPOPT's solve time and iterations, the time per derivative evaluation (point-by-point vs
  CasADi's own AD of the NLP), and the replay's residual vibration against the LQI step.
  One run by default (``--repeat-optimize``); the compiled per-point derivatives are cached
  (their one-time compilation is not in the solve time; ``--compile-jacobian`` times it cold
  in the model rows, ``first_run`` a whole first run).
- optimize_any (not in the default set: tens of minutes): for every bundled model its
  controller file's manoeuvre in T = 1 s from the default guess at N = 20 and N = 100
  (IPOPT's iterations, the solve time over every attempt of the ladder, the attempts, and 1 when
  it converged); how many of five payload offsets of the paper's arm in a 0.1 m box converge
  from the default guess at N = 100.
- first_run (not in the default set: minutes): ``flexarm optimize`` (the paper's PTP,
  N = 100) as a subprocess in an empty compile cache (``optimize_first_run_cold_s``, wall,
  everything included), how long its background builds ran on after it, the same command
  from the cache they left (``optimize_first_run_warm_s``), their ratio and the load average
  (other processes share the cores: compare ratios measured back to back).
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
from flexarm.studies.ptp import build_ptp
from flexarm.simulation.simulate import DEFAULT_JACOBIAN, simulate

ROWS = []
QUIET = []


def say(text):
    """A section header (not in the --json output)."""
    if not QUIET:
        print(text, flush=True)


def row(name, value, unit, note="", key=None):
    """One benchmark row; ``key`` names it (with its unit, ratios without) in the --json
    object."""
    key = key or "_".join("".join(c if c.isalnum() else " " for c in name.lower()).split())
    key = key if key.endswith(f"_{unit}") or unit in ("", "x") else f"{key}_{unit}"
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


def _ptp_wall(model, ctrl, spec, repeat, **kwargs):
    """The median wall time of the task's simulation (``simulate``'s ``wall_s``, compilation
    excluded) over ``repeat`` runs after a short warm-up one, and the last run's result."""
    simulate(model, spec["start"], 0.01, 0.002, controller=ctrl, **kwargs)  # compile/warm
    walls = []
    for _ in range(repeat):
        res = simulate(model, spec["start"], spec["tf"], spec["dt"], controller=ctrl, **kwargs)
        walls.append(res.wall_s)
    return statistics.median(walls), res


def _states(model, N, seed=0):
    """N random states and inputs of a model (joints in range, small modal coordinates)."""
    n, nj = model.nq, model.ntau
    rng = np.random.default_rng(seed)
    X = np.zeros((2 * n, N))
    X[:nj] = rng.uniform(-1, 1, (nj, N))
    for j, L in model.chain.prismatic:
        X[j] = rng.uniform(0.15 * L, 0.9 * L, N)
    X[nj:n] = rng.uniform(-0.01, 0.01, (n - nj, N))
    X[n:] = rng.uniform(-1, 1, (n, N))
    U = rng.uniform(-10, 10, (nj, N))
    return X, U, np.tile(model.dynamics.parameter_values[:, None], (1, N))


def _per_evaluation(fun, args, repeat, N):
    """Median wall time per evaluation (us) of ``fun`` mapped over N points."""
    mapped = fun.map(N)
    return median_time(lambda: mapped(*args), repeat) / N * 1e6


def _jacobian_of(ode, model):
    """The Jacobian d(xdot)/dx of an ODE Function as CasADi's integrators form it (MX AD:
    the compiled exact Jacobian, or forward differences of the compiled code)."""
    n2, nj, n_p = 2 * model.nq, model.ntau, model.dynamics.parameter_values.size
    x, u, p = ca.MX.sym("x", n2), ca.MX.sym("u", nj), ca.MX.sym("p", n_p)
    return ca.Function("bench_jac", [x, u, p], [ca.jacobian(ode(x, u, p), x)])


def _cold(fn):
    """``fn()`` with an empty compiled-code cache (a first run); returns (value, seconds)."""
    old = os.environ.get("FLEXARM_CACHE")
    with tempfile.TemporaryDirectory() as cache:
        os.environ["FLEXARM_CACHE"] = cache
        try:
            t = time.perf_counter()
            out = fn()
            return out, time.perf_counter() - t
        finally:
            if old is None:
                del os.environ["FLEXARM_CACHE"]
            else:
                os.environ["FLEXARM_CACHE"] = old


def bench_model(repeat, compile_jacobian):
    say("model (spherical_rrp, 9 coordinates; per evaluation over a map of 1,000 states)")
    row("build model (load + energies + Lagrange + Functions)",
        median_time(lambda: load_model("spherical_rrp").equations, repeat), "s",
        key="build_model")
    model = load_model("spherical_rrp")
    eq, N = model.equations, 1000
    X, U, P = _states(model, N)
    plain = eq.ode(compiled=False)
    mass = eq.parametric["mass_matrix"]
    row("M(q), CasADi VM", _per_evaluation(mass, (X[:model.nq], P), repeat, N), "us",
        f"{mass.n_instructions()} instructions", key="mass_matrix_vm")
    row("explicit RHS, CasADi VM", _per_evaluation(plain, (X, U, P), repeat, N), "us",
        f"{plain.n_instructions()} instructions", key="rhs_vm")
    sym_jac = eq.jacobian(compiled=False)
    row("exact Jacobian of the RHS, CasADi VM", _per_evaluation(sym_jac, (X, U, P), repeat, N),
        "us", f"{sym_jac.n_instructions()} instructions", key="jacobian_exact_vm")
    fd, t_fd = _cold(lambda: load_model("spherical_rrp").equations.ode(jacobian="differences"))
    row("one-time C compilation of the RHS (cold cache)", t_fd, "s",
        "paid once per model structure, cached on disk", key="compile_ode")
    if fd.is_a("External"):
        row("explicit RHS, compiled C", _per_evaluation(fd, (X, U, P), repeat, N), "us",
            key="rhs_compiled")
        row("Jacobian by forward differences of the compiled RHS",
            _per_evaluation(_jacobian_of(fd, model), (X, U, P), repeat, N), "us",
            "CVODES's Newton matrix (the default)", key="jacobian_fd")
    if compile_jacobian:
        exact, t_ex = _cold(lambda: load_model("spherical_rrp").equations.ode(jacobian="exact"))
        row("one-time C compilation of the RHS with its exact Jacobian", t_ex, "s",
            key="compile_ode_exact")
        from flexarm.runtime.codegen import wait_for_builds

        _, t_pd = _cold(lambda: (load_model("spherical_rrp").equations.point_derivatives(True),
                                 wait_for_builds()))
        row("one-time C compilation of the per-point derivatives (optimisation)", t_pd, "s",
            "built, generated and compiled in the background (-O0, then the plain flags; "
            "the two libraries at once), waited for", key="compile_point_derivatives")
    exact = eq.ode(jacobian="exact")  # from the warm cache
    if exact.is_a("External"):
        raw = exact.jacobian()
        Z = np.zeros((2 * model.nq, N))
        row("exact Jacobian, compiled C (one call)", _per_evaluation(raw, (X, U, P, Z), repeat, N),
            "us", key="jacobian_exact")
        row("exact Jacobian as the integrators call it (MX AD over it)",
            _per_evaluation(_jacobian_of(exact, model), (X, U, P), repeat, N), "us",
            key="jacobian_exact_mx")
    stiff = eq.ode(jacobian="stiff")
    if stiff.is_a("External"):
        row("stiff part of the Jacobian (the default Newton matrix), compiled, as called",
            _per_evaluation(_jacobian_of(stiff, model), (X, U, P), repeat, N), "us",
            "M, stiffness, damping exact; velocity terms left out", key="jacobian_stiff")


def bench_modes(repeat, compile_jacobian):
    """Growth with the modes of link 3 (bending per plane, torsion; Gauss-Legendre nodes
    2 n + 4, the least the model file accepts, 8 for (2,2)): building, the cold compilation,
    the RHS and its Jacobians, and the paper's PTP; the growth exponents in the number of
    coordinates (least squares in log-log)."""
    say("growth with modes (spherical_rrp, link 3; per evaluation over 1,000 states)")
    sizes, rhs_us, ptp_s = [], [], []
    for b, t in ((2, 2), (4, 4), (8, 8)):
        tag = f"modes_{b}_{t}"
        ov = {"link3.modes.bending": b, "link3.modes.torsion": t,
              "link3.quadrature": max(8, 2 * max(b, t) + 4)}  # the least the file allows
        t0 = time.perf_counter()
        model = load_model("spherical_rrp", ov)
        model.equations
        row(f"({b},{t}) modes, nq {model.nq}: build", time.perf_counter() - t0, "s",
            key=f"{tag}_build")
        fd, t_c = _cold(lambda: load_model("spherical_rrp", ov).equations.ode(
            jacobian="differences"))
        row(f"  ({b},{t}): cold compilation of the RHS", t_c, "s",
            f"{model.equations.ode(compiled=False).n_instructions()} instructions (VM)",
            key=f"{tag}_compile")
        _, t_s = _cold(lambda: load_model("spherical_rrp", ov).equations.ode(jacobian="stiff"))
        row(f"  ({b},{t}): cold compilation with the stiff Newton matrix", t_s, "s",
            "what a first simulation compiles", key=f"{tag}_compile_stiff")
        X, U, P = _states(model, 1000)  # fd: loaded from the cold cache (still mapped)
        rhs = _per_evaluation(fd, (X, U, P), repeat, 1000)
        row(f"  ({b},{t}): RHS, compiled", rhs, "us", key=f"{tag}_rhs")
        row(f"  ({b},{t}): Jacobian by differences", _per_evaluation(
            _jacobian_of(fd, model), (X, U, P), repeat, 1000), "us", key=f"{tag}_jacobian_fd")
        stiff = model.equations.ode(jacobian="stiff")
        row(f"  ({b},{t}): stiff Newton matrix (the default), as called", _per_evaluation(
            _jacobian_of(stiff, model), (X, U, P), repeat, 1000), "us",
            key=f"{tag}_jacobian_stiff")
        if compile_jacobian:
            exact = model.equations.ode(jacobian="exact")
            if exact.is_a("External"):
                row(f"  ({b},{t}): exact Jacobian, compiled", _per_evaluation(
                    exact.jacobian(), (X, U, P, np.zeros((2 * model.nq, 1000))), repeat, 1000),
                    "us", key=f"{tag}_jacobian_exact")
        _, ctrl, spec = build_ptp("spherical_rrp", "lqi_paper", ov)
        wall, res = _ptp_wall(model, ctrl, spec, repeat)
        row(f"  ({b},{t}): PTP centred, CVODES", wall, "s",
            f"{res.stats['nsteps']} steps, status {res.status}", key=f"{tag}_ptp")
        sizes.append(model.nq)
        rhs_us.append(rhs)
        ptp_s.append(wall)
    slope = np.polyfit(np.log(sizes), np.log(rhs_us), 1)[0]
    row("RHS cost growth exponent in nq (log-log fit)", slope, "", key="modes_rhs_growth_exponent")
    slope = np.polyfit(np.log(sizes), np.log(ptp_s), 1)[0]
    row("PTP wall growth exponent in nq (log-log fit)", slope, "", key="modes_ptp_growth_exponent")


def bench_ptp(repeat):
    say("ptp (the paper's 5-s manoeuvre, rtol 1e-6, atol 1e-8; compilation excluded)")
    cases = [("centred", {}), ("offset", {"payload.offset": [-0.0707, -0.0707, 0.0]})]
    for label, ov in cases:
        model, ctrl, spec = build_ptp("spherical_rrp", "lqi_paper", ov)
        for integ in ("cvodes", "idas"):
            for jac in ("stiff", "exact", "differences"):
                default = jac == DEFAULT_JACOBIAN[integ]
                wall, res = _ptp_wall(model, ctrl, spec, repeat, integrator=integ,
                                      jacobian=jac)
                st = res.stats
                row(f"PTP {label}, {integ.upper()}, Jacobian {jac}"
                    + (" (default)" if default else ""), wall, "s",
                    f"{st['nsteps']} steps, {st['nniters']} Newton iterations, "
                    f"{st['nncfails']} convergence / {st['netfails']} error failures, "
                    f"{st['njevals']} Jacobians ({st['jacobian_s']:.3f} s), status {res.status}",
                    key=f"ptp_{label}_{integ}" + ("" if default else f"_{jac}"))
    model, ctrl, spec = build_ptp("spherical_rrp", "lqi_paper", {"link3.structural_damping": 0.0})
    for method in (None, "bdf"):  # the default (Adams for undamped modes), and BDF
        wall, res = _ptp_wall(model, ctrl, spec, repeat, method=method)
        st = res.stats
        row(f"PTP centred, CVODES, link3.structural_damping = 0, {st['method']}"
            + (" (default)" if method is None else ""), wall, "s",
            f"{st['nsteps']} steps, {st['njevals']} Jacobians ({st['jacobian_s']:.2f} s), "
            f"status {res.status}",
            key="ptp_centred_undamped_cvodes" + ("" if method is None else f"_{method}"))
    bench_controllers(repeat)


def bench_urdf(repeat):
    say("urdf (ur5_flexible: the UR5's URDF, forearm an aluminium tube, 11 coordinates)")
    row("build ur5_flexible (URDF + energies + Lagrange + Functions)",
        median_time(lambda: load_model("ur5_flexible").equations, repeat), "s",
        key="urdf_build")
    fd, t_fd = _cold(lambda: load_model("ur5_flexible").equations.ode(jacobian="differences"))
    row("ur5_flexible: one-time C compilation of the RHS (cold cache)", t_fd, "s",
        key="urdf_compile_ode")
    model = load_model("ur5_flexible")
    N = 1000
    X, U, P = _states(model, N)
    if fd.is_a("External"):
        row("ur5_flexible: explicit RHS, compiled C", _per_evaluation(fd, (X, U, P), repeat, N),
            "us", "per evaluation over a map of 1,000 states", key="urdf_rhs_compiled")
    model, ctrl, spec = build_ptp("ur5_flexible", "lqi_ur5_flexible")
    wall, res = _ptp_wall(model, ctrl, spec, repeat)
    st = res.stats
    row("ur5_flexible: 3-s PTP (lqi_ur5_flexible), CVODES default", wall, "s",
        f"{st['nsteps']} steps, {st['njevals']} Jacobians, status {res.status}",
        key="urdf_ptp")
    try:
        import pinocchio as pin
    except ImportError:
        say("  (Pinocchio is not installed: pip install pin for the rigid comparison)")
        return
    from flexarm.runtime.resources import bundled_dir

    urdf = bundled_dir("models") / "ur5.urdf"
    rigid = load_model(urdf)
    ode = rigid.equations.ode(jacobian="differences")
    pm = pin.buildModelFromUrdf(str(urdf))
    data = pm.createData()
    X, U, P = _states(rigid, N)
    n, p = rigid.nq, P[:, 0]
    t_flex = t_pin = 0.0
    worst = 0.0
    for _ in range(repeat):
        for k in range(N):
            x, u = X[:, k], U[:, k]
            t = time.perf_counter()
            xdot = np.asarray(ode(x, u, p)).ravel()
            t_flex += time.perf_counter() - t
            t = time.perf_counter()
            qdd = pin.aba(pm, data, x[:n], x[n:], u)
            t_pin += time.perf_counter() - t
            worst = max(worst, np.max(np.abs(xdot[n:] - qdd)) / np.max(np.abs(qdd)))
    calls = repeat * N
    row("ur5 rigid: compiled RHS, one call from Python", t_flex / calls * 1e6, "us",
        "CasADi Function call: numpy -> DM -> C -> DM -> numpy", key="urdf_rigid_rhs_call")
    row("ur5 rigid: Pinocchio ABA, one call from Python", t_pin / calls * 1e6, "us",
        f"same states, same loop; largest relative difference of qdd {worst:.1e}",
        key="urdf_rigid_aba_call")
    if ode.is_a("External"):
        row("ur5 rigid: compiled RHS per evaluation over a map of 1,000 states",
            _per_evaluation(ode, (X, U, P), repeat, N), "us", "no Python per call",
            key="urdf_rigid_rhs_mapped")


def bench_controllers(repeat):
    """The controller layer on the paper's 5-s PTP: continuous laws compiled into the ODE,
    and a 1-kHz sampled law (a CVODES call per sample)."""
    import flexarm

    say("controllers (the paper's 5-s PTP, rtol 1e-6, atol 1e-8)")
    model, lqi, spec = build_ptp("spherical_rrp", "lqi_paper")
    runs = [("LQI step, continuous law", "ptp_lqi_continuous", lqi),
            ("LQI step, sampled at 1 kHz (zero-order hold)", "ptp_lqi_sampled_1khz",
             lqi.sampled(1e-3))]
    for name in ("lqi_zvd", "lqr_flexible", "lqg_strain", "pd_gravity", "mpc_paper"):
        c = flexarm.controller_from_spec(model, flexarm.load_controller(name))
        kind = "sampled" if c.sample_time else "continuous"
        runs.append((f"{name} (file), {kind} law", f"ptp_{name}", c))
    for label, key, ctrl in runs:
        wall, res = _ptp_wall(model, ctrl, spec, repeat)
        cs = res.stats.get("controller_stats")
        extra = (f", {cs['law_calls']} law calls, law max {1e3 * cs['max_solve_s']:.2f} ms"
                 if cs else "")
        row(label, wall, "s",
            f"{res.stats['nsteps']} steps{extra}, status {res.status}", key=key)
        if cs:
            row(f"  {label}: law per sample, median", 1e3 * cs["median_solve_s"], "ms",
                f"max {1e3 * cs['max_solve_s']:.3f} ms, sample time {1e3 * cs['sample_time']:g} ms",
                key=f"{key}_law_median")


def bench_optimize(repeat, robust=False):
    from flexarm.studies.optimal_ptp import run_optimal_ptp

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
    from flexarm.studies.ptp import build_ptp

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
    """The robust-design rows: the offset payload (continuation in the offset), closed-loop robust
    designs over 2 and 5 payloads, and the minimum-time move with a bound on its residual
    (each one run: minutes each)."""
    from flexarm.studies.optimal_ptp import run_optimal_ptp
    from flexarm.optimize.verify import track, verify

    say("optimize beyond one nominal payload (paper PTP, N = 100, T = 1.5 s; one run each)")
    off = run_optimal_ptp(T=1.5, N=100, overrides={"payload.offset": list(OFFSETS[1])})
    s = off.summary
    # run_optimal_ptp's default for an offset payload: continuation from the centred design
    row("offset payload, continuation in the offset (IPOPT)", s["solve_s"], "s",
        f"{s['nlp_iterations']} iterations, {s['status']}: {s['nlp_message'][:40]}",
        key="optimize_offset_default_s")
    centred = run_optimal_ptp(T=1.5, N=100)
    arm_off, ctrl_off, _ = build_ptp(overrides={"payload.offset": list(OFFSETS[1])})
    tracked = track(arm_off, ctrl_off, centred.trajectory, own_equilibria=True)
    from optimise_ptp import robust_design

    for k in (2, 5):
        # 2: as scripts/optimise_ptp.py --robust (every LQI holding its payload at T); 5: the
        # others pay for what is left to settle instead ("held" stalls on 5: its hard rows are
        # nearly dependent), capped at 150 iterations
        r = robust_design(centred.trajectory, OFFSETS[:k],
                          ipopt_options={"ipopt.max_iter": 150} if k > 2 else None,
                          end_rest="held" if k == 2 else "nominal")
        s = r.summary
        worst = max(c["residual_tip"]["v"] for c in s.get("case_results", [])) \
            if s.get("case_results") else float("nan")
        row(f"closed-loop robust design, {k} payloads (IPOPT)", s["solve_s"], "s",
            f"{s['nlp_iterations']} iterations, {s['status']}, end_rest {s['end_rest']}; "
            f"target {60 if k == 2 else 180} s", key=f"optimize_robust{k}_s")
        row(f"  worst replay residual v over the {k} payloads", worst, "m",
            key=f"optimize_robust{k}_residual_v_m")
        if k == 2 and r.verifications:
            ours = r.verifications[1].replay.metrics["residual_tip"]
            theirs = tracked.metrics["residual_tip"]
            for f in ("u", "v", "phi"):
                row(f"  offset case: centred design tracked by the LQI / robust, {f}",
                    theirs[f] / ours[f], "x", "above 1: the robust design rings less",
                    key=f"optimize_robust2_gain_{f}")
    # the chain of scripts/minimum_time_ptp.py (fixed T, free T at N = 50, free T at N = 100)
    from minimum_time_ptp import minimum_time_design

    arm, ctrl, spec = build_ptp()
    solves, _ = minimum_time_design(arm, spec, 100, 1e-4, progress=False)
    fast = solves[-1][1]
    check = verify(arm, fast, ctrl)
    row("minimum-time move, residual energy <= 1e-4 J (IPOPT, 3 solves)",
        sum(t.solve_s for _, t, _ in solves), "s",
        f"T* = {fast.T:.5g} s, " + " + ".join(str(t.iterations) for _, t, _ in solves)
        + f" iterations, {check.status}", key="optimize_min_time_s")
    row("  its horizon T*", fast.T, "s", key="optimize_min_time_T_s")
    row("  its replay residual v", check.replay.metrics["residual_tip"]["v"], "m",
        key="optimize_min_time_residual_v_m")


def bench_identify():
    from flexarm import identify

    say("identify (the paper's arm, 3-s closed-loop PTP at 500 Hz, three payload parameters)")
    truth = {"payload.mass": 0.35, "payload.offset.x": -0.0707, "payload.offset.y": -0.0707}
    arm, ctrl, spec = build_ptp("spherical_rrp", "lqi_paper", truth)
    dt = 0.002
    res = simulate(arm, spec["start"], 3.0, dt, controller=ctrl.sampled(dt),
                   outputs=["u", "v", "phi"])
    rng = np.random.default_rng(7)
    data = {"t": res.t}
    for j, name in enumerate(arm.joint_names):
        data[name] = res.q[:, j] + rng.normal(0, 1e-5, res.t.size)
        data[f"tau_{name}"] = res.tau[:, j]
    for s in ("u", "v", "phi"):
        data[s] = res.outputs[s] + rng.normal(0, 1e-5, res.t.size)
    nominal = load_model("spherical_rrp")
    identify(nominal, {k: v[:300] for k, v in data.items()}, list(truth))  # compile, cached
    r = identify(nominal, data, list(truth))
    text = ", ".join(f"{k} {r.estimates[k]:.5g} +/- {r.std[k]:.2g} (true {v:g})"
                     for k, v in truth.items())
    row("3 payload parameters, 1501 samples (Levenberg-Marquardt)", r.solve_s, "s",
        f"{r.iterations} iterations "
        f"({'+'.join(str(s['iterations']) for s in r.info['stages'])} over "
        f"{'/'.join(str(s['samples']) for s in r.info['stages'])} samples), {r.status}; "
        f"{text}; target 30 s", key="identify_paper_3_params_s")
    row("  its iterations", r.iterations, "", key="identify_paper_3_params_iterations")
    worst = max(abs(r.estimates[k] - v) / r.std[k] for k, v in truth.items())
    row("  largest estimate error", worst, "std", "within 3: the standard errors hold",
        key="identify_paper_3_params_error_std")


BUNDLED = ("spherical_rrp", "planar_rp", "revolute_prismatic", "two_link_flexible",
           "three_r_forearm", "ur5_flexible")
#: Payload offsets of the paper's arm (m), centre and corners of a 0.1 m box in x, y (the
#: test's, tests/test_optimize_any_arm.py).
BOX_OFFSETS = ([0.0, 0.0, 0.0], [-0.05, -0.05, 0.0], [0.05, -0.05, 0.0], [-0.05, 0.05, 0.0],
           [0.05, 0.05, 0.0])


def _cli_optimize(cache, args=()):
    """Wall time and JSON summary of ``flexarm optimize`` (a subprocess: imports, derivation,
    compilation, solve, replay and files all counted) with the compile cache ``cache``."""
    import json
    import subprocess

    with tempfile.TemporaryDirectory() as out:
        t = time.perf_counter()
        done = subprocess.run([sys.executable, "-m", "flexarm.cli", "optimize", "--json",
                               "--out", out, *args], env=dict(os.environ, FLEXARM_CACHE=cache),
                              capture_output=True, text=True, check=False)
        wall = time.perf_counter() - t
    try:
        summary = json.loads(done.stdout)
    except ValueError:
        summary = {"status": f"exit {done.returncode}", "nlp_iterations": -1}
    return wall, summary


def bench_first_run():
    """``flexarm optimize`` on the paper's PTP (N = 100) from an empty compile cache, then
    again from the cache it left (after its background builds ended): the first run's cost."""
    from pathlib import Path

    say("flexarm optimize: first run (empty cache) and warm run, the paper's PTP, N = 100")
    with tempfile.TemporaryDirectory() as cache:
        load = os.getloadavg()[0]
        cold, first = _cli_optimize(cache)
        t = time.perf_counter()
        while list(Path(cache).glob("*.lock")):  # the detached builders for the next runs
            time.sleep(0.5)
        background = time.perf_counter() - t
        warm, again = _cli_optimize(cache)
        load_after = os.getloadavg()[0]
    # the NLP's optimum (the replays differ in the last bits: the first run's replay ODE is
    # built with the plain flags, later ones with the fast flags)
    same = (first.get("nlp_iterations") == again.get("nlp_iterations")
            and first.get("peak_tau") == again.get("peak_tau"))
    row("first run, empty cache (wall, everything)", cold, "s",
        f"{first.get('status')}, {first.get('nlp_iterations')} iterations; load "
        f"{load:.1f}", key="optimize_first_run_cold_s")
    row("  background builds still running after it", background, "s",
        "the -O0 and plain libraries for the next runs", key="optimize_first_run_background_s")
    row("warm run, from the cache it left", warm, "s",
        f"{again.get('status')}, {again.get('nlp_iterations')} iterations; load "
        f"{load_after:.1f}", key="optimize_first_run_warm_s")
    row("  cold / warm", cold / warm, "x", "target at most 2",
        key="optimize_first_run_ratio")
    row("  same optimum (iterations, peak inputs) cold and warm", int(same), "",
        key="optimize_first_run_same")
    row("  load average (1 min) before the cold run", load, "",
        key="optimize_first_run_load")


def bench_optimize_any():
    """Convergence from the default guess on every bundled model and five offsets."""
    from flexarm.optimize import optimize_ptp

    say("optimisation on every bundled model (T = 1 s, default guess)")
    for name in BUNDLED:
        model, _, spec = build_ptp(name, None)
        for N in (20, 100):
            traj = optimize_ptp(model, spec["start"], spec["target"], T=1.0, N=N)
            row(f"{name} N={N} iterations", traj.iterations, "",
                key=f"optimize_{name}_N{N}_iterations")
            row(f"{name} N={N} solve", traj.solve_s, "s", traj.message,
                key=f"optimize_{name}_N{N}_solve_s")
            row(f"{name} N={N} converged", int(traj.status == "ok"), "",
                key=f"optimize_{name}_N{N}_converged")
            row(f"{name} N={N} attempts", len(traj.attempts), "",
                key=f"optimize_{name}_N{N}_attempts")
    model, _, spec = build_ptp("spherical_rrp", "lqi_paper")
    converged = 0
    for offset in BOX_OFFSETS:
        traj = optimize_ptp(model.with_overrides({"payload.offset": offset}), spec["start"],
                            spec["target"], T=1.5, N=100)
        converged += traj.status == "ok"
    row("offsets converged from the default guess (of 5)", converged, "",
        key="optimize_offsets_converged")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--only", default="model,modes,ptp,urdf,sweep,optimize,identify",
                        help="comma-separated sections: model, modes, ptp, urdf, sweep, "
                             "sweep1000, optimize, optimize_any, first_run, identify")
    parser.add_argument("--repeat-optimize", type=int, default=1,
                        help="runs of the optimisation row (default 1: it takes about a minute)")
    parser.add_argument("--robust", action="store_true",
                        help="also the optimisation rows beyond one payload (offset payload by "
                             "continuation, closed-loop robust 2 and 5 payloads, minimum "
                             "time): about 15 min")
    parser.add_argument("--compile-jacobian", action="store_true",
                        help="also time the cold compilations of the exact Jacobian and of "
                             "the per-point derivatives, and the exact Jacobian of every "
                             "mode count (minutes)")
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
    if "modes" in only:
        bench_modes(args.repeat, args.compile_jacobian)
    if "ptp" in only:
        bench_ptp(args.repeat)
    if "urdf" in only:
        bench_urdf(args.repeat)
    if "identify" in only:
        bench_identify()
    if "optimize" in only:
        bench_optimize(args.repeat_optimize, args.robust)
    if "optimize_any" in only:
        bench_optimize_any()
    if "first_run" in only:
        bench_first_run()
    if only & {"sweep", "sweep1000"}:
        from bench_sweep import bench_sweep, bench_sweep_1000  # noqa: PLC0415

        if "sweep" in only:
            bench_sweep(row, args.repeat, say)
        if "sweep1000" in only:
            bench_sweep_1000(row, say)
    if args.json:
        import json

        print(json.dumps({"cores": os.cpu_count(), "repeat": args.repeat,
                          **{key: value for key, _, value, _, _ in ROWS},
                          "notes": {key: note for key, _, _, _, note in ROWS if note}}))
    return 0


if __name__ == "__main__":
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    sys.exit(main())
