"""The optimised PTP task: optimise a controller file's manoeuvre, verify it, compare it with
the LQI step of equal duration, and write the result files (used by ``flexarm optimize`` and
``scripts/optimise_ptp.py``)."""

import json
from dataclasses import asdict, dataclass, field
from types import SimpleNamespace

import numpy as np

from .errors import FlexarmError
from .io import ensure_dir, versions, write_text_atomic
from .optimize import Limits, Objective, Trajectory, optimize_ptp
from .ptp import build_ptp, design_lqi
from .verify import Tolerance, verify

__all__ = ["run_optimal_ptp", "write_results", "comparison_table", "OptimalPTP"]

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


def run_optimal_ptp(model="spherical_rrp", controller="lqi_paper", overrides=None, T=1.5, N=100,
                    objective=None, limits=None, cases=None, robust="mean",
                    transcription="collocation", tolerance=None, hold=1.0, warm_start=None,
                    progress=False):
    """Optimise the PTP manoeuvre of a controller file on the full flexible model and verify it.

    The manoeuvre (start, target) and the LQI (its weights) come from the controller file;
    the LQI is designed on each model. With ``cases`` (override dicts, as for
    :func:`flexarm.sweep`) one input history serves every case (a robust design) and each
    case is verified on its own model.

    ``warm_start`` is an earlier :class:`~flexarm.Trajectory` of the same manoeuvre to start
    from, or a dict of model overrides: the same problem is first solved on the model with
    them and its solution is the start (``{"payload.offset": [0, 0, 0]}``: an offset payload
    rarely converges from the default guess, from the centred solution it does).

    Returns
    -------
    OptimalPTP
        ``summary["status"]`` is ``"ok"`` only when IPOPT converged and every replay agrees
        with the NLP within ``tolerance``.
    """
    arm, ctrl, spec = build_ptp(model, controller, overrides)
    models = [arm.with_overrides(c) for c in cases] if cases else [arm]
    ctrls = [design_lqi(m, spec) for m in models] if cases else [ctrl]
    objective = objective or Objective()
    limits = (limits or Limits()).resolved(arm, spec["start"], spec["target"], T)
    kw = dict(T=T, N=N, objective=objective, limits=limits, transcription=transcription,
              progress=progress)
    warm = None
    if isinstance(warm_start, Trajectory):
        warm = warm_start
    elif isinstance(warm_start, dict):
        # solve the same problem on the model with these overrides first and start from that
        # solution: the paper's offset payload converges so from the centred one,
        # {"payload.offset": [0, 0, 0]} (21 iterations at N = 100), and not from the default
        # guess
        warm = optimize_ptp(arm.with_overrides(warm_start), spec["start"], spec["target"], **kw)
    elif warm_start is not None:
        raise FlexarmError("warm_start must be None, a dict of model overrides or a Trajectory, "
                           f"not {type(warm_start).__name__}.")
    traj = optimize_ptp(arm, spec["start"], spec["target"], models=models if cases else None,
                        robust=robust, warm_start=warm, **kw)
    checks = [verify(m, traj, c, tolerance=tolerance, hold=hold, index=i)
              for i, (m, c) in enumerate(zip(models, ctrls))]
    failed = [v for v in checks if v.status != "ok"]
    status = "ok" if not failed else "failed"
    message = checks[0].message if not failed else "; ".join(
        f"case {i}: {v.message}" if len(checks) > 1 else v.message
        for i, v in enumerate(checks) if v.status != "ok")
    replayed = [v.replay for v in checks]
    lqis = [v.lqi for v in checks]
    summary = {
        "status": status, "message": message, "nlp_status": traj.status,
        "nlp_message": traj.message, "T": traj.T, "N": N, "solve_s": traj.solve_s,
        "nlp_iterations": traj.iterations, "objective_value": traj.objective,
        "residual_tip": _worst([r["residual_tip"] for r in replayed]),
        "lqi_residual_tip": _worst([r["residual_tip"] for r in lqis]),
        "tracking_residual_tip": _worst([v.tracking["residual_tip"] for v in checks]),
        "peak_tip": _worst([r["peak_tip"] for r in replayed]),
        "lqi_peak_tip": _worst([r["peak_tip"] for r in lqis]),
        "peak_tau": np.max(np.abs(traj.tau), axis=0).tolist(),
        "lqi_peak_tau": np.max([r["peak_tau"] for r in lqis], axis=0).tolist(),
        "lqi_status": [r["status"] for r in lqis],
        "agreement": [v.agreement for v in checks],
        "start": list(spec["start"]), "target": list(spec["target"]),
        "model": arm.name, "controller_file": spec["path"], "overrides": arm.overrides,
        "cases": cases or [], "robust": robust if cases else None,
        "objective": asdict(objective), "limits": asdict(limits),
        "tolerance": asdict(tolerance or Tolerance()), "hold_s": hold,
        "warm_start": warm_start if not isinstance(warm_start, Trajectory) else "trajectory",
        "transcription": repr(transcription), "parameters": [m.parameters for m in models],
        "versions": versions(),
    }
    summary["improvement"] = {k: summary["lqi_residual_tip"][k] / summary["residual_tip"][k]
                              if summary["residual_tip"][k] > 0 else float("inf") for k in TIP}
    traj.metadata.update({k: summary[k] for k in ("model", "controller_file", "overrides",
                                                  "cases", "objective", "limits", "start",
                                                  "target", "parameters", "versions")})
    return OptimalPTP(models, ctrls, traj, checks, summary)


def comparison_table(result):
    """Markdown table: peak and residual tip deformation, peak inputs and time, of the
    optimised input (CVODES replay, open loop), the same tracked by the LQI, and the LQI step
    of equal duration."""
    s = result.summary
    v = result.verifications[0]
    rows = [("optimised, open-loop replay", v.replay, s["peak_tau"]),
            ("optimised, LQI tracking", v.tracking,
             np.max(np.abs(v.tracking["tau"]), axis=0).tolist()),
            ("LQI step", v.lqi, v.lqi["peak_tau"])]
    lines = ["| method | T s | peak u mm | peak v mm | peak phi mrad | residual u mm | "
             "residual v mm | residual phi mrad | peak inputs (N m, N m, N) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, d, tau in rows:
        pk, rs = d["peak_tip"], d["residual_tip"]
        lines.append(f"| {name} | {s['T']:.3g} | {1e3 * pk['u']:.4g} | {1e3 * pk['v']:.4g} | "
                     f"{1e3 * pk['phi']:.4g} | {1e3 * rs['u']:.3g} | {1e3 * rs['v']:.3g} | "
                     f"{1e3 * rs['phi']:.3g} | " + ", ".join(f"{x:.4g}" for x in tau) + " |")
    return "\n".join(lines)


def _history(model, d, label):
    """A replay/tracking dict or an LQI step as the object the plotting functions take."""
    prismatic = [model.coordinates[j] for j, _ in model.chain.prismatic]
    return SimpleNamespace(t=np.asarray(d["t"]), tip=d["tip"], q=np.asarray(
        d["q"] if "q" in d else d["result"].q), tau=np.asarray(d["tau"]),
        coordinates=list(model.coordinates), metadata={"prismatic": prismatic}, label=label)


def write_results(result, out):
    """Write the result files into ``out`` and return their paths.

    ``trajectory.npz`` (or, when the result did not stand, ``best_iterate.npz``, marked not
    converged), ``summary.json``, ``comparison.md``, and the figures ``tip.png`` (tip u, v,
    phi), ``residual.png`` (their distance from the static equilibrium, log scale) and
    ``joints.png`` (joint paths and inputs), with both methods overlaid, and for a robust
    design ``tip_cases.png`` (every case's replay).
    """
    from .plots import plot_joints_and_inputs, plot_residuals, plot_tip_histories
    from .simulate import tip_deformation

    out = ensure_dir(out)
    s = result.summary
    traj = result.trajectory
    name = "trajectory.npz" if s["status"] == "ok" else "best_iterate.npz"
    if s["status"] != "ok":
        traj.metadata["warning"] = "not converged or not confirmed by the replay: not a solution"
    files = {"trajectory": str(traj.save(out / name))}
    model, v = result.models[0], result.verifications[0]
    series = {"optimised (CVODES replay, open loop)": _history(model, v.replay, "replay"),
              "optimised + LQI tracking": _history(model, v.tracking, "tracking"),
              f"LQI step, same T = {s['T']:.3g} s": _history(model, v.lqi, "lqi")}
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
        cases = {json.dumps(c): _history(m, ver.replay, "replay")
                 for c, m, ver in zip(s["cases"], result.models, result.verifications)}
        files["tip_cases"] = str(plot_tip_histories(cases, out / "tip_cases.png",
                                                    mark_time=s["T"], fields=fields,
                                                    title="robust design: replay of each case"))
    table = comparison_table(result)
    joints = lambda q: "(" + ", ".join(f"{v:.4g}" for v in q) + ")"  # noqa: E731
    header = (f"# Optimised PTP vs LQI step\n\n{s['model']}: PTP {joints(s['start'])} -> "
              f"{joints(s['target'])} "
              f"(controller file `{s['controller_file']}`) in T = {s['T']:.3g} s, N = {s['N']} "
              f"intervals. Status: **{s['status']}** ({s['message']}). IPOPT: {s['nlp_message']}"
              f", {s['nlp_iterations']} iterations, {s['solve_s']:.1f} s.\n\nResidual = the largest "
              f"|tip - tip at the static equilibrium| from T to T + {s['hold_s']:g} s; the "
              f"optimised rows are CVODES replays (rtol = atol = 1e-10), not the NLP's claim.\n")
    ratios = ", ".join(f"{k} {s['improvement'][k]:.1f}x" for k in TIP)
    text = f"{header}\n{table}\n\nResidual of the LQI step over the optimised replay: {ratios}.\n"
    files["comparison"] = str(write_text_atomic(out / "comparison.md", text))
    files["summary"] = str(out / "summary.json")
    s["files"] = files
    write_text_atomic(out / "summary.json", json.dumps(s, indent=1, default=float))
    return files
