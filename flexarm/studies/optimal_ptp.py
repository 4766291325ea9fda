"""The optimised PTP task: optimise a controller file's manoeuvre, verify it, compare it with
the LQI step of equal duration, and write the result files (used by ``flexarm optimize`` and
``scripts/optimise_ptp.py``)."""

import contextlib
import json
import os
import shutil
import tempfile
import uuid
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..errors import FlexarmError, OptimizationError
from ..runtime.io import dumps_json, ensure_dir, versions, write_text_atomic
from ..optimize import (WARM_START_OPTIONS, DesignOptions, Limits, Objective, PTPProblem,
                        Trajectory, optimize_ptp)
from ..optimize.problem import transcription_method as _method
from .ptp import build_ptp, design_controller
from ..optimize.verify import Tolerance, verify
from ..simulation.simulate import DEFAULT_JACOBIAN

__all__ = ["run_optimal_ptp", "check_grid", "MAX_PERIODS_PER_INTERVAL", "write_results",
           "comparison_table", "OptimalPTP",
           "centred_overrides"]

TIP = ("u", "v", "phi")


@dataclass
class OptimalPTP:
    """An optimised manoeuvre with its verdicts: ``models`` (one per payload case),
    ``controllers`` (the LQI designed on each), ``trajectory``, ``verifications`` (one per
    model) and ``summary`` (the JSON-safe numbers)."""

    models: list
    controllers: list
    trajectory: object
    verifications: list
    summary: dict = field(default_factory=dict)


def _worst(dicts):
    return {k: max(d[k] for d in dicts) for k in TIP}


def centred_overrides(model):
    """The overrides that put every body of ``model`` with an offset mass centre back on its
    attachment point (``{"<body>.offset": [0, 0, 0]}``; empty when none is offset): the start
    of a continuation in the offset."""
    bodies = model.chain.spec.get("bodies", {})
    return {f"{name}.offset": [0.0, 0.0, 0.0] for name, body in bodies.items()
            if np.any(np.asarray(body.get("offset", [0.0, 0.0, 0.0]), dtype=float) != 0)}


#: An input interval may span at most this many periods of the slowest mode
MAX_PERIODS_PER_INTERVAL = 100


def check_grid(models, start, T, N):
    """Refuse a grid whose input intervals span more than ``MAX_PERIODS_PER_INTERVAL``
    periods of a model's slowest mode (joints locked at the start).

    Radau collocation represents each interval by a polynomial of low degree: over a coarse
    interval of a few periods it still gives a manoeuvre the replay can judge (the
    verification says whether it stands), but over a hundred periods it sees none of the
    vibration the objective penalises, and its replay integrates the stiff modes over
    hours of model time (``--T 1e6``: integrator warnings instead of a result).

    Parameters
    ----------
    models : list of flexarm.Model
    start : array_like
        The joint values at the start.
    T : float
        The manoeuvre time, s.
    N : int
        The input intervals.
    """
    h = float(T) / int(N)
    for m in models:
        q = np.zeros(m.nq)
        q[:m.ntau] = start
        f = m.natural_frequencies(q)
        if f.size and h * f[0] > MAX_PERIODS_PER_INTERVAL:
            raise OptimizationError(
                f"T = {T:g} s over N = {N} intervals makes each {h:.3g} s long, "
                f"{h * f[0]:.3g} periods of {m.name}'s slowest mode ({f[0]:.3g} Hz); at most "
                f"{MAX_PERIODS_PER_INTERVAL} are accepted: shorten T or raise N (N >= "
                f"{int(np.ceil(T * f[0] / MAX_PERIODS_PER_INTERVAL))}).")


def run_optimal_ptp(model="spherical_rrp", controller="lqi_paper", overrides=None, T=1.5, N=100,
                    objective=None, limits=None, cases=None, robust="mean",
                    transcription="collocation", tolerance=None, hold=1.0, warm_start=None,
                    progress=False, out=None, run_id=None, closed_loop=False,
                    loop="sampled", end_rest="nominal", ipopt_options=None):
    """Optimise the PTP manoeuvre of a controller file on the full flexible model and verify it.

    ``model`` is a model (name, path or Model) and the manoeuvre is the controller file's;
    or a :class:`~flexarm.PTPProblem`, solved as declared (its models, start, target, horizon,
    objective, limits, feedback: ``overrides``, ``T``, ``objective``, ``limits``, ``cases``,
    ``robust``, ``closed_loop``, ``loop`` and ``end_rest`` are then its own and these
    arguments unused), the controller file's LQI designed on each of its models for the
    tracking and the step response of equal duration; ``warm_start`` may then only be a
    Trajectory.

    The manoeuvre (start, target) and the LQI (its weights) come from the controller file;
    the LQI is designed on each model. With ``cases`` (override dicts, as for
    :func:`flexarm.sweep`) one input history serves every case (a robust design) and each
    case is verified on its own model.

    ``warm_start`` is an earlier :class:`~flexarm.Trajectory` of the same manoeuvre to start
    from, or a dict of model overrides: the same problem is first solved on the model with
    them and its solution is the start (``{"payload.offset": [0, 0, 0]}``: a continuation in
    the offset; the paper's offsets in a 0.1 m box also converge from the default guess, see
    tests/test_optimize_any_arm.py). By default
    (``warm_start=None``) a single design on a model with offset bodies is solved so, by
    continuation in the offset: first with every offset zero (:func:`centred_overrides`), then
    from that solution; ``warm_start=False`` starts from the default guess instead.

    With ``closed_loop`` the LQI designed on each model is inside the NLP (a closed-loop
    design, :class:`~flexarm.PTPProblem`'s ``feedback``): every case is transcribed under its
    own LQI (``loop``: ``"sampled"`` at the input intervals, or ``"continuous"`` at every
    collocation point, as :class:`~flexarm.PTPProblem` says) following the nominal case's path
    with the optimised input as feedforward, and every replay closes the same loop;
    ``end_rest`` is :class:`~flexarm.PTPProblem`'s (``"held"``: every case's controller holds
    it at T). ``ipopt_options`` (e.g. ``{"ipopt.max_iter": 100}``) go over the defaults of
    the design's solve, which are :data:`~flexarm.optimize.solve.WARM_START_OPTIONS` when it
    starts from an earlier solution (a continuation's first solve keeps IPOPT's defaults).

    With ``out`` (a folder) the solve is written there as soon as IPOPT ends (status
    ``"replay_pending"``), before the replay; :func:`write_results` then replaces it with
    the verified run. A replay that fails (e.g. a horizon of 1e6 s) is the status
    ``"replay_failed"``, not an exception. ``run_id`` (default: random) is written in
    every file of the run.

    Returns
    -------
    OptimalPTP
        ``summary["status"]`` is ``"ok"`` only when IPOPT converged and every replay agrees
        with the NLP within ``tolerance``.
    """
    if isinstance(model, PTPProblem):
        return _run_problem(model, controller, N, transcription, tolerance, hold, warm_start,
                            progress, out, run_id, ipopt_options)
    DesignOptions(robust, end_rest, loop, bool(closed_loop))  # up front, before any solve
    arm, ctrl, spec = build_ptp(model, controller, overrides)
    models = [arm.with_overrides(c) for c in cases] if cases else [arm]
    if T is not None:
        check_grid(models, spec["start"], T, N)
    _replay_ahead(models)
    ctrls = [design_controller(m, spec) for m in models] if cases else [ctrl]
    objective = objective or Objective()
    limits = (limits or Limits()).resolved(arm, spec["start"], spec["target"], T)
    kw = dict(T=T, N=N, objective=objective, limits=limits, transcription=transcription,
              progress=progress)
    warm = None
    if warm_start is None and not cases and centred_overrides(arm):
        warm_start = centred_overrides(arm)  # continuation in the offset
    if warm_start is False:
        warm_start = None
    if isinstance(warm_start, Trajectory):
        warm = warm_start
    elif isinstance(warm_start, dict):
        # solve the same problem on the model with these overrides first and start from that
        # solution: the paper's offset payload converges so from the centred one,
        # {"payload.offset": [0, 0, 0]} (5 iterations, 1.9 s at N = 100 with the warm-start
        # options), and not from the default guess
        warm = optimize_ptp(arm.with_overrides(warm_start), spec["start"], spec["target"], **kw)
    elif warm_start is not None:
        raise FlexarmError("warm_start must be None, a dict of model overrides or a Trajectory, "
                           f"not {type(warm_start).__name__}.")
    feedback = ctrls if closed_loop else None
    # a continuation keeps its start (WARM_START_OPTIONS: the offset payload from the centred
    # solution in 5 iterations instead of 500)
    traj = optimize_ptp(arm, spec["start"], spec["target"], models=models if cases else None,
                        robust=robust, warm_start=warm, feedback=feedback, loop=loop,
                        end_rest=end_rest,
                        ipopt_options=dict(WARM_START_OPTIONS if warm is not None else {},
                                           **(ipopt_options or {})) or None, **kw)
    if isinstance(warm_start, dict) and warm is not None:  # the continuation's own solves
        traj.attempts = [dict(a, what=f"with {json.dumps(warm_start)}: {a['what']}")
                         for a in warm.attempts] + traj.attempts
    return _verified(arm, models, ctrls, spec, traj, N, cases, robust, closed_loop, loop,
                     end_rest, objective, limits, tolerance, hold, warm_start, transcription, out,
                     run_id)


def _run_problem(problem, controller, N, transcription, tolerance, hold, warm_start, progress,
                 out, run_id, ipopt_options):
    """:func:`run_optimal_ptp` of a :class:`~flexarm.PTPProblem`: its models, manoeuvre,
    objective, limits and feedback as declared; the controller file's LQI designed on each
    model for the tracking and the step of equal duration."""
    from ..control.controller_files import load_controller

    if warm_start is not None and warm_start is not False and \
            not isinstance(warm_start, Trajectory):
        raise FlexarmError("with a PTPProblem, warm_start must be None or a Trajectory, not "
                           f"{type(warm_start).__name__}.")
    warm = warm_start if isinstance(warm_start, Trajectory) else None
    arm, models = problem.models[0], problem.models
    spec = dict(load_controller(controller))
    spec["start"] = problem.start[0].tolist()
    spec["target"] = problem.target[0].tolist()
    if problem.T is not None:
        check_grid(models, spec["start"], problem.T, N)
    _replay_ahead(models)
    ctrls = [design_controller(m, spec) for m in models]
    method = _method(transcription, N)
    traj = problem.solve(method, guess=warm, progress=progress, ipopt_options=dict(
        WARM_START_OPTIONS if warm is not None else {}, **(ipopt_options or {})) or None)
    cases = [m.overrides for m in models] if len(models) > 1 else None
    return _verified(arm, models, ctrls, spec, traj, N, cases, problem.robust,
                     problem.closed_loop, problem.loop,
                     problem.end_rest, problem.objective, problem.limits, tolerance, hold,
                     warm_start if warm is None else warm, transcription, out, run_id)


def _replay_ahead(models):
    """Start compiling the replays' ODE and energies (CVODES's, :func:`verify`) in the
    background while the optimisation runs: a first run's replay then does not wait for the
    compiler after the solve."""
    for equations in {id(m.equations): m.equations for m in models}.values():
        equations.build_ahead(DEFAULT_JACOBIAN["cvodes"])


def _verified(arm, models, ctrls, spec, traj, N, cases, robust, closed_loop, loop, end_rest,
              objective, limits, tolerance, hold, warm_start, transcription, out, run_id):
    """The solved manoeuvre verified on every model, with its summary (and files)."""
    base = {
        "run_id": run_id or uuid.uuid4().hex[:12], "nlp_status": traj.status,
        "nlp_message": traj.message, "T": traj.T, "N": N, "solve_s": traj.solve_s,
        "nlp_iterations": traj.iterations, "objective_value": traj.objective,
        "attempts": traj.attempts, "failure": traj.metadata.get("failure"),
        "peak_tau": np.max(np.abs(traj.tau), axis=0).tolist(),
        "start": list(spec["start"]), "target": list(spec["target"]),
        "model": arm.name, "controller_file": spec["path"], "overrides": arm.overrides,
        "cases": cases or [], "robust": robust if cases else None,
        "closed_loop": bool(closed_loop), "loop": loop if closed_loop else None,
        "end_rest": end_rest if closed_loop else None,
        "objective": dict({k: v for k, v in asdict(objective).items() if k != "terms"},
                          terms=[t.name for t in objective.terms]),
        "limits": asdict(limits),
        "tolerance": asdict(tolerance or Tolerance()), "hold_s": hold,
        "warm_start": warm_start if not isinstance(warm_start, Trajectory) else "trajectory",
        "transcription": repr(transcription), "parameters": [m.parameters for m in models],
        "versions": versions(),
    }
    traj.metadata.update({k: base[k] for k in ("run_id", "model", "controller_file", "overrides",
                                               "cases", "objective", "limits", "start",
                                               "target", "parameters", "versions")})
    if out is not None:
        # the solve is saved before the replay, which may take long or fail
        pending = dict(base, status="replay_pending",
                       message="solved; the replay that verifies it has not finished")
        write_results(OptimalPTP(models, ctrls, traj, [], pending), out)
    from ..runtime.interrupts import recording

    failure = None
    with recording() as sigint:  # Ctrl-C swallowed by CVODES in the replay is an interrupt
        try:
            checks = [verify(m, traj, c, tolerance=tolerance, hold=hold, index=i,
                             feedback=c if closed_loop else None)
                      for i, (m, c) in enumerate(zip(models, ctrls))]
        except KeyboardInterrupt:
            raise
        except (RuntimeError, MemoryError, ArithmeticError, FlexarmError,
                np.linalg.LinAlgError, SystemError) as exc:
            failure = exc
    if sigint.interrupted:
        raise KeyboardInterrupt
    if failure is not None:
        exc = failure
        text = str(exc).strip().splitlines()
        summary = dict(base, status="replay_failed",
                       message=f"the CVODES replay that verifies the solution failed "
                               f"({type(exc).__name__}: {text[-1][:200] if text else ''}); the "
                               "NLP's solution is saved but not confirmed")
        return OptimalPTP(models, ctrls, traj, [], summary)
    failed = [v for v in checks if v.status != "ok"]
    status = "ok" if not failed else "failed"
    message = checks[0].message if not failed else "; ".join(
        f"case {i}: {v.message}" if len(checks) > 1 else v.message
        for i, v in enumerate(checks) if v.status != "ok")
    replayed = [v.replay.metrics for v in checks]
    lqis = [v.lqi.metrics for v in checks]
    summary = dict(base, **{
        "status": status, "message": message,
        "residual_tip": _worst([r["residual_tip"] for r in replayed]),
        "lqi_residual_tip": _worst([r["residual_tip"] for r in lqis]),
        "tracking_residual_tip": _worst([v.tracking.metrics["residual_tip"] for v in checks]),
        "peak_tip": _worst([r["peak_tip"] for r in replayed]),
        "lqi_peak_tip": _worst([r["peak_tip"] for r in lqis]),
        "lqi_peak_tau": np.max([r["peak_tau"] for r in lqis], axis=0).tolist(),
        "lqi_status": [v.lqi.status for v in checks],
        "agreement": [v.agreement for v in checks],
        "case_results": [{"overrides": m.overrides, "status": v.status,
                          "residual_tip": v.replay.metrics["residual_tip"],
                          "lqi_residual_tip": v.lqi.metrics["residual_tip"],
                          "end_error": v.replay.metrics["end_error"],
                          "grid_error": v.replay.metrics["grid_error"]}
                         for m, v in zip(models, checks)],
    })
    summary["improvement"] = {k: summary["lqi_residual_tip"][k] / summary["residual_tip"][k]
                              if summary["residual_tip"][k] > 0 else float("inf") for k in TIP}
    return OptimalPTP(models, ctrls, traj, checks, summary)


def comparison_table(result):
    """Markdown table: peak and residual tip deformation, peak inputs and time, of the
    optimised input (CVODES replay, open loop), the same tracked by the LQI, and the LQI step
    of equal duration."""
    s = result.summary
    v = result.verifications[0]
    rows = [("optimised, open-loop replay", v.replay.metrics, s["peak_tau"]),
            ("optimised, LQI tracking", v.tracking.metrics,
             np.max(np.abs(v.tracking.tau), axis=0).tolist()),
            ("LQI step", v.lqi.metrics, v.lqi.metrics["peak_tau"])]
    lines = ["| method | T s | peak u mm | peak v mm | peak phi mrad | residual u mm | "
             "residual v mm | residual phi mrad | peak inputs (N m, N m, N) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, d, tau in rows:
        pk, rs = d["peak_tip"], d["residual_tip"]
        lines.append(f"| {name} | {s['T']:.3g} | {1e3 * pk['u']:.4g} | {1e3 * pk['v']:.4g} | "
                     f"{1e3 * pk['phi']:.4g} | {1e3 * rs['u']:.3g} | {1e3 * rs['v']:.3g} | "
                     f"{1e3 * rs['phi']:.3g} | " + ", ".join(f"{x:.4g}" for x in tau) + " |")
    return "\n".join(lines)


RESULT_FILES = ("trajectory.npz", "best_iterate.npz", "summary.json", "comparison.md",
                "tip.png", "residual.png", "joints.png", "tip_cases.png")


def write_results(result, out):
    """Write the result files into ``out`` and return their paths.

    ``trajectory.npz`` (or, when the result did not stand, ``best_iterate.npz``, marked not
    converged), ``summary.json``, ``comparison.md``, and the figures ``tip.png`` (tip u, v,
    phi), ``residual.png`` (their distance from the static equilibrium, log scale) and
    ``joints.png`` (joint paths and inputs), with both methods overlaid, and for a robust
    design ``tip_cases.png`` (every case's replay). A result without verifications (the
    replay pending or failed) has only the trajectory file and ``summary.json``.

    The files are written into a fresh temporary folder beside them and then moved in; the
    files of an earlier run that this one does not write are removed, so ``out`` never mixes
    two runs (each file carries the run's ``run_id``). Hold the folder's
    :class:`~flexarm.runtime.io.RunLock` while calling this.
    """
    out = ensure_dir(out)
    s = result.summary
    s.setdefault("run_id", uuid.uuid4().hex[:12])
    stage = tempfile.mkdtemp(prefix=f".run-{s['run_id']}.tmp.", dir=out)
    try:
        files = _write_into(result, Path(stage))
        # publish: drop the other run's files, then move this run's in (summary.json last,
        # so that a summary always describes the files beside it)
        for name in RESULT_FILES:
            if name not in {Path(f).name for f in files.values()}:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(out / name)
        names = sorted((Path(f).name for f in files.values()), key=lambda n: n == "summary.json")
        for name in names:
            os.replace(Path(stage) / name, out / name)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    return {k: str(out / Path(v).name) for k, v in files.items()}


def _write_into(result, out):
    from .plots import plot_joints_and_inputs, plot_residuals, plot_tip_histories
    from ..modeling.outputs import tip_deformation

    s = result.summary
    traj = result.trajectory
    name = "trajectory.npz" if s["status"] == "ok" else "best_iterate.npz"
    traj.metadata["run_id"] = s["run_id"]
    traj.metadata.pop("warning", None)
    if s["status"] != "ok":
        traj.metadata["warning"] = "not converged or not confirmed by the replay: not a solution"
    files = {"trajectory": str(traj.save(out / name))}
    files["summary"] = str(out / "summary.json")
    if not result.verifications:
        s["files"] = {k: Path(v).name for k, v in files.items()}
        write_text_atomic(out / "summary.json", dumps_json(s, indent=1))
        return files
    model, v = result.models[0], result.verifications[0]
    series = {"optimised (CVODES replay, open loop)": v.replay,
              "optimised + LQI tracking": v.tracking,
              f"LQI step, same T = {s['T']:.3g} s": v.lqi}
    fields = model.tip_fields()
    files["tip"] = str(plot_tip_histories(series, out / "tip.png", mark_time=s["T"], fields=fields,
                                          title=f"{model.name}: tip deformation, optimised "
                                                f"vs LQI step (T marked)"))
    static = tip_deformation(model, traj.target_q)
    files["residual"] = str(plot_residuals(series, static, out / "residual.png", s["T"],
                                           title="Distance from the static equilibrium (log)",
                                           fields=fields))
    files["joints"] = str(plot_joints_and_inputs(series, out / "joints.png", mark_time=s["T"]))
    if len(result.models) > 1:
        cases = {json.dumps(c): ver.replay for c, ver in zip(s["cases"], result.verifications)}
        files["tip_cases"] = str(plot_tip_histories(cases, out / "tip_cases.png",
                                                    mark_time=s["T"], fields=fields,
                                                    title="robust design: replay of each case"))
    table = comparison_table(result)
    joints = lambda q: "(" + ", ".join(f"{v:.4g}" for v in q) + ")"  # noqa: E731
    header = (f"# Optimised PTP vs LQI step\n\nRun `{s['run_id']}`. "
              f"{s['model']}: PTP {joints(s['start'])} -> "
              f"{joints(s['target'])} "
              f"(controller file `{s['controller_file']}`) in T = {s['T']:.3g} s, N = {s['N']} "
              f"intervals. Status: **{s['status']}** ({s['message']}). IPOPT: {s['nlp_message']}"
              f", {s['nlp_iterations']} iterations, {s['solve_s']:.1f} s.\n\nResidual = the largest "
              f"|tip - tip at the static equilibrium| from T to T + {s['hold_s']:g} s; the "
              f"optimised rows are CVODES replays (rtol = atol = 1e-10), not the NLP's claim.\n")
    ratios = ", ".join(f"{k} {s['improvement'][k]:.1f}x" for k in TIP)
    text = f"{header}\n{table}\n\nResidual of the LQI step over the optimised replay: {ratios}.\n"
    files["comparison"] = str(write_text_atomic(out / "comparison.md", text))
    s["files"] = {k: Path(v).name for k, v in files.items()}
    write_text_atomic(out / "summary.json", dumps_json(s, indent=1))
    return files
