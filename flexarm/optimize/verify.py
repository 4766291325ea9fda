"""Trust, verified: an optimised manoeuvre replayed by CVODES and compared with the LQI.

An NLP's own claim (its collocation polynomials satisfy the equations at a few points) is not
evidence that the arm will not ring. Here the optimised input is

- replayed open loop by CVODES at tight tolerances (:func:`replay`),
- tracked in closed loop by an LQI around the optimised path (:func:`track`), and
- compared with the LQI step response of equal duration (:func:`lqi_step`).

:func:`verify` gathers the three and marks the result failed when the replay disagrees with
the NLP beyond the stated tolerance.
"""

from dataclasses import asdict, dataclass, field

import numpy as np

from ..control.controllers import tracking
from ..simulation.metrics import residual_amplitudes
from ..modeling.outputs import static_tip, tip_deformation
from ..control.references import trajectory_reference
from ..simulation.simulate import simulate

__all__ = ["replay", "track", "lqi_step", "verify", "Tolerance", "Verification"]


def _peaks(t, tip, T):
    early = np.asarray(t) <= T + 1e-12
    return {k: float(np.max(np.abs(np.asarray(tip[k])[early]))) for k in tip}


def _pick(model, traj, index, own_equilibria):
    """The NLP's states of model ``index`` and its target; with ``own_equilibria`` the start
    and the target are instead ``model``'s own static equilibria at the same joint values
    (to apply an input designed on one model to another)."""
    q, qd = traj.states(index)
    target = traj.targets[index]
    if own_equilibria:
        q = q.copy()
        q[0] = model.static_equilibrium(q[0])
        target = model.static_equilibrium(target)
    return q, qd, target


def _measure(model, res, traj, q_nlp, target):
    """Add to ``res.metrics`` the residual after T, the peaks up to T, the replay's
    difference from the NLP at the interval ends (joints, tip u, v, phi) and its distance
    from the target equilibrium at T."""
    n, nj = model.nq, model.ntau
    N = traj.tau.shape[0]
    ends = np.linspace(0.0, traj.T, N + 1)
    rows = np.searchsorted(res.t, ends - 1e-9)
    complete = rows.size and rows[-1] < res.t.size and np.allclose(res.t[np.minimum(
        rows, res.t.size - 1)], ends, atol=1e-9)
    metrics = {"residual_tip": residual_amplitudes(res.t, res.tip, traj.T,
                                                   tip_deformation(model, target)),
               "peak_tip": _peaks(res.t, res.tip, traj.T)}
    if complete:
        G = res.q[rows]
        tip_grid, tip_nlp = tip_deformation(model, G.T), tip_deformation(model, q_nlp.T)
        grid_error = {"joints": float(np.max(np.abs(G[:, :nj] - q_nlp[:, :nj])))}
        grid_error.update({k: float(np.max(np.abs(tip_grid[k] - tip_nlp[k]))) for k in res.tip})
        metrics["grid_error"] = grid_error
        metrics["end_error"] = float(np.max(np.abs(G[-1, :n] - target)))
    else:  # the run ended early (stroke, validity, integrator): no agreement to report
        metrics["grid_error"] = {k: float("nan") for k in ("joints", *res.tip)}
        metrics["end_error"] = float("nan")
    res.metrics.update(metrics)
    return res


def replay(model, traj, index=0, hold=1.0, substeps=10, rtol=1e-10, atol=1e-10,
           own_equilibria=False, feedback=None):
    """Replay an optimised input open loop with CVODES, then hold the final input (or, for a
    closed-loop design, the same loop as the NLP's).

    Parameters
    ----------
    model : flexarm.Model
        The model the input is applied to (for a robust design: ``traj``'s model ``index``).
    traj : flexarm.optimize.Trajectory
    index : int
        Which of a robust design's models ``model`` is (its NLP states and target).
    hold : float
        Seconds simulated after T with the holding input.
    substeps : int
        Output samples per input interval.
    own_equilibria : bool
        Start from ``model``'s own static equilibrium and measure the residual about its own
        equilibrium at the target (for an input designed on another model).
    feedback : Controller, optional
        The controller a closed-loop design (``traj.closed_loop``) put inside its NLP: it
        runs as there (sampled at the input intervals, or continuous when ``traj.loop`` is
        ``"continuous"``), following the first model's trajectory with the feedforward as its
        reference input.

    Returns
    -------
    SimulationResult
        With ``metrics``: ``residual_tip`` (the largest |tip - tip of the static equilibrium|
        after T), ``peak_tip`` (the largest |tip| up to T), ``grid_error`` (the largest
        difference between the replay and the NLP at the interval ends, for the joints and
        the tip u, v, phi) and ``end_error`` (the distance from the target equilibrium at T).
    """
    q_nlp, qd_nlp, target = _pick(model, traj, index, own_equilibria)
    h = traj.T / traj.tau.shape[0]
    if feedback is None:
        loop = {"feedforward": trajectory_reference(traj, index)}
    else:
        law = feedback if traj.loop == "continuous" else feedback.sampled(h)
        loop = {"controller": tracking(law, trajectory_reference(traj, 0))}
    res = simulate(model, q_nlp[0], traj.T + hold, h / substeps, qd0=qd_nlp[0], rtol=rtol,
                   atol=atol, max_steps=500000, **loop)
    return _measure(model, res, traj, q_nlp, target)


def track(model, controller, traj, index=0, hold=1.0, substeps=10, rtol=1e-10, atol=1e-10,
          own_equilibria=False):
    """Track the optimised path in closed loop: :func:`flexarm.tracking` of ``controller``
    around the trajectory (its states as the reference, its input as feedforward; after T the
    target and the holding input).

    Returns a :class:`~flexarm.SimulationResult` with the metrics of :func:`replay`;
    ``own_equilibria`` as there.
    """
    q_nlp, qd_nlp, target = _pick(model, traj, index, own_equilibria)
    h = traj.T / traj.tau.shape[0]
    res = simulate(model, q_nlp[0], traj.T + hold, h / substeps, qd0=qd_nlp[0],
                   controller=tracking(controller, trajectory_reference(traj, index)),
                   rtol=rtol, atol=atol, max_steps=500000)
    return _measure(model, res, traj, q_nlp, target)


def lqi_step(model, controller, start, T, hold=1.0, dt=None, rtol=1e-10, atol=1e-10):
    """The controller's step response of equal duration: the same start and target, judged
    over the same window (the residual after T, up to T + hold).

    Returns
    -------
    SimulationResult
        Its own ``status`` and ``message`` (a step that leaves the stroke or fails is measured
        over the history it has), with ``metrics``: ``residual_tip``, ``peak_tip`` and
        ``peak_tau`` (per joint).
    """
    dt = dt or min(0.002, T / 100)
    res = simulate(model, start, T + hold, dt, controller=controller, rtol=rtol, atol=atol,
                   max_steps=500000)
    target = controller.reference.target if controller.reference is not None else None
    static = static_tip(model, target if target is not None else res.q[-1, :model.ntau])
    res.metrics.update(residual_tip=residual_amplitudes(res.t, res.tip, T, static),
                       peak_tip=_peaks(res.t, res.tip, T),
                       peak_tau=np.max(np.abs(res.tau), axis=0).tolist())
    return res


@dataclass
class Tolerance:
    """How closely the CVODES replay must agree with the NLP for the result to stand.

    ``joints``: the largest joint difference at the interval ends (rad or m). ``tip``: the
    largest tip-deformation difference at the interval ends, relative to the replay's largest
    tip deformation, the twist counted as the displacement it causes at ``twist_length`` (as in
    the objective): a twist of micro-radians next to millimetres of bending is not judged on
    its own tiny scale."""

    joints: float = 1e-3
    tip: float = 0.1
    twist_length: float = 0.1


@dataclass
class Verification:
    """The verdict on an optimised manoeuvre: ``status`` is ``"ok"`` only when IPOPT converged
    and the replay agrees with the NLP within the tolerance. ``replay``, ``tracking`` and
    ``lqi`` (the step response of equal duration) are :class:`~flexarm.SimulationResult`."""

    status: str
    message: str
    replay: object
    tracking: object = None
    lqi: object = None
    agreement: dict = field(default_factory=dict)


def verify(model, traj, controller=None, start=None, tolerance=None, hold=1.0, index=0,
           feedback=None):
    """Replay, track and compare an optimised manoeuvre; return a :class:`Verification`.

    Parameters
    ----------
    model : flexarm.Model or flexarm.PTPProblem
        The model the input is replayed on; or the problem that was solved (its model
        ``index``, and for a closed-loop design its feedback, which ``feedback`` overrides).
    traj : flexarm.optimize.Trajectory
    controller : Controller, optional
        The feedback for the closed-loop tracking and the step response of equal duration (both
        skipped without one).
    start : array_like, optional
        The start of the LQI step (default: the trajectory's start, the sagged equilibrium).
    tolerance : Tolerance, optional
    hold : float
        Seconds after T judged for the residual.

    The ``agreement`` holds the replay's differences from the NLP (``joints``,
    ``tip_relative``), the tolerance, and what the grid resolves: ``resolved_up_to_hz``
    (omega h = 1 for intervals of h = T / N) and ``unresolved_modes_hz`` (the natural
    frequencies at the start above it). Radau collocation is L-stable: over an interval it
    damps a mode it does not resolve, which in the arm rings on after each step of the
    piecewise-constant input; the NLP equals Radau's own integration of its input to
    rounding, so a tip disagreement on a coarse grid with unresolved modes is the grid's,
    and the message says so.
    index : int
        Which of a robust design's models ``model`` is.
    feedback : Controller, optional
        For a closed-loop design: the controller inside its NLP (see :func:`replay`).
    """
    from .problem import PTPProblem

    if isinstance(model, PTPProblem):  # the problem's model `index`, under its own feedback
        problem = model
        model = problem.models[index]
        if feedback is None and problem.closed_loop:
            feedback = problem.feedback[index]
    tolerance = tolerance or Tolerance()
    rep = replay(model, traj, index=index, hold=hold, feedback=feedback)
    m = rep.metrics
    weight = {"u": 1.0, "v": 1.0, "phi": tolerance.twist_length}
    peak = max(max(m["peak_tip"][k] * weight[k] for k in weight), 1e-300)
    rel = {k: m["grid_error"][k] * weight[k] / peak for k in weight}
    h = traj.T / traj.tau.shape[0]
    freqs = np.asarray(model.natural_frequencies(traj.states(index)[0][0]), float)
    unresolved = [float(f) for f in freqs if 2 * np.pi * f * h > 1.0]
    agreement = {"joints": m["grid_error"]["joints"], "tip_relative": rel,
                 "tolerance": asdict(tolerance), "resolved_up_to_hz": 1.0 / (2 * np.pi * h),
                 "unresolved_modes_hz": unresolved}
    problems = []
    if traj.status != "ok":
        problems.append(f"IPOPT did not converge ({traj.message})")
    if not traj.metadata.get("rest_at_T", {}).get("within_band", True):
        problems.append(traj.message)  # the modes' rest priced: out of the grid's reach
    if rep.status != "ok":
        problems.append(f"the replay did not finish ({rep.message})")
    if not m["grid_error"]["joints"] <= tolerance.joints:
        problems.append(f"the replay's joints differ from the NLP's by "
                        f"{m['grid_error']['joints']:.2g} > {tolerance.joints:g}")
    for k, v in rel.items():
        if not v <= tolerance.tip:
            problems.append(f"the replay's tip {k} differs from the NLP's by {v:.0%} of the peak "
                            f"tip deformation (tolerance {tolerance.tip:.0%})")
    if unresolved and any(not v <= tolerance.tip for v in rel.values()):
        problems.append(
            f"the grid's intervals of {1e3 * h:.3g} ms resolve modes up to "
            f"{agreement['resolved_up_to_hz']:.3g} Hz (omega h <= 1) and the model has modes at "
            f"{', '.join(f'{f:.3g}' for f in unresolved)} Hz: the collocation damps what they "
            f"ring after each step of the input, the replay does not; raise N for a closer "
            f"replay")
    tracked = step_response = None
    if controller is not None:
        tracked = track(model, controller, traj, index=index, hold=hold)
        q0 = traj.states(index)[0][0] if start is None else start
        step_response = lqi_step(model, controller, q0, traj.T, hold)
    status = "ok" if not problems else "failed"
    message = "IPOPT converged and the replay agrees with the NLP" if not problems else \
        "; ".join(problems)
    return Verification(status, message, rep, tracked, step_response, agreement)
