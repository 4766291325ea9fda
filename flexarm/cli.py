"""The ``flexarm`` command line.

Every error that comes from bad input is printed as one sentence (``flexarm: error: ...``)
with a non-zero exit status, and no traceback.
"""

import argparse
import os
import sys
from pathlib import Path

import numpy as np

from . import __version__
from .errors import FlexarmError, StateError
from .modeling.spec import parse_value

__all__ = ["build_parser", "main"]

MAX_INTERVALS = 2000  # --N x models of an optimisation: about 4.3 GiB of NLP at most
# NLP memory per interval and model: the slope over N of the peak resident memory after one
# IPOPT iteration on the paper's arm (9 coordinates, Radau collocation, pointwise
# derivatives), the largest bundled problem per interval
BYTES_PER_INTERVAL = 2.2 * 2**20


class _Given(argparse.Action):
    """Store the value and note that the option was given (its default was not taken)."""

    def __call__(self, parser, namespace, values, option_string=None):
        setattr(namespace, self.dest, values)
        setattr(namespace, f"{self.dest}_given", True)


def _add_model_args(p):
    p.add_argument("--model", default="spherical_rrp", action=_Given,
                   help="model TOML path or bundled model name (default: spherical_rrp)")
    p.set_defaults(model_given=False)
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a model key, value parsed as TOML, e.g. "
                        "--set payload.offset=[-0.0707,-0.0707,0] (repeatable)")


def _overrides(args):
    return _key_values(args.overrides, "--set")


def _warm_start(items):
    return None if items is None else _key_values(items, "--warm-start")


def _key_values(items, option, unique=False):
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise FlexarmError(f"{option} takes KEY=VALUE, got {item!r}.")
        if unique and key.strip() in out:
            raise FlexarmError(f"{option} names {key.strip()} twice in one case; give each key "
                               "once.")
        out[key.strip()] = parse_value(value.strip())
    return out


def _load(args):
    from .modeling.model import load_model

    return load_model(args.model, _overrides(args))


def _resolve_controller(args):
    """``--controller`` as given, or the bundled controller file whose ``model`` key names the
    chosen model (its file's ``name``)."""
    if args.controller is not None:
        return args.controller
    from .runtime.resources import controller_for
    from .modeling.spec import read_model_file

    _, clean, _ = read_model_file(args.model, _overrides(args))
    args.controller = controller_for(clean["name"])
    return args.controller


def _default_q(model):
    q = np.zeros(model.nq)
    for joint, link in zip(model.chain.joints, model.chain.links):
        if joint.type == "prismatic":
            q[link.index] = link.length / 2
    return q


def _q_arg(model, values):
    if values is None:
        return _default_q(model)
    q = model.check_q(values, "--q")
    problem = model.deformation_problem(q)
    if problem is not None:  # a configuration the equations do not describe
        raise StateError(f"--q: {problem}.")
    return q


def _print_json(obj):
    from .runtime.io import dumps_json

    print(dumps_json(obj))  # strict JSON: a non-finite number is null, never NaN/Infinity


def cmd_fk(args):
    model = _load(args)
    q = _q_arg(model, args.q)
    frames = model.frames(q)
    if args.json:
        named = {k: v.tolist() for k, v in frames.items() if k != "tip"}
        _print_json({"model": model.name, "q": dict(zip(model.coordinates, q.tolist())),
                     "tip": frames["tip"].tolist(), "frames": named})
        return 0
    np.set_printoptions(precision=6, suppress=True)
    print(f"{model.name}: q = " + ", ".join(f"{n}={v:g}" for n, v in zip(model.coordinates, q)))
    for name, T in frames.items():
        print(f"frame {name}:\n{T}")
    return 0


def cmd_modes(args):
    model = _load(args)
    q = _q_arg(model, args.q)
    f = model.natural_frequencies(q)
    if args.json:
        _print_json({"model": model.name, "q": dict(zip(model.coordinates, q.tolist())),
                     "frequencies_hz": f.tolist()})
        return 0
    print(f"{model.name}: natural frequencies with the joints locked, about the static "
          f"deflection at q = ({', '.join(f'{v:g}' for v in q[: model.ntau])})")
    for k, v in enumerate(f, 1):
        print(f"  mode {k}: {v:10.3f} Hz")
    return 0


def cmd_demo(args):
    from .studies.plots import plot_arm_shapes

    model = _load(args)
    q = _default_q(model)
    for j, joint in enumerate(model.chain.joints):
        if joint.type == "revolute":
            q[j] = 0.5  # rad: a pose off the zero configuration, every joint turned
    for link in model.chain.links:  # a visible first-mode deflection of each flexible link
        for seg in link.segments[:1]:
            if seg.n:
                q[seg.offset] = 0.1 * link.length
    out = Path(args.out)
    path = plot_arm_shapes(model, q, out / f"{model.name}_shapes.png")
    print(f"wrote {path}")
    return 0


def _finite_list(values, what):
    arr = np.asarray(values, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise FlexarmError(f"{what} has a non-finite value.")
    return arr.tolist()


def cmd_ptp(args):
    from .runtime.io import check_writable_dir
    from .simulation.metrics import TIP_UNITS
    from .studies.plots import animate_arm, plot_joints_and_inputs, plot_tip_histories
    from .studies.ptp import run_ptp

    overrides = _overrides(args)
    if args.offset is not None:
        overrides["payload.offset"] = _finite_list(args.offset, "--offset")
    if args.tf is not None and not (np.isfinite(args.tf) and args.tf > 0):
        raise FlexarmError(f"--tf must be a positive number of seconds, got {args.tf}.")
    out = check_writable_dir(args.out)  # created by the first file written
    _resolve_controller(args)
    model, ctrl, res = run_ptp(args.model, args.controller, overrides, args.tf, args.integrator)
    res.save(out / "ptp.npz", csv_too=args.csv)
    label = model.name + ("" if not model.overrides else " with " + ", ".join(
        f"{k} = {v}" for k, v in model.overrides.items()))
    fields = model.tip_fields()
    plot_tip_histories({label: res}, out / "tip.png", fields=fields,
                       title=f"{model.name}: tip deformation ({Path(str(args.controller)).stem})")
    plot_joints_and_inputs({label: res}, out / "joints.png")
    if not args.no_animation:
        animate_arm(model, res, out / "arm.gif")
    summary = res.summary()
    for k in ("peak_tip", "final_tip", "rms_tip"):  # by the model file's field names
        summary[k] = {f["name"]: summary[f"{k}_{f['key']}_{TIP_UNITS[f['key']]}"]
                      for f in fields}
    summary["peak_tau"], summary["saturated_s"] = res.stats["peak_tau"], res.stats["saturated_s"]
    keys = ("status", "message", "wall_s", "final_q", "max_r", "peak_tip", "final_tip", "rms_tip",
            "peak_tau", "saturated_s")
    if args.json:
        extra = {"out": str(out)}
        if "controller_stats" in res.stats:
            extra["controller_stats"] = res.stats["controller_stats"]
        _print_json({k: summary[k] for k in keys if k in summary} | extra)
    else:
        print(f"{model.name}: {res.status} ({res.message}); simulated in {res.wall_s:.3f} s "
              f"({res.stats['nsteps']} steps); results in {out}")
        for k in ("peak_tip", "final_tip", "rms_tip"):
            v = summary[k]
            print(f"  {k}: " + ", ".join(
                f"{f['name']} ({f['short']}) = {v[f['name']]:.4e} "
                f"{'rad' if f['key'] == 'phi' else 'm'}" for f in fields))
    return 0 if res.status == "ok" else 1


def cmd_compare(args):
    from .studies.compare import compare

    overrides = _overrides(args)
    if args.tf is not None and not (np.isfinite(args.tf) and args.tf > 0):
        raise FlexarmError(f"--tf must be a positive number of seconds, got {args.tf}.")
    if args.move_time is not None and not (np.isfinite(args.move_time) and args.move_time > 0):
        raise FlexarmError(f"--move-time must be a positive number of seconds, got "
                           f"{args.move_time}.")
    if args.controller is None:
        _resolve_controller(args)
        args.controller = [args.controller]
    controllers = args.controller
    result = compare(args.model, controllers, tf=args.tf, out=args.out, move_time=args.move_time,
                     overrides=overrides, start=args.start, progress=not args.json)
    rows = result["rows"]
    failed = [r for r in rows if r["status"] != "ok"]
    if args.json:
        _print_json({"model": args.model, "task": result["task"], "start": result["start"],
                     "move_time": result["move_time"], "out": str(args.out),
                     "files": result["files"], "rows": rows})
    else:
        print(f"{len(rows)} controllers on {args.model}; residual after {result['move_time']:g} s; "
              f"table in {Path(args.out) / 'comparison.md'}")
        names = result["tip_names"]
        for r in rows:
            res = [r[f"residual_tip_{n}_{'rad' if k == 'phi' else 'm'}"] for k, n in names]
            text = ", ".join("-" if not np.isfinite(x) else f"{x:.3e}" for x in res)
            why = "" if r["status"] == "ok" else f" ({r['message']})"
            print(f"  {r['controller']}: {r['status']}{why}; residual "
                  f"{', '.join(n for _, n in names)} = {text}")
    return 0 if not failed else 1


def cmd_sweep(args):
    from .studies.sweep import cases_from_csv, grid_cases, parse_grid, sweep

    if bool(args.grid) == bool(args.cases):
        raise FlexarmError("give either --grid (one or more) or --cases FILE.csv.")
    if args.max_cases < 1:
        raise FlexarmError(f"--max-cases must be at least 1, got {args.max_cases}.")
    if args.grid:
        grid = {}
        for spec in args.grid:
            key, values = parse_grid(spec, max_cases=args.max_cases)
            if key in grid:
                raise FlexarmError(f"--grid names {key} twice.")
            grid[key] = values
        cases = grid_cases(grid, max_cases=args.max_cases)
    else:
        cases = cases_from_csv(args.cases)
    base = _overrides(args)
    if base:
        cases = [{**base, **c} for c in cases]
    if args.workers is not None and args.workers < 1:
        raise FlexarmError(f"--workers must be at least 1, got {args.workers}.")
    for name in ("tf", "dt"):
        v = getattr(args, name)
        if v is not None and not (np.isfinite(v) and v > 0):
            raise FlexarmError(f"--{name} must be a positive number of seconds, got {v}.")
    executor = "dask" if (args.dask_scheduler or args.dask_local) else "process"
    _resolve_controller(args)
    rows = sweep(args.model, args.controller, cases, args.out, workers=args.workers,
                 executor=executor, scheduler=args.dask_scheduler, dask_local=args.dask_local,
                 tf=args.tf, dt=args.dt, integrator=args.integrator, progress=not args.json,
                 reuse_any=args.reuse_any, max_cases=args.max_cases, wait=args.wait,
                 metric=args.metric)
    failed = [r for r in rows if r["status"] != "ok"]
    reused = sum(1 for r in rows if r.get("reused"))
    if args.json:
        _print_json({"cases": len(rows), "failed": len(failed), "reused_other_recipe": reused,
                     "out": args.out, "summary": str(Path(args.out) / "summary.csv"),
                     "rows": rows})
    else:
        extra = f", {reused} reused from another recipe (--reuse-any)" if reused else ""
        print(f"{len(rows)} cases, {len(failed)} not ok{extra}; summary in "
              f"{Path(args.out) / 'summary.csv'}")
        for r in failed:
            print(f"  {r['case_id']} {r['overrides']}: {r['status']}: {r['message']}")
    return 1 if failed and not args.allow_failures else 0


def cmd_identify(args):
    from .studies.identify import identify

    model = _load(args)
    bounds = {}
    for item in args.bounds:
        key, sep, span = item.partition("=")
        low, colon, high = span.partition(":")
        try:
            if not (sep and colon and key):
                raise ValueError
            bounds[key.strip()] = (float(low), float(high))
        except ValueError:
            raise FlexarmError(f"--bounds takes KEY=LOW:HIGH, got {item!r}.") from None
    result = identify(model, args.data, args.estimate, bounds=bounds or None,
                      sensors=args.sensors)
    files = result.save(args.out) if args.out else {}
    if args.json:
        _print_json({"status": result.status, "estimates": result.estimates, "std": result.std,
                     "residual_rms": result.residual_rms, "iterations": result.iterations,
                     "solve_s": result.solve_s, "files": files})
    else:
        for key in result.keys:
            print(f"{key} = {result.estimates[key]:.6g} +/- {result.std[key]:.2g} "
                  f"(start {result.start[key]:.6g})")
        print(f"{result.status}; {result.iterations} iterations, {result.solve_s:.1f} s"
              + (f"; files in {args.out}" if args.out else ""))
    return 0 if result.status == "ok" else 1


def _weights(items):
    from dataclasses import fields

    from .optimize import Objective

    names = [f.name for f in fields(Objective) if f.name != "terms"]  # weights only
    out = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or key not in names:
            raise FlexarmError(f"--objective takes NAME=WEIGHT with NAME one of {', '.join(names)}, "
                               f"got {item!r}.")
        try:
            w = float(value)
        except ValueError:
            raise FlexarmError(f"--objective {key} must be a number, got {value!r}.") from None
        if not (np.isfinite(w) and w >= 0):
            raise FlexarmError(f"--objective {key} must be a finite number >= 0, got {value}.")
        out[key] = w
    return Objective(**out)


def _positive_list(values, what, n):
    if values is None:
        return None
    arr = np.asarray(values, dtype=float)
    if arr.size != n or not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise FlexarmError(f"{what} needs {n} positive numbers, got {values}.")
    return tuple(arr.tolist())


def cmd_optimize(args):
    from .runtime.io import RunLock, ensure_dir, remove_stale_temporaries
    from .studies.optimal_ptp import run_optimal_ptp, write_results
    from .optimize import END_RESTS, LOOPS, Limits
    from .modeling.spec import read_model_file

    overrides = _overrides(args)
    if args.robust is not None and args.robust not in ("mean", "worst"):
        raise FlexarmError(f"--robust takes 'mean' or 'worst', got {args.robust!r}.")
    if args.robust is not None and len(args.offset or []) + len(args.case or []) < 2:
        raise FlexarmError("--robust sets the vibration term over the cases of a robust "
                           "design: it needs two or more cases (--offset or --case).")
    offsets = [_finite_list(o, "--offset") for o in (args.offset or [])]
    if offsets and args.case:
        raise FlexarmError("give the cases of a robust design either as --offset or as --case, "
                           "not both.")
    cases = [{"payload.offset": o} for o in offsets] or \
        [_key_values(items, "--case", unique=True) for items in args.case or []]
    if len(cases) == 1:  # one case: a single design on that model
        overrides.update(cases[0])
    cases = cases if len(cases) > 1 else None
    if args.T == "free":
        T = None
    else:
        try:
            T = float(args.T)
        except ValueError:
            raise FlexarmError(f"--T takes seconds or 'free', got {args.T!r}.") from None
        if not (np.isfinite(T) and T > 0):
            raise FlexarmError(f"--T must be a positive number of seconds, got {args.T}.")
    if args.N < 2:
        raise FlexarmError(f"--N must be at least 2 intervals, got {args.N}.")
    if args.loop not in (None, *LOOPS):
        raise FlexarmError(f"--loop takes one of {', '.join(map(repr, LOOPS))}, got "
                           f"{args.loop!r}.")
    if args.loop is not None and not args.closed_loop:
        raise FlexarmError("--loop sets where the LQI acts inside the NLP: it needs --closed-loop.")
    if args.end_rest not in (None, *END_RESTS):
        raise FlexarmError(f"--end-rest takes one of {', '.join(map(repr, END_RESTS))}, got "
                           f"{args.end_rest!r}.")
    if args.end_rest is not None and not args.closed_loop:
        raise FlexarmError("--end-rest sets what the LQIs inside the NLP do at T: it needs "
                           "--closed-loop.")
    n_models = len(cases or [None]) + (1 if args.warm_start else 0)
    if args.N * n_models > MAX_INTERVALS:
        raise FlexarmError(
            f"--N {args.N} over {n_models} model(s) needs about "
            f"{args.N * n_models * BYTES_PER_INTERVAL / 2**30:.3g} GiB for the NLP and its "
            f"derivatives (measured ~{BYTES_PER_INTERVAL / 2**20:.1f} MiB per interval); at most "
            f"{MAX_INTERVALS} intervals x models are accepted.")
    objective = _weights(args.objective)
    if T is None and objective.time == 0:
        raise FlexarmError("a free horizon (--T free) needs a time weight, e.g. --objective time=1.")
    limits = Limits()
    if args.tau_max is not None or args.rate_max is not None:
        _, clean, _ = read_model_file(args.model, overrides)
        nj = len(clean["joints"]["names"])
        for name, key in (("tau", "tau_max"), ("rate", "rate_max")):
            value = _positive_list(getattr(args, key), f"--{key.replace('_', '-')}", nj)
            if value is not None:
                setattr(limits, name, value)
    if args.tip_max is not None:
        limits.tip = _positive_list([args.tip_max], "--tip-max", 1)[0]
    if not (np.isfinite(args.hold) and args.hold > 0):
        raise FlexarmError(f"--hold must be a positive number of seconds, got {args.hold}.")
    _resolve_controller(args)  # reads the model file with the overrides: bad ones fail here
    for case in cases or []:  # and each case's, before any folder exists
        read_model_file(args.model, {**overrides, **case})
    out = ensure_dir(args.out)  # before the long solve: an unwritable folder fails now
    with RunLock(out, "optimisation").acquire(wait=args.wait):
        remove_stale_temporaries(out)  # the lock holder's to remove: no other run writes here
        result = run_optimal_ptp(args.model, args.controller, overrides, T=T, N=args.N,
                                 objective=objective, limits=limits, cases=cases,
                                 robust=args.robust or "mean", hold=args.hold,
                                 closed_loop=args.closed_loop, loop=args.loop or "sampled",
                                 end_rest=args.end_rest or "nominal",
                                 warm_start=_warm_start(args.warm_start),
                                 progress=not args.json, out=out)
        files = write_results(result, out)
    s = result.summary
    keys = ("status", "message", "T", "N", "solve_s", "nlp_iterations", "attempts", "failure",
            "residual_tip",
            "lqi_residual_tip", "tracking_residual_tip", "improvement", "peak_tip",
            "lqi_peak_tip", "peak_tau", "lqi_peak_tau")
    if args.json:
        _print_json({k: s.get(k) for k in keys} | {"cases": s.get("case_results", []),
                                                   "closed_loop": args.closed_loop,
                                                   "loop": s.get("loop"),
                                                   "end_rest": s.get("end_rest"),
                                                   "out": str(out), "files": files})
    else:
        print(f"{s['model']}: {s['status']} ({s['message']}); IPOPT {s['nlp_iterations']} "
              f"iterations in {s['solve_s']:.1f} s; results in {out}")
        if len(s.get("attempts") or []) > 1:
            print("  attempts: " + "; ".join(f"{a['what']} (N = {a['N']}): {a['return_status']}, "
                                             f"{a['iterations']} iterations, {a['solve_s']:.1f} s"
                                             for a in s["attempts"]))
        for k in ("residual_tip", "lqi_residual_tip"):
            v = s.get(k) or {}
            if all(isinstance(v.get(f), float) for f in ("u", "v", "phi")):
                print(f"  {k}: u = {v['u']:.3e} m, v = {v['v']:.3e} m, phi = {v['phi']:.3e} rad")
    return 0 if s["status"] == "ok" else 1


CONTROLLER_HELP = ("controller TOML path or bundled name (default: the bundled controller file "
                   "whose 'model' key names the model; flexarm list shows them)")


def cmd_check(args):
    from .modeling.check import check

    if args.model_file is not None and args.model_given:
        raise FlexarmError(f"check takes the model once: as MODEL ({args.model_file}) or as "
                           f"--model ({args.model}), not both.")
    report = check(args.model_file or args.model, _overrides(args))
    if args.json:
        _print_json(report.to_dict())
    else:
        print(report.text())
    return 0 if report.passed else 1


def cmd_list(args):
    from .runtime.resources import describe_bundled

    models, controllers = describe_bundled("models"), describe_bundled("controllers")
    if args.json:
        _print_json({"models": [{"name": n, "description": d} for n, d, _ in models],
                     "controllers": [{"name": n, "description": d, "model": m}
                                     for n, d, m in controllers]})
        return 0
    print("models (--model NAME):")
    for name, description, _ in models:
        print(f"  {name:24s} {description}")
    print("controller files (--controller NAME):")
    for name, description, model in controllers:
        print(f"  {name:24s} [{model or 'no model key'}] {description}")
    return 0


def build_parser():
    """The ``flexarm`` argument parser: every subcommand and flag (the CLI reference of the
    documentation is generated from it).

    Returns
    -------
    argparse.ArgumentParser
    """
    parser = argparse.ArgumentParser(
        prog="flexarm",
        description="Flexible robot manipulators by the structural flexibility matrix method.",
    )
    parser.add_argument("--version", action="version", version=f"flexarm {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    p = sub.add_parser("check", help="vet a model file: mass matrix, energy, rigid limit, modes, "
                                     "quadrature, static deflection, integrator advice")
    p.add_argument("model_file", nargs="?", metavar="MODEL",
                   help="model TOML path or bundled model name (or --model)")
    _add_model_args(p)
    p.add_argument("--json", action="store_true",
                   help='print {"checks": [{name, passed, value, limit, detail}, ...]}')
    p.set_defaults(func=cmd_check)
    p = sub.add_parser("list", help="the bundled models and controller files, with descriptions")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_list)
    p = sub.add_parser("fk", help="forward kinematics: the frames of a configuration")
    _add_model_args(p)
    p.add_argument("--q", type=float, nargs="+", metavar="Q",
                   help="generalised coordinates in the model's order (default: joints at zero, "
                        "prismatic joints mid-stroke, no deformation)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_fk)
    p = sub.add_parser("modes", help="natural frequencies of the flexible links, joints locked")
    _add_model_args(p)
    p.add_argument("--q", type=float, nargs="+", metavar="Q", help="configuration (as for fk)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_modes)
    p = sub.add_parser("ptp", help="point-to-point manoeuvre of the full nonlinear model with "
                                   "any controller file (lqi, lqr, pd, lqg, mpc)")
    _add_model_args(p)
    p.add_argument("--controller", default=None, help=CONTROLLER_HELP)
    p.add_argument("--offset", type=float, nargs=3, metavar=("X", "Y", "Z"),
                   help="payload mass centre in frame {4}, m (sets payload.offset)")
    p.add_argument("--tf", type=float, help="final time, s (default: the controller file's)")
    p.add_argument("--integrator", choices=("cvodes", "idas"), default="cvodes")
    p.add_argument("--out", default="results/ptp", help="output folder (default: results/ptp)")
    p.add_argument("--csv", action="store_true", help="also write the histories as CSV")
    p.add_argument("--no-animation", action="store_true", help="skip the GIF")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_ptp)
    p = sub.add_parser(
        "compare", help="run one manoeuvre with several controllers: table and figures",
        description="Run the manoeuvre of the first controller file with every controller "
                    "given (repeat --controller), on the same model, and write comparison.md, "
                    "comparison.csv, comparison.json (peak, RMS and settling of the tip's u, v, "
                    "phi, residual vibration after the move, peak and RMS inputs, time "
                    "saturated) and tip.png, residual.png, joints.png into --out. Exit 1 when a "
                    "run did not end ok.")
    _add_model_args(p)
    p.add_argument("--controller", action="append", metavar="FILE",
                   help="controller TOML path or bundled name (repeatable; default: the "
                        "model's own controller file)")
    p.add_argument("--tf", type=float, help="final time, s (default: the first file's)")
    p.add_argument("--move-time", type=float, metavar="S",
                   help="time after which the residual vibration is measured (default: the "
                        "longest reference, or tf/2 when all are steps)")
    p.add_argument("--start", choices=("undeformed", "equilibrium"), default="undeformed",
                   help="modes at zero at the start (the paper's study, default) or at the "
                        "static equilibrium under gravity")
    p.add_argument("--out", default="results/compare",
                   help="output folder (default: results/compare)")
    p.add_argument("--json", action="store_true", help="print one JSON object; no progress bar")
    p.set_defaults(func=cmd_compare)
    p = sub.add_parser(
        "sweep", help="batch PTP runs over parameter values (local processes or Dask)",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Run the PTP task for many cases and compare them.\n\n"
                    "Grid syntax: --grid KEY=VALUES, repeatable (Cartesian product). VALUES is a\n"
                    "TOML list, e.g. [-0.0707,0] or [[0,0,0],[0.1,0,0]], or an inclusive range\n"
                    "START:STOP:COUNT, e.g. -0.1:0.1:5. KEY is a model key (payload.mass) or a\n"
                    "component of a 3-vector (payload.offset.x, .y, .z).\n"
                    "Example: flexarm sweep --grid payload.offset.x=-0.1:0.1:5 "
                    "--grid 'payload.offset.y=[-0.0707,0]'\n\n"
                    "--cases FILE.csv: one column per key, one row per case (cells are TOML).\n"
                    "Each case is written to OUT/cases/<id>.npz as it finishes; a re-run skips\n"
                    "cases already there that the same recipe made (model and controller file\n"
                    "contents, tf, dt, integrator, tolerances, flexarm version) and whose files\n"
                    "are whole (SHA-256); anything else is recomputed (--reuse-any keeps cases\n"
                    "of another recipe, marked reused). One sweep per folder at a time.\n"
                    "OUT/summary.csv (units in the column names), OUT/sweep.json and the plots\n"
                    "are written at the end, also after Ctrl-C (exit 130). Exit 1 when a case\n"
                    "failed (--allow-failures: 0).")
    _add_model_args(p)
    p.add_argument("--controller", default=None, help=CONTROLLER_HELP)
    p.add_argument("--grid", action="append", default=[], metavar="KEY=VALUES")
    p.add_argument("--cases", metavar="FILE.csv")
    p.add_argument("--workers", type=int, help="local worker processes (default: all cores)")
    dask = p.add_mutually_exclusive_group()
    dask.add_argument("--dask-scheduler", metavar="ADDRESS",
                      help="run on a dask.distributed cluster (needs the dask extra)")
    dask.add_argument("--dask-local", type=int, metavar="N",
                      help="start a local Dask cluster of N workers for the run")
    p.add_argument("--tf", type=float, help="final time, s (default: the controller file's)")
    p.add_argument("--dt", type=float, help="output step, s (default: the controller file's)")
    p.add_argument("--integrator", choices=("cvodes", "idas"), default="cvodes")
    p.add_argument("--out", default="results/sweep")
    p.add_argument("--json", action="store_true", help="print one JSON object; no progress bar")
    p.add_argument("--reuse-any", action="store_true",
                   help="reuse finished cases made by another recipe (model or controller file, "
                        "tf, dt, integrator, version) instead of recomputing them; their rows "
                        "say reused")
    p.add_argument("--max-cases", type=int, default=100000, metavar="N",
                   help="refuse sweeps of more cases (default 100000)")
    p.add_argument("--wait", action="store_true",
                   help="wait for another sweep running in --out instead of refusing")
    p.add_argument("--metric", default="peak_tip_phi_rad", metavar="NAME",
                   help="summary column of the heat maps (default peak_tip_phi_rad)")
    p.add_argument("--allow-failures", action="store_true",
                   help="exit 0 even when some cases fail (default: exit 1)")
    p.set_defaults(func=cmd_sweep)
    p = sub.add_parser(
        "optimize", help="optimise a PTP manoeuvre on the flexible model, verified by replay",
        description="Optimise the joint inputs of the controller file's PTP manoeuvre on the full "
                    "flexible model (Radau collocation, IPOPT), replay them with CVODES open loop "
                    "and under LQI tracking, and compare with the LQI step of equal duration. "
                    "Writes trajectory.npz (best_iterate.npz when the result does not stand), "
                    "summary.json, comparison.md, tip.png and joints.png into --out.")
    _add_model_args(p)
    p.add_argument("--controller", default=None,
                   help="controller TOML (start, target and the LQI weights); " + CONTROLLER_HELP)
    p.add_argument("--T", default="1.5", metavar="S",
                   help="manoeuvre time, s, or 'free' (needs --objective time=W; default 1.5)")
    p.add_argument("--N", type=int, default=100, help="input intervals (default 100)")
    p.add_argument("--objective", nargs="+", metavar="NAME=WEIGHT",
                   help="weights: effort (default 1e-3), vibration (1e3), smoothness (3), "
                        "time (0), twist_length (0.1 m)")
    p.add_argument("--offset", type=float, nargs=3, action="append", metavar=("X", "Y", "Z"),
                   help="payload mass centre in frame {4}, m; repeat for a robust design over "
                        "several offsets")
    p.add_argument("--case", nargs="+", action="append", metavar="KEY=VALUE",
                   help="model overrides of one case of a robust design, value parsed as TOML; "
                        "repeat for each case, e.g. --case tip_mass.mass=0.1 --case "
                        "tip_mass.mass=0.15 (--offset X Y Z is --case payload.offset=[X,Y,Z])")
    p.add_argument("--warm-start", nargs="+", metavar="KEY=VALUE",
                   help="first solve the problem on the model with these overrides and start "
                        "from that solution, e.g. --warm-start payload.offset=[0,0,0] with "
                        "--offset (a continuation in the offset; a single offset design "
                        "already starts from the centred solution by default)")
    p.add_argument("--robust", default=None, metavar="{mean,worst}",
                   help="robust vibration term over the cases (--offset or --case; default "
                        "mean)")
    p.add_argument("--closed-loop", action="store_true",
                   help="put the controller file's controller (designed on each case) inside "
                        "the NLP: each case transcribed in closed loop, replayed so")
    p.add_argument("--loop", default=None, metavar="{sampled,continuous}",
                   help="with --closed-loop, where the LQI acts inside the NLP: at the input "
                        "intervals, held (sampled, the default) or at every collocation point "
                        "(continuous)")
    p.add_argument("--end-rest", default=None, metavar="{nominal,held,all}",
                   help="with --closed-loop, what T asks of the cases after the first: pay "
                        "for what is left to settle (nominal, the default), their LQI's output "
                        "at T their own holding input (held), or rest (all)")
    p.add_argument("--tau-max", type=float, nargs="+", metavar="TAU",
                   help="input bounds, one per joint, N m or N (default: the model file's "
                        "joints.tau_max, else 3x the static load plus the input for the "
                        "manoeuvre's smoothstep acceleration; see flexarm.Limits.resolved)")
    p.add_argument("--rate-max", type=float, nargs="+", metavar="RATE",
                   help="joint rate bounds, one per joint, rad/s or m/s (default: the model "
                        "file's joints.rate_max, else 3x the smoothstep's peak rate)")
    p.add_argument("--tip-max", type=float, metavar="M", help="bound on |u|, |v| at the tip, m")
    p.add_argument("--hold", type=float, default=1.0,
                   help="seconds simulated after T to measure the residual (default 1)")
    p.add_argument("--out", default="results/optimize",
                   help="output folder (default: results/optimize)")
    p.add_argument("--wait", action="store_true",
                   help="wait for another optimisation running in --out instead of refusing")
    p.add_argument("--json", action="store_true", help="print one JSON object; no progress bar")
    p.set_defaults(func=cmd_optimize)
    p = sub.add_parser("identify", help="estimate model parameters (payload, damping, moduli) "
                                        "from a measured manoeuvre (CSV)")
    _add_model_args(p)
    p.add_argument("--data", required=True, metavar="FILE.csv",
                   help="the record: t, the joints by name, tau_<joint>, measured sensors (SI)")
    p.add_argument("--estimate", action="append", required=True, metavar="KEY",
                   help="a parameter to estimate, e.g. payload.mass (repeatable)")
    p.add_argument("--bounds", action="append", default=[], metavar="KEY=LO:HI",
                   help="bounds of an estimated parameter (repeatable)")
    p.add_argument("--sensors", nargs="+", metavar="NAME",
                   help="the sensors to fit (default: every measured one)")
    p.add_argument("--out", default=None, help="write the JSON summary, NPZ histories and figure "
                                               "here")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_identify)
    p = sub.add_parser("demo", help="draw the arm's flexible and rigid shapes (PNG)")
    _add_model_args(p)
    p.add_argument("--out", default="results", help="output folder (default: results)")
    p.set_defaults(func=cmd_demo)
    return parser


def main(argv=None):
    """Run the ``flexarm`` command line.

    Parameters
    ----------
    argv : list of str, optional
        The arguments (default: ``sys.argv[1:]``).

    Returns
    -------
    int
        The exit status: the command's (0 on success, 1 when ``check`` finds a failing check
        or a ``sweep`` case failed), 2 for bad input (one sentence on standard error) or a
        usage error, 130 after Ctrl-C.
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    from .runtime.interrupts import interrupted, recording

    try:
        # Ctrl-C inside CasADi (CVODES, IPOPT) becomes KeyboardInterrupt, not a failure; a
        # symbolic build that keeps the interpreter away for 5 s is left with status 130
        # (not in a sweep: it writes the summary of the finished cases before it exits)
        with recording(exit_after=None if args.command == "sweep" else 5.0):
            # (an error leaving the block after a Ctrl-C is raised as the interrupt)
            code = args.func(args)
            # a Ctrl-C that CasADi swallowed and the command finished after: still an
            # interrupt (a sweep reports its own, with the summary of its finished cases)
            if args.command != "sweep" and interrupted():
                raise KeyboardInterrupt
            return code
    except FlexarmError as exc:
        print(f"flexarm: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("flexarm: interrupted; finished results are on disk.", file=sys.stderr)
        sys.stdout.flush()
        sys.stderr.flush()
        # every result is already on disk (written atomically): leave now, without waiting
        # in the interpreter's exit hooks for worker threads of stopped process pools
        os._exit(130)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
