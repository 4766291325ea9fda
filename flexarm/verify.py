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

import casadi as ca
import numpy as np

from .simulate import _fast_functions, simulate, tip_deformation

__all__ = ["replay", "track", "lqi_step", "verify", "Tolerance", "Verification",
           "residual_amplitudes"]


def residual_amplitudes(t, tip, T, static):
    """The largest |tip - tip at the static equilibrium| after T, per tip quantity (NaN when
    the history ends before T, as a failed run's may)."""
    late = np.asarray(t) > T + 1e-12
    if not late.any():
        return {k: float("nan") for k in tip}
    return {k: float(np.max(np.abs(np.asarray(tip[k])[late] - static[k]))) for k in tip}


def _peaks(t, tip, T):
    early = t <= T + 1e-12
    return {k: float(np.max(np.abs(np.asarray(tip[k])[early]))) for k in tip}


def _integrator(name, dae, grid, rtol, atol):
    opts = {"abstol": atol, "reltol": rtol, "max_num_steps": 500000}
    return ca.integrator(name, "cvodes", dae, 0.0, list(grid), opts)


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


def replay(model, traj, index=0, hold=1.0, substeps=10, rtol=1e-10, atol=1e-10,
           own_equilibria=False):
    """Replay an optimised input open loop with CVODES, then hold the final input.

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

    Returns
    -------
    dict
        ``t``, ``q``, ``qd``, ``tau`` (the input applied at each sample), ``tip`` (u, v, phi);
        ``residual_tip``: the largest |tip - tip of the static equilibrium| after T;
        ``peak_tip``: the largest |tip| up to T; ``grid_error``: the largest difference between
        the replay and the NLP at the interval ends, for the joints and for the tip (u, v,
        phi); ``end_error``: the replay's largest distance from the target equilibrium at T.
    """
    n = model.nq
    q_nlp, qd_nlp, target = _pick(model, traj, index, own_equilibria)
    fun, _ = _fast_functions(model, "cvodes")
    x, u = ca.MX.sym("x", 2 * n), ca.MX.sym("u", model.ntau)
    dae = {"x": x, "p": u, "ode": fun(x, u, ca.DM(model.dynamics.parameter_values))}
    N = traj.tau.shape[0]
    h = traj.T / N
    step = _integrator("replay", dae, np.linspace(h / substeps, h, substeps), rtol, atol)
    state = np.concatenate([q_nlp[0], qd_nlp[0]])
    states, times, taus, grid = [state], [0.0], [traj.tau[0]], [state]
    for k in range(N):
        out = np.array(step(x0=state, p=traj.tau[k])["xf"]).T
        states.extend(out)
        times.extend(k * h + np.linspace(h / substeps, h, substeps))
        taus.extend([traj.tau[k]] * substeps)
        state = out[-1]
        grid.append(state)
    samples = max(1, int(round(hold / (h / substeps))))
    held = _integrator("hold", dae, np.linspace(hold / samples, hold, samples), rtol, atol)
    states.extend(np.array(held(x0=state, p=traj.tau_hold)["xf"]).T)
    times.extend(traj.T + np.linspace(hold / samples, hold, samples))
    taus.extend([traj.tau_hold] * samples)
    return _history(model, traj.T, times, states, taus, grid, q_nlp, target)


def _history(model, T, times, states, taus, grid, q_nlp, target):
    """The dict :func:`replay` and :func:`track` return, from their samples and the states at
    the interval ends (``grid``), compared with the NLP's (``q_nlp``) and the target."""
    n, nj = model.nq, model.ntau
    X, t, G = np.array(states), np.array(times), np.array(grid)
    tip = tip_deformation(model, X[:, :n].T)
    tip_grid, tip_nlp = tip_deformation(model, G[:, :n].T), tip_deformation(model, q_nlp.T)
    grid_error = {"joints": float(np.max(np.abs(G[:, :nj] - q_nlp[:, :nj])))}
    grid_error.update({k: float(np.max(np.abs(tip_grid[k] - tip_nlp[k]))) for k in tip})
    return {"t": t, "q": X[:, :n], "qd": X[:, n:2 * n], "tau": np.array(taus), "tip": tip,
            "residual_tip": residual_amplitudes(t, tip, T, tip_deformation(model, target)),
            "peak_tip": _peaks(t, tip, T), "grid_error": grid_error,
            "end_error": float(np.max(np.abs(G[-1, :n] - target)))}


def _hermite(s, q0, v0, q1, v1, h):
    """Cubic Hermite interpolation of the NLP's joint path over one interval, s in [0, h]."""
    a = s / h
    q = ((2 * a**3 - 3 * a**2 + 1) * q0 + (a**3 - 2 * a**2 + a) * h * v0
         + (-2 * a**3 + 3 * a**2) * q1 + (a**3 - a**2) * h * v1)
    qd = ((6 * a**2 - 6 * a) * q0 / h + (3 * a**2 - 4 * a + 1) * v0
          + (-6 * a**2 + 6 * a) * q1 / h + (3 * a**2 - 2 * a) * v1)
    return q, qd


def track(model, controller, traj, index=0, hold=1.0, substeps=10, rtol=1e-10, atol=1e-10,
          own_equilibria=False):
    """Track the optimised path in closed loop: the optimised input as feed-forward plus the
    LQI's correction u = tau_opt(t) - K [x_j - x_ref(t); int (q_j - q_ref)], with the joints'
    reference the cubic Hermite interpolation of the NLP's joint values and rates. After T the
    reference is the target and the feed-forward the holding input.

    Returns the same keys as :func:`replay` (``grid_error`` against the NLP's states);
    ``own_equilibria`` as there.
    """
    n, nj = model.nq, model.ntau
    q_nlp, qd_nlp, target = _pick(model, traj, index, own_equilibria)
    fun, _ = _fast_functions(model, "cvodes")
    X = ca.MX.sym("X", 2 * n + nj)
    s = ca.MX.sym("s")
    P = ca.MX.sym("P", 5 * nj + 1)  # feed-forward, q_k, qd_k, q_k+1, qd_k+1, h
    ff, q0, v0, q1, v1 = (P[i * nj:(i + 1) * nj] for i in range(5))
    h = P[5 * nj]
    q_ref, qd_ref = _hermite(s, q0, v0, q1, v1, h)
    x, z = X[: 2 * n], X[2 * n:]
    idx = list(controller.state_index)
    full_ref = ca.MX.zeros(2 * n)
    full_ref[:nj] = q_ref
    full_ref[n:n + nj] = qd_ref
    err = x[idx] - full_ref[idx]
    tau = ff - ca.mtimes(ca.DM(controller.K), ca.vertcat(err, z))
    dae = {"x": X, "t": s, "p": P,
           "ode": ca.vertcat(fun(x, tau, ca.DM(model.dynamics.parameter_values)), x[:nj] - q_ref)}
    tau_fun = ca.Function("tau", [X, s, P], [tau])
    N = traj.tau.shape[0]
    hk = traj.T / N
    step = _integrator("track", dae, np.linspace(hk / substeps, hk, substeps), rtol, atol)
    state = np.concatenate([q_nlp[0], qd_nlp[0], np.zeros(nj)])
    states, times, taus, grid = [state], [0.0], [], [state]
    for k in range(N):
        par = np.concatenate([traj.tau[k], q_nlp[k, :nj], qd_nlp[k, :nj], q_nlp[k + 1, :nj],
                              qd_nlp[k + 1, :nj], [hk]])
        if k == 0:
            taus.append(np.array(tau_fun(state, 0.0, par)).ravel())
        out = np.array(step(x0=state, p=par)["xf"]).T
        local = np.linspace(hk / substeps, hk, substeps)
        taus.extend(np.array(tau_fun(o, sl, par)).ravel() for o, sl in zip(out, local))
        states.extend(out)
        times.extend(k * hk + local)
        state = out[-1]
        grid.append(state)
    samples = max(1, int(round(hold / (hk / substeps))))
    qT = target[:nj]
    par = np.concatenate([traj.tau_hold, qT, np.zeros(nj), qT, np.zeros(nj), [hold]])
    held = _integrator("track_hold", dae, np.linspace(hold / samples, hold, samples), rtol, atol)
    out = np.array(held(x0=state, p=par)["xf"]).T
    local = np.linspace(hold / samples, hold, samples)
    taus.extend(np.array(tau_fun(o, sl, par)).ravel() for o, sl in zip(out, local))
    states.extend(out)
    times.extend(traj.T + local)
    return _history(model, traj.T, times, states, taus, grid, q_nlp, target)


def lqi_step(model, controller, start, T, hold=1.0, dt=None, rtol=1e-10, atol=1e-10):
    """The LQI step response of equal duration: the same start and target, judged over the
    same window (the residual after T, up to T + hold).

    Returns
    -------
    dict
        ``result`` (the SimulationResult), ``status`` and ``message`` (the simulation's: a
        step that leaves the stroke or fails is measured over the history it has), ``t``,
        ``tip``, ``tau``, ``residual_tip``, ``peak_tip`` and ``peak_tau`` (per joint).
    """
    dt = dt or min(0.002, T / 100)
    res = simulate(model, controller, start, T + hold, dt, rtol=rtol, atol=atol)
    tip = {k: res.tip[k] for k in ("u", "v", "phi")}
    static = tip_deformation(model, model.static_equilibrium(controller.target_q))
    return {"result": res, "status": res.status, "message": res.message, "t": res.t,
            "tip": tip, "tau": res.tau,
            "residual_tip": residual_amplitudes(res.t, tip, T, static),
            "peak_tip": _peaks(res.t, tip, T),
            "peak_tau": np.max(np.abs(res.tau), axis=0).tolist()}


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
    and the replay agrees with the NLP within the tolerance."""

    status: str
    message: str
    replay: dict
    tracking: dict = None
    lqi: dict = None
    agreement: dict = field(default_factory=dict)


def verify(model, traj, controller=None, start=None, tolerance=None, hold=1.0, index=0):
    """Replay, track and compare an optimised manoeuvre; return a :class:`Verification`.

    Parameters
    ----------
    model : flexarm.Model
    traj : flexarm.optimize.Trajectory
    controller : LQIController, optional
        The LQI for the closed-loop tracking and the step response of equal duration (both
        skipped without one).
    start : array_like, optional
        The start of the LQI step (default: the trajectory's start, the sagged equilibrium).
    tolerance : Tolerance, optional
    """
    tolerance = tolerance or Tolerance()
    rep = replay(model, traj, index=index, hold=hold)
    weight = {"u": 1.0, "v": 1.0, "phi": tolerance.twist_length}
    peak = max(max(rep["peak_tip"][k] * weight[k] for k in weight), 1e-300)
    rel = {k: rep["grid_error"][k] * weight[k] / peak for k in weight}
    agreement = {"joints": rep["grid_error"]["joints"], "tip_relative": rel,
                 "tolerance": asdict(tolerance)}
    problems = []
    if traj.status != "ok":
        problems.append(f"IPOPT did not converge ({traj.message})")
    if rep["grid_error"]["joints"] > tolerance.joints:
        problems.append(f"the replay's joints differ from the NLP's by "
                        f"{rep['grid_error']['joints']:.2g} > {tolerance.joints:g}")
    for k, v in rel.items():
        if v > tolerance.tip:
            problems.append(f"the replay's tip {k} differs from the NLP's by {v:.0%} of the peak "
                            f"tip deformation (tolerance {tolerance.tip:.0%})")
    tracking = lqi = None
    if controller is not None:
        tracking = track(model, controller, traj, index=index, hold=hold)
        q0 = traj.states(index)[0][0] if start is None else start
        lqi = lqi_step(model, controller, q0, traj.T, hold)
    status = "ok" if not problems else "failed"
    message = "IPOPT converged and the replay agrees with the NLP" if not problems else \
        "; ".join(problems)
    return Verification(status, message, rep, tracking, lqi, agreement)
